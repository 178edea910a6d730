"""Benchmarks: each prints a table and writes `<name>.md` and `<name>.json` into a report folder."""

from __future__ import annotations

import json
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path


def publish(report_dir: str | os.PathLike, name: str, results: dict, started: float, tables: Callable[[dict], str]) -> dict:
    """Stamp `results` with the seconds since `started` (perf_counter), print its tables and write the report."""
    results["elapsed_s"] = time.perf_counter() - started
    markdown = tables(results)
    print(markdown)
    write_report(report_dir, name, results, markdown)
    return results


def machine_pace_s() -> float:
    """Seconds for one core to run `sum(range(10**7))`: the same machine runs 1.5-2x slower in some hours
    than in others, so each report says which hour it ran in (best of three)."""
    times = []
    for _ in range(3):
        start = time.perf_counter()
        sum(range(10**7))
        times.append(time.perf_counter() - start)
    return min(times)


def write_report(report_dir: str | os.PathLike, name: str, data: dict, markdown: str) -> Path:
    """`<name>.json` and `<name>.md`, each ending with the machine's pace at the end of the run."""
    data["pace_s"] = machine_pace_s()
    markdown = markdown.rstrip("\n") + (f"\n\nThe machine's pace at the end of this run: `sum(range(10**7))` in {data['pace_s']:.2f} s "
                                         "(0.13-0.14 s in this project's fast hours, 0.23-0.26 s in its slow ones).\n")
    out = Path(report_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(data, indent=2))
    (out / f"{name}.md").write_text(markdown)
    return out


def median_ms(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median milliseconds of `fn()` over `repeats` calls, after `warmup` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3
