"""
Locate package-relative resources without requiring a ROS installation.

A path written ``package://<pkg>/<relative>`` is resolved, in this order, through the ament
index (a sourced ROS 2 workspace or an install space), the ``share/`` folder of the running
Python prefix (a ``pip install`` of this package), the cmeel prefix that PyPI robotics wheels
such as ``example-robot-data`` install into, and finally this source tree for
``package://tosm_monitor/...``.
"""

from __future__ import annotations

import os
from pathlib import Path
import sys
from typing import Iterator, Optional

__all__ = ['PACKAGE_NAME', 'package_share', 'resolve_path', 'robot_config_path',
           'source_root']

PACKAGE_NAME = 'tosm_monitor'


def source_root() -> Path:
    """Return the root of this package's source tree (the folder holding ``config/``)."""
    return Path(__file__).resolve().parent.parent


def robot_config_path(robot: str) -> str:
    """Return a config path for a bundled robot name or pass a file path through."""
    if Path(robot).suffix in ('.yaml', '.yml') or Path(robot).exists():
        return robot
    return f'package://{PACKAGE_NAME}/config/robots/{robot}.yaml'


def _candidate_shares(package: str) -> Iterator[Path]:
    try:
        from ament_index_python.packages import get_package_share_directory
        try:
            yield Path(get_package_share_directory(package))
        except Exception:  # PackageNotFoundError or a broken index: try the next source
            pass
    except ImportError:
        pass
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            yield Path(prefix) / 'share' / package
    yield Path(sys.prefix) / 'share' / package
    for entry in sys.path:
        if entry:
            yield Path(entry) / 'cmeel.prefix' / 'share' / package
    if package == PACKAGE_NAME:
        yield source_root()


def package_share(package: str, relative: str = '') -> Optional[Path]:
    """
    Find ``relative`` inside the share folder of ``package``.

    Parameters
    ----------
    package
        ROS package name, e.g. ``example-robot-data``.
    relative
        Path inside the package's share folder.

    Returns
    -------
    Optional[Path]
        The first existing match, or None.

    """
    for share in _candidate_shares(package):
        candidate = share / relative if relative else share
        if candidate.exists():
            return candidate
    return None


def resolve_path(path: str, relative_to: Optional[Path] = None) -> Path:
    """
    Resolve a ``package://`` URI, an absolute path, or a path relative to ``relative_to``.

    Raises
    ------
    FileNotFoundError
        If the file does not exist; the message names the path that was looked for.

    """
    if path.startswith('package://'):
        package, _, relative = path[len('package://'):].partition('/')
        found = package_share(package, relative)
        if found is None:
            raise FileNotFoundError(f'package {package!r} or its file {relative!r} not found '
                                    '(searched the ament index, sys.prefix/share and the cmeel '
                                    'prefix)')
        return found
    candidate = Path(os.path.expanduser(path))
    if not candidate.is_absolute() and relative_to is not None:
        candidate = relative_to / candidate
    if not candidate.exists():
        raise FileNotFoundError(f'no such file ({candidate})')
    return candidate
