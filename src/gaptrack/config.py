"""Pipeline configuration (``pipelines/*.toml``): cameras, track placement, body, trials.

::

    [session]
    fps = 500.0
    cameras = ["dorsal1", "dorsal2", "lateral"]
    frame_offsets = { lateral = 2 }   # frame f of that video shows trial frame f - 2
    codebook = "master"               # list to decode tags with (or the body's IDs)

    [track]                 # the track frame in the calibration frame
    origin_m = [0.10, 0.12, 0.0]      # near edge, centreline, surface height
    yaw_deg = 0.0                     # direction of track +x, about calibration z
    width_m = 0.30
    gap_depth_m = 0.035

    [body]                  # see gaptrack.body.model
    ...

    [[trial]]               # optional: trials of a session
    name = "t01"
    folder = "trials/t01"
    gap_length_m = 0.04               # or inf for a cliff
    individual = "A1"                 # optional: who ran it (statistics per individual)

Errors name the file and the key.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gaptrack.body.model import RigidBody, load_body
from gaptrack.errors import ConfigError, InputError
from gaptrack.geometry.rotations import rotation_about


@dataclass(frozen=True)
class TrackPlacement:
    """Where the track frame lies in the calibration frame: ``X_cal = R X_track + origin``."""

    origin: NDArray[np.float64]
    yaw: float
    width_m: float = 0.30
    gap_depth_m: float = float("nan")

    @property
    def R(self) -> NDArray[np.float64]:
        return rotation_about("z", self.yaw)

    def to_track(self, points_cal: NDArray) -> NDArray:
        """Calibration-frame points (..., 3) in the track frame."""
        return (np.asarray(points_cal) - self.origin) @ self.R

    def rotation_to_track(self, R_cal: NDArray) -> NDArray:
        """A rotation expressed in the calibration frame, re-expressed in the track frame."""
        return self.R.T @ R_cal


@dataclass(frozen=True)
class TrialEntry:
    name: str
    folder: Path
    gap_length_m: float
    individual: str = ""


@dataclass(frozen=True)
class PipelineConfig:
    """A parsed pipeline config (see the module docstring)."""

    path: Path
    fps: float
    cameras: tuple[str, ...]
    track: TrackPlacement
    body: RigidBody
    frame_offsets: dict[str, int] = field(default_factory=dict)
    codebook: str | None = None
    trials: tuple[TrialEntry, ...] = ()
    calibration: Mapping = field(default_factory=dict)
    classify: Mapping = field(default_factory=dict)

    def offset(self, camera: str) -> int:
        return self.frame_offsets.get(camera, 0)


def _table(data: Mapping, key: str, path: Path) -> Mapping:
    value = data.get(key)
    if not isinstance(value, dict):
        raise ConfigError(f"missing table [{key}]", path=path)
    return value


def load_config(path: str | Path) -> PipelineConfig:
    """Read and check a pipeline TOML file."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such config file", path=path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"malformed TOML: {err}", path=path) from err
    session = _table(data, "session", path)
    fps = session.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not fps > 0:
        raise ConfigError("session.fps must be a positive number", path=path)
    cameras = session.get("cameras")
    if not isinstance(cameras, list) or not cameras or not all(isinstance(c, str)
                                                              for c in cameras):
        raise ConfigError("session.cameras must be a non-empty list of names", path=path)
    offsets = session.get("frame_offsets", {})
    if not isinstance(offsets, dict) or not all(isinstance(v, int) for v in offsets.values()):
        raise ConfigError("session.frame_offsets must map camera names to integers", path=path)
    unknown = sorted(set(offsets) - set(cameras))
    if unknown:
        raise ConfigError(f"session.frame_offsets names unknown camera(s) {unknown}", path=path)
    track = _table(data, "track", path)
    origin = track.get("origin_m", [0.0, 0.0, 0.0])
    if not isinstance(origin, list) or len(origin) != 3:
        raise ConfigError("track.origin_m must be a list of three numbers", path=path)
    placement = TrackPlacement(np.asarray(origin, dtype=float),
                               math.radians(float(track.get("yaw_deg", 0.0))),
                               float(track.get("width_m", 0.30)),
                               float(track.get("gap_depth_m", float("nan"))))
    body = load_body(_table(data, "body", path), path=path)
    trials = []
    for k, entry in enumerate(data.get("trial", [])):
        where = f"trial[{k}]."
        if "name" not in entry or "folder" not in entry:
            raise ConfigError(f"{where}name and {where}folder are required", path=path)
        gap = entry.get("gap_length_m", float("nan"))
        try:
            gap = float(gap)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}gap_length_m must be a number or \"inf\"",
                              path=path) from None
        if not gap > 0:
            raise ConfigError(f"{where}gap_length_m must be positive", path=path)
        trials.append(TrialEntry(str(entry["name"]), path.parent / str(entry["folder"]), gap,
                                 str(entry.get("individual", ""))))
    return PipelineConfig(path, float(fps), tuple(cameras), placement, body,
                          dict(offsets), session.get("codebook"), tuple(trials),
                          data.get("calibration", {}), data.get("classify", {}))
