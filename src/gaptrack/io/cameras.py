"""Camera parameters to and from the ``cameras`` table."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from gaptrack.geometry.camera import Camera
from gaptrack.io.tables import CAMERAS, read_table, write_table

_R_COLS = [f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]


def cameras_to_frame(cameras: Sequence[Camera]) -> pd.DataFrame:
    """One row per camera, columns of the ``cameras`` schema."""
    rows = []
    for cam in cameras:
        row = {"camera": cam.name, "width": cam.width, "height": cam.height,
               "fx": cam.K[0, 0], "fy": cam.K[1, 1], "cx": cam.K[0, 2], "cy": cam.K[1, 2],
               "skew": cam.K[0, 1]}
        row.update(zip(("k1", "k2", "p1", "p2", "k3"), cam.dist, strict=True))
        row.update(zip(_R_COLS, cam.R.ravel(), strict=True))
        row.update(zip(("tx", "ty", "tz"), cam.t, strict=True))
        rows.append(row)
    return pd.DataFrame(rows, columns=CAMERAS.names)


def cameras_from_frame(df: pd.DataFrame) -> list[Camera]:
    """Cameras from a frame with the ``cameras`` columns."""
    out = []
    for row in df.itertuples(index=False):
        r = row._asdict()
        K = np.array([[r["fx"], r["skew"], r["cx"]], [0.0, r["fy"], r["cy"]], [0.0, 0.0, 1.0]])
        dist = np.array([r["k1"], r["k2"], r["p1"], r["p2"], r["k3"]])
        R = np.array([r[c] for c in _R_COLS]).reshape(3, 3)
        t = np.array([r["tx"], r["ty"], r["tz"]])
        out.append(Camera(str(r["camera"]), K, dist, R, t, int(r["width"]), int(r["height"])))
    return out


def write_cameras(cameras: Sequence[Camera], path: str | Path, *, force: bool = True) -> Path:
    """Write a ``cameras`` table."""
    return write_table(cameras_to_frame(cameras), path, CAMERAS, force=force)


def read_cameras(path: str | Path) -> list[Camera]:
    """Read a ``cameras`` table (validated)."""
    return cameras_from_frame(read_table(path, CAMERAS))
