"""Under `colcon test`, test the installed package rather than the checkout pytest runs in.

colcon runs `python -m pytest` in the package folder, which puts the checkout first on sys.path, so
`import mace_ros` would load the sources, not what `colcon build` installed. When mace_ros is
installed in an ament prefix of its own (colcon's `install/mace_ros`, not the interpreter's prefix
as with pip or `make`) and that install holds the Python package (a plain build; a
`--symlink-install` build points back at the checkout anyway), the checkout is taken off sys.path.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent


def _is_checkout(entry: str) -> bool:
    return Path(entry or os.getcwd()).resolve() == ROOT


def _installed_elsewhere() -> bool:
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    except ImportError:
        return False
    try:
        prefix = Path(get_package_prefix("mace_ros")).resolve()
    except (PackageNotFoundError, OSError):
        return False
    return prefix != Path(sys.prefix).resolve()


if _installed_elsewhere() and "mace_ros" not in sys.modules:
    saved = list(sys.path)
    sys.path[:] = [entry for entry in saved if not _is_checkout(entry)]
    spec = importlib.util.find_spec("mace_ros")
    if spec is None or spec.origin is None or Path(spec.origin).resolve().is_relative_to(ROOT):
        sys.path[:] = saved  # no copy outside the checkout: test the checkout
