"""Where the package's shared files live: the source tree, or `<prefix>/share/mace_ros` once installed."""

from __future__ import annotations

import sys
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
MODELS_DIR = PACKAGE_DIR / "models"
DEFAULT_PRIOR = MODELS_DIR / "panda_prior.pt"


def share_dir() -> Path:
    """The folder holding `config/` and `scenes/`: the repo root in a checkout, else the install's share."""
    source_root = PACKAGE_DIR.parent
    if (source_root / "config" / "panda.yaml").is_file():
        return source_root
    return Path(sys.prefix) / "share" / "mace_ros"


def config_path(name: str) -> Path:
    return share_dir() / "config" / name
