"""Path files: ``config/paths/NAME.toml`` <-> :class:`~iiwa_comanip.layers.path.Path`.

Format (all keys shown; ``description`` is optional)::

    name = "paper_route"                 # unique among the loaded files
    description = "shelf -> inspection"  # shown in the UI
    heading_band_deg = 30.0              # optional: the platform's yaw stays within ±30 deg of the
                                         # path's tangent (layers/heading.py); 0: off; absent: the
                                         # robot config's [paths] heading_band_deg

    [[pose]]                             # M >= 2 poses, in order, map frame
    x = 0.0                              # [m]
    y = 0.0                              # [m]
    yaw_deg = 0.0                        # [deg], counter-clockwise

Errors are :class:`~iiwa_comanip.errors.PathError` naming the file, the pose index and the key:
unknown keys, missing keys, wrong types (booleans are not numbers), NaN/inf, fewer than 2 poses,
more than ``max_poses`` poses (``[paths] max_poses``; checked before anything else is read),
consecutive duplicate positions, duplicate names across a directory. The layers do no I/O; this
module does it for them.
"""

from __future__ import annotations

import math
import os
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import Any

import tomli_w

from iiwa_comanip.errors import PathError, not_utf8_detail
from iiwa_comanip.layers.path import Path

__all__ = ["PathFile", "load_path", "load_path_files", "load_paths", "parse_path", "save_path"]

_TOP_KEYS = ("name", "description", "heading_band_deg", "pose")
_POSE_KEYS = ("x", "y", "yaw_deg")


@dataclass(frozen=True, slots=True)
class PathFile:
    """A loaded path file."""

    name: str
    path: Path
    description: str = ""
    file: str = ""


def _check_size(n: int, max_poses: int | None, file: str) -> None:
    if max_poses is not None and n > max_poses:
        raise PathError(f"{n} poses, more than the maximum of {max_poses} ([paths] max_poses in the robot "
                        "config): simplify the path (teach-path --tolerance) or raise the limit",
                        file=file, key="pose")


def parse_path(data: dict[str, Any], file: str = "<memory>", max_poses: int | None = None) -> PathFile:
    """Validate an already parsed TOML document; ``file`` is only used in error messages.

    ``max_poses``: refuse a path with more poses (``None``: no limit)."""
    for key in data:
        if key not in _TOP_KEYS:
            raise PathError(f"unknown key; allowed: {', '.join(_TOP_KEYS)}", file=file, key=key)
    if "name" not in data:
        raise PathError("missing key (the path's name)", file=file, key="name")
    name = data["name"]
    if not isinstance(name, str) or not name.strip() or any(ord(ch) < 32 for ch in name):
        raise PathError(f"name = {name!r}: must be a non-empty string without control characters",
                        file=file, key="name")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise PathError(f"description = {description!r}: must be a string", file=file, key="description")
    band = data.get("heading_band_deg")
    if band is not None and (isinstance(band, bool) or not isinstance(band, int | float) or not math.isfinite(band)
                             or not 0.0 <= band < 180.0):
        raise PathError(f"heading_band_deg = {band!r}: must be a number in [0, 180) [deg] (0: off)",
                        file=file, key="heading_band_deg")
    if "pose" not in data:
        raise PathError("missing [[pose]] tables", file=file, key="pose")
    raw = data["pose"]
    if not isinstance(raw, list) or not all(isinstance(p, dict) for p in raw):
        raise PathError("pose must be an array of tables ([[pose]])", file=file, key="pose")
    _check_size(len(raw), max_poses, file)
    poses: list[tuple[float, float, float]] = []
    for i, entry in enumerate(raw):
        for key in entry:
            if key not in _POSE_KEYS:
                raise PathError(f"unknown key; allowed: {', '.join(_POSE_KEYS)}", file=file, pose_index=i, key=key)
        values = []
        for key in _POSE_KEYS:
            if key not in entry:
                raise PathError("missing key", file=file, pose_index=i, key=key)
            v = entry[key]
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise PathError(f"{key} = {v!r}: must be a number", file=file, pose_index=i, key=key)
            if not math.isfinite(v):
                raise PathError(f"{key} = {v!r}: must be finite", file=file, pose_index=i, key=key)
            values.append(float(v))
        poses.append((values[0], values[1], math.radians(values[2])))
    try:
        path = Path.from_poses(poses)
    except PathError as exc:
        raise PathError(exc.reason, file=file, pose_index=exc.pose_index,
                        key="pose" if exc.pose_index is None else None) from exc
    if band is not None:
        path.heading_band_deg = float(band)
    return PathFile(name=name, path=path, description=description, file=file)


def load_path(file: str | os.PathLike[str], max_poses: int | None = None) -> PathFile:
    """Read and validate one path file. Raises :class:`PathError` (file, pose index, key); more than
    ``max_poses`` poses (``None``: no limit) is refused naming the file and the limit."""
    fname = str(file)
    try:
        with open(fname, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise PathError(f"cannot read: {exc.strerror or exc}", file=fname) from exc
    except tomllib.TOMLDecodeError as exc:
        raise PathError(f"not valid TOML: {exc}", file=fname) from exc
    except UnicodeDecodeError as exc:
        raise PathError(f"not UTF-8 text (TOML files are UTF-8): {not_utf8_detail(exc)}", file=fname) from None
    return parse_path(data, fname, max_poses)


def load_path_files(directory: str | os.PathLike[str], max_poses: int | None = None) -> dict[str, PathFile]:
    """Every ``*.toml`` in ``directory`` (sorted), by name. Duplicate names, or a file with more than
    ``max_poses`` poses -> :class:`PathError`."""
    out: dict[str, PathFile] = {}
    d = FsPath(directory)
    if not d.is_dir():
        raise PathError("not a directory", file=str(d))
    for f in sorted(d.glob("*.toml")):
        pf = load_path(f, max_poses)
        if pf.name in out:
            raise PathError(f"name = {pf.name!r} is already used by {out[pf.name].file}", file=str(f), key="name")
        out[pf.name] = pf
    return out


def load_paths(directory: str | os.PathLike[str], max_poses: int | None = None) -> dict[str, Path]:
    """Every ``*.toml`` in ``directory`` as ``{name: Path}``. Duplicate names -> :class:`PathError`."""
    return {name: pf.path for name, pf in load_path_files(directory, max_poses).items()}


def save_path(file: str | os.PathLike[str], name: str, path: Path, description: str = "") -> None:
    """Write ``path`` as a path file (atomically: temporary file + rename). Yaws are written in degrees;
    the path's ``heading_band_deg``, if set, is kept."""
    doc: dict[str, Any] = {"name": name}
    if description:
        doc["description"] = description
    if path.heading_band_deg is not None:
        doc["heading_band_deg"] = path.heading_band_deg
    doc["pose"] = [{"x": x, "y": y, "yaw_deg": math.degrees(yaw)} for x, y, yaw in path.poses]
    parse_path(doc, str(file))  # refuse to write what we could not read back
    target = FsPath(file)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent or ".")
    try:
        with os.fdopen(fd, "wb") as fh:
            tomli_w.dump(doc, fh)
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
