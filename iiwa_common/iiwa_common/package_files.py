"""Where a package's parameter files, ``config/<node>.yaml``, are installed.

:func:`config_dir` finds the folder through the installed package, never through the source
tree, in this order:

1. the ament index (``colcon build``, a sourced workspace):
   ``get_package_share_directory(PACKAGE) / "config"``;
2. the data files of the installed distribution (``pip install``): the folder of the
   ``share/<PACKAGE>/config/*.yaml`` files listed in its ``RECORD``;
3. an editable install (``pip install -e``): ``config/`` of the project folder its
   ``direct_url.json`` names.

The files themselves are generated from the nodes' config dataclasses by
:mod:`iiwa_common.parameters` (``python -m iiwa_common.parameters --write``).
"""

from __future__ import annotations

import json
from importlib import metadata
from pathlib import Path
from urllib.parse import unquote, urlparse

__all__ = ["config_dir", "config_file"]


def _ament_share_config(package: str) -> Path | None:
    """``config`` in the package's share directory of the ament index, if indexed."""
    try:
        from ament_index_python.packages import (
            PackageNotFoundError,
            get_package_share_directory,
        )
    except ImportError:  # not a ROS environment
        return None
    try:
        return Path(get_package_share_directory(package, print_warning=False)) / "config"
    except (PackageNotFoundError, OSError):  # not indexed, or AMENT_PREFIX_PATH unset
        return None


def _distribution_config(package: str) -> Path | None:
    """``config`` of the installed distribution: its data files, or its editable project."""
    try:
        distribution = metadata.distribution(package)
    except metadata.PackageNotFoundError:
        return None
    data_folder = ("share", package, "config")
    for file in distribution.files or ():
        if tuple(file.parts[-4:-1]) == data_folder and file.suffix == ".yaml":
            return Path(str(distribution.locate_file(file))).resolve().parent
    direct_url = json.loads(distribution.read_text("direct_url.json") or "{}")
    url = urlparse(direct_url.get("url", ""))
    if direct_url.get("dir_info", {}).get("editable") and url.scheme == "file":
        return Path(unquote(url.path)) / "config"
    return None


def config_dir(package: str) -> Path:
    """Return the installed folder of ``package``'s parameter files (module docstring).

    Raises
    ------
    FileNotFoundError
        No installed folder holds them; the message lists the places looked in.
    """
    candidates = {
        "ament index": _ament_share_config(package),
        "installed distribution": _distribution_config(package),
    }
    for candidate in candidates.values():
        if candidate is not None and candidate.is_dir():
            return candidate
    looked = ", ".join(f"{where} ({path or 'none'})" for where, path in candidates.items())
    raise FileNotFoundError(f"no config folder of {package} is installed; looked in: {looked}")


def config_file(package: str, file_name: str) -> Path:
    """Return ``package``'s installed config file ``file_name`` (``recorder.yaml``, an XML).

    Raises
    ------
    FileNotFoundError
        The folder or the file is not installed.
    """
    path = config_dir(package) / file_name
    if not path.is_file():
        raise FileNotFoundError(f"{path} is not installed")
    return path
