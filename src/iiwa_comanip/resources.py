"""Where the shipped robot description, configuration and hardware assets are.

In a source checkout (editable install) they are the repository's top-level ``urdf/``,
``config/`` and ``hw/``; an installed wheel puts them under ``<prefix>/share/iiwa-comanip``.
"""

from __future__ import annotations

import sys
from functools import cache
from pathlib import Path


@cache
def share_dir() -> Path:
    """The directory that holds ``urdf/``, ``config/`` and ``hw/``."""
    checkout = Path(__file__).resolve().parents[2]
    if (checkout / "urdf").is_dir() and (checkout / "config").is_dir():
        return checkout
    return Path(sys.prefix) / "share" / "iiwa-comanip"


def urdf_path(name: str = "comanip_robot.urdf") -> Path:
    """The shipped URDF (platform + two iiwa 7 R800 + TCP frames)."""
    return share_dir() / "urdf" / name


def config_dir() -> Path:
    """The shipped ``config/`` directory (robot.toml, profiles.toml, paths/, tools/)."""
    return share_dir() / "config"


def hw_dir() -> Path:
    """The shipped ``hw/`` directory (EDS, systemd unit, docs)."""
    return share_dir() / "hw"
