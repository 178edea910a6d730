"""Where the package's shared files live: the source tree, or the install's `share/mace_ros`."""

from __future__ import annotations

import sys
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
MODELS_DIR = PACKAGE_DIR / "models"
DEFAULT_PRIOR = MODELS_DIR / "panda_prior.pt"
DEFAULT_POSE_PRIOR = MODELS_DIR / "panda_pose_prior.pt"  # conditioned on position and orientation


def ament_prefix(package: str = "mace_ros") -> Path | None:
    """The ament prefix on AMENT_PREFIX_PATH that holds `package` (colcon's `install/<package>`), if any."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    except ImportError:  # a bare set-up without the ROS wheels
        return None
    try:
        return Path(get_package_prefix(package))
    except (PackageNotFoundError, OSError):  # not installed there, or AMENT_PREFIX_PATH unset
        return None


def executable(name: str) -> Path | None:
    """An installed entry point: colcon puts it in `<prefix>/lib/mace_ros`, pip in `<venv>/bin`."""
    for prefix in filter(None, (ament_prefix(), Path(sys.prefix))):
        for folder in (prefix / "lib" / "mace_ros", prefix / "bin"):
            if (folder / name).is_file():
                return folder / name
    return None


def share_dir() -> Path:
    """The folder holding `config/`.

    Code running from a checkout (or a `--symlink-install`, whose files resolve into the checkout)
    uses the checkout's files. An installed copy asks the ament index: under colcon the interpreter's
    `sys.prefix` is the underlay's, not `install/mace_ros`. A pip install into a venv that is not on
    AMENT_PREFIX_PATH falls back to `sys.prefix`, where pip put the data files.
    """
    source_root = PACKAGE_DIR.parent
    if (source_root / "config" / "panda.yaml").is_file():
        return source_root
    prefix = ament_prefix()
    if prefix is not None and (prefix / "share" / "mace_ros" / "config").is_dir():
        return prefix / "share" / "mace_ros"
    return Path(sys.prefix) / "share" / "mace_ros"


def config_path(name: str) -> Path:
    return share_dir() / "config" / name


def portable(path: str | Path) -> str:
    """A path as reports and checkpoints record it: relative to the package's or the share folder's
    parent when it lies inside (`mace_ros/models/panda_prior.pt`, `config/panda.yaml`), else as given,
    so that nothing written depends on where this machine keeps the checkout or the venv."""
    resolved = Path(path).resolve()
    for root, base in ((PACKAGE_DIR, PACKAGE_DIR.parent), (share_dir(), share_dir())):
        if resolved.is_relative_to(root):
            return str(resolved.relative_to(base))
    return str(path)
