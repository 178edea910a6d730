"""Benchmarks: each prints a table and writes `<name>.md` and `<name>.json` into a report folder."""

from __future__ import annotations

import json
import os
from pathlib import Path


def write_report(report_dir: str | os.PathLike, name: str, data: dict, markdown: str) -> Path:
    out = Path(report_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(data, indent=2))
    (out / f"{name}.md").write_text(markdown)
    return out
