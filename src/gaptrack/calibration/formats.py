"""DLTdv / easyWand / Argus calibration files and their pixel conventions.

Pixel conventions (gaptrack: top-left origin, pixel centres at integers, v down):

``"dltdv"``
    DLTdv 5-7, DLTcal and easyWand: lower-left origin, pixel centres at 1 (MATLAB
    ``flipud`` + ``axis xy``), so ``u = u_gaptrack + 1``, ``v = height - v_gaptrack``.
``"dltdv8"``
    DLTdv8: upper-left origin, pixel centres at 1: ``u = u_gaptrack + 1``, ``v = v_gaptrack + 1``.
``"argus"``
    Argus: lower-left origin, ``u = u_gaptrack``, ``v = height - v_gaptrack``.

Files (all without index column):

``*_dltCoefs.csv`` (DLTdv, easyWand) and ``*-dlt-coefficients.csv`` (Argus)
    11 rows ``L1 .. L11``, one comma-separated column per camera, no header.
camera profiles (``*_profile.txt``, whitespace-separated, one row per camera in order)
    ``cam f width height cx cy AR k1 k2 t1 t2 k3`` (easyWand also reads 7-column rows
    without distortion). Column 7 is Argus's aspect ratio and easyWand's
    primary/secondary flag; neither DLTdv nor easyWand uses it for geometry, so neither
    does gaptrack. ``(k1, k2, t1, t2, k3)`` is the Bouguet/OpenCV model applied about
    ``(cx, cy)`` with one focal length ``f``, in the file's own pixel convention.
object points CSV
    header ``x,y,z`` (metres), one row per point, ``NaN`` rows allowed.
image points CSV
    header ``cam1_X,cam1_Y,cam2_X,...``, same rows as the object points, ``NaN`` where
    a camera does not see the point.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gaptrack.calibration.dlt import MIN_POINTS
from gaptrack.errors import GeometryError, InputError
from gaptrack.geometry.camera import Camera

Convention = Literal["dltdv", "dltdv8", "argus"]

# convention -> (u offset, v flipped about the image height, v offset when not flipped)
_CONVENTIONS: dict[str, tuple[float, bool, float]] = {
    "dltdv": (1.0, True, 0.0),
    "dltdv8": (1.0, False, 1.0),
    "argus": (0.0, True, 0.0),
}


def _to_external(height: float, convention: str) -> NDArray[np.float64]:
    """Homography (3, 3) taking gaptrack pixels to ``convention`` pixels."""
    if convention not in _CONVENTIONS:
        raise InputError(f"unknown pixel convention {convention!r}; expected one of "
                         f"{', '.join(_CONVENTIONS)}")
    du, flip, dv = _CONVENTIONS[convention]
    if flip:
        return np.array([[1.0, 0.0, du], [0.0, -1.0, float(height)], [0.0, 0.0, 1.0]])
    return np.array([[1.0, 0.0, du], [0.0, 1.0, dv], [0.0, 0.0, 1.0]])


def _apply(H: NDArray[np.float64], uv: ArrayLike) -> NDArray[np.float64]:
    pts = np.asarray(uv, dtype=float)
    if pts.shape[-1] != 2:
        raise GeometryError(f"pixel coordinates must have shape (..., 2), got {pts.shape}")
    return pts @ H[:2, :2].T + H[:2, 2]


def to_gaptrack_pixels(uv: ArrayLike, height: float,
                       convention: Convention = "dltdv") -> NDArray[np.float64]:
    """Pixels (..., 2) of ``convention`` (module docstring) to gaptrack pixels (..., 2)."""
    return _apply(np.linalg.inv(_to_external(height, convention)), uv)


def from_gaptrack_pixels(uv: ArrayLike, height: float,
                         convention: Convention = "dltdv") -> NDArray[np.float64]:
    """gaptrack pixels (..., 2) to pixels (..., 2) of ``convention``."""
    return _apply(_to_external(height, convention), uv)


def _convert_coefs(coefs: ArrayLike, heights: float | Sequence[float], convention: str,
                   inverse: bool) -> NDArray[np.float64]:
    c = np.asarray(coefs, dtype=float)
    cols = c.reshape(11, -1) if c.shape[:1] == (11,) and c.ndim <= 2 else None
    if cols is None:
        raise GeometryError(f"DLT coefficients must have shape (11,) or (11, C), got {c.shape}")
    hs = np.broadcast_to(np.asarray(heights, dtype=float), (cols.shape[1],))
    out = np.empty_like(cols)
    for k in range(cols.shape[1]):
        A = _to_external(hs[k], convention)
        P = np.append(cols[:, k], 1.0).reshape(3, 4)
        P = (np.linalg.inv(A) if inverse else A) @ P
        out[:, k] = (P / P[2, 3]).ravel()[:11]
    return out.reshape(c.shape)


def coefs_to_gaptrack(coefs: ArrayLike, heights: float | Sequence[float],
                      convention: Convention = "dltdv") -> NDArray[np.float64]:
    """DLT coefficients (11,) or (11, C) fitted in ``convention`` pixels, re-expressed for
    gaptrack pixels; ``heights`` is the image height (per camera)."""
    return _convert_coefs(coefs, heights, convention, inverse=True)


def coefs_from_gaptrack(coefs: ArrayLike, heights: float | Sequence[float],
                        convention: Convention = "dltdv") -> NDArray[np.float64]:
    """The inverse of :func:`coefs_to_gaptrack`."""
    return _convert_coefs(coefs, heights, convention, inverse=False)


def _rows(path: Path, delimiter: str | None) -> list[list[str]]:
    try:
        text = path.read_text()
    except FileNotFoundError as err:
        raise InputError("no such file", path=path) from err
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"unreadable ({err})", path=path) from err
    if delimiter is None:
        return [line.split() for line in text.splitlines() if line.strip()]
    return [[f.strip() for f in row] for row in csv.reader(text.splitlines(), delimiter=delimiter)
            if any(f.strip() for f in row)]


def _number(field: str, path: Path, line: int, column: int) -> float:
    if field == "":
        return math.nan
    try:
        return float(field)
    except ValueError:
        raise InputError(f"line {line}, column {column}: {field!r} is not a number",
                         path=path) from None


def _table(rows: list[list[str]], path: Path, first_line: int) -> NDArray[np.float64]:
    width = len(rows[0])
    out = np.empty((len(rows), width))
    for i, row in enumerate(rows):
        if len(row) != width:
            raise InputError(f"line {first_line + i} has {len(row)} fields, expected {width}",
                             path=path)
        out[i] = [_number(f, path, first_line + i, j + 1) for j, f in enumerate(row)]
    return out


def read_dlt_coefs(path: str | Path) -> NDArray[np.float64]:
    """Read a DLTdv/easyWand ``*_dltCoefs.csv`` or Argus ``*-dlt-coefficients.csv``.

    Returns
    -------
    coefs : (11, C) array
        As stored, in the file's pixel convention (convert with :func:`coefs_to_gaptrack`).
    """
    path = Path(path)
    rows = _rows(path, ",")
    if not rows:
        raise InputError("empty DLT coefficient file", path=path)
    try:
        float(rows[0][0])
    except ValueError:
        raise InputError("DLT coefficient files have no header; the first line is "
                         f"{','.join(rows[0])!r}", path=path) from None
    coefs = _table(rows, path, 1)
    if coefs.shape[0] != 11:
        raise InputError(f"expected 11 rows (L1..L11), found {coefs.shape[0]}", path=path,
                         hint="one column per camera, one row per coefficient")
    if not np.isfinite(coefs).all():
        raise InputError("DLT coefficients contain NaN, infinite or empty values", path=path)
    return coefs


def write_dlt_coefs(path: str | Path, coefs: ArrayLike) -> None:
    """Write coefficients (11,) or (11, C) as a headerless CSV, full float precision."""
    c = np.asarray(coefs, dtype=float)
    if c.shape[:1] != (11,) or c.ndim > 2:
        raise GeometryError(f"DLT coefficients must have shape (11,) or (11, C), got {c.shape}")
    lines = [",".join(repr(float(v)) for v in row) for row in c.reshape(11, -1)]
    Path(path).write_text("\n".join(lines) + "\n")


@dataclass(frozen=True)
class CameraProfile:
    """One row of a DLTdv/easyWand/Argus camera profile (see the module docstring).

    Pixel values are in the profile's convention (``"dltdv"`` for DLTdv/easyWand).
    """

    camera: int
    f: float
    width: int
    height: int
    cx: float
    cy: float
    ar: float = 1.0
    k1: float = 0.0
    k2: float = 0.0
    t1: float = 0.0
    t2: float = 0.0
    k3: float = 0.0

    @property
    def distortion(self) -> NDArray[np.float64]:
        """``(k1, k2, t1, t2, k3)`` as stored."""
        return np.array([self.k1, self.k2, self.t1, self.t2, self.k3])

    def undistort(self, uv: ArrayLike, iterations: int = 3) -> NDArray[np.float64]:
        """Undistort pixels (..., 2) of the profile's convention as DLTdv and easyWand do.

        Normalise by ``f`` about ``(cx, cy)`` (``AR`` unused), then ``iterations``
        fixed-point steps ``x <- (x_d - tangential(x)) / radial(x)`` (easyWand and
        DLTdv's ``undistort_Tform`` use 3; the result is not fully converged at the
        image corners, which is what their DLT fits see). NaN stays NaN.
        """
        pts = np.asarray(uv, dtype=float)
        if pts.shape[-1] != 2:
            raise GeometryError(f"pixel coordinates must have shape (..., 2), got {pts.shape}")
        c = np.array([self.cx, self.cy])
        xd = (pts - c) / self.f
        x = xd
        for _ in range(iterations):
            px, py = x[..., 0], x[..., 1]
            r2 = px * px + py * py
            radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
            tx = 2.0 * self.t1 * px * py + self.t2 * (r2 + 2.0 * px * px)
            ty = self.t1 * (r2 + 2.0 * py * py) + 2.0 * self.t2 * px * py
            x = (xd - np.stack([tx, ty], axis=-1)) / radial[..., None]
        return x * self.f + c

    def intrinsics(self, convention: Convention = "dltdv"
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``K`` (3, 3) and OpenCV ``dist`` (5,) for gaptrack pixels.

        A vertically flipped convention mirrors the image, which negates ``p1``.
        """
        c = to_gaptrack_pixels([self.cx, self.cy], self.height, convention)
        K = np.array([[self.f, 0.0, c[0]], [0.0, self.f, c[1]], [0.0, 0.0, 1.0]])
        p1 = -self.t1 if _CONVENTIONS[convention][1] else self.t1
        return K, np.array([self.k1, self.k2, p1, self.t2, self.k3])

    @classmethod
    def from_camera(cls, camera: Camera, number: int,
                    convention: Convention = "dltdv") -> CameraProfile:
        """The profile row of a camera, ``AR`` = 1.

        A profile has one focal length and no skew. DLTdv uses it only to normalise the
        distortion (the DLT coefficients carry the projection), so ``f = (fx + fy) / 2``
        is written when fx and fy agree to 0.1 % (the distortion then moves by far less
        than 0.001 px); larger differences or a skew are refused.
        """
        K = camera.K
        if abs(K[0, 1]) > 1e-6 * K[0, 0] or abs(K[0, 0] - K[1, 1]) > 1e-3 * K[0, 0]:
            raise GeometryError(f"camera {camera.name!r}: profiles have one focal length and "
                                "no skew, but K has fx != fy (by more than 0.1 %) or skew")
        cx, cy = from_gaptrack_pixels(K[:2, 2], camera.height, convention)
        k1, k2, p1, p2, k3 = camera.dist
        t1 = -p1 if _CONVENTIONS[convention][1] else p1
        f = (K[0, 0] + K[1, 1]) / 2
        return cls(number, float(f), camera.width, camera.height, float(cx), float(cy),
                   1.0, float(k1), float(k2), float(t1), float(p2), float(k3))


def read_profiles(path: str | Path, n_cameras: int | None = None) -> list[CameraProfile]:
    """Read a camera profile file: rows of 12 (or 7, no distortion) numbers, cameras
    numbered 1..n in row order (DLTdv and easyWand use the row order)."""
    path = Path(path)
    rows = _rows(path, None)
    if not rows:
        raise InputError("empty camera profile file", path=path)
    table = _table(rows, path, 1)
    if table.shape[1] not in (7, 12):
        raise InputError(f"profile rows have {table.shape[1]} columns; expected 12 "
                         "(cam f width height cx cy AR k1 k2 t1 t2 k3) or 7", path=path)
    if not np.isfinite(table).all():
        raise InputError("camera profile contains NaN or infinite values", path=path)
    numbers = table[:, 0]
    if not np.array_equal(numbers, np.arange(1, len(table) + 1)):
        raise InputError(f"camera numbers are {numbers.astype(int).tolist()}; expected "
                         f"1..{len(table)} in row order", path=path)
    if n_cameras is not None and len(table) != n_cameras:
        raise InputError(f"profile has {len(table)} camera(s) but the points have {n_cameras}",
                         path=path)
    out = []
    for row in table:
        if row[1] <= 0 or row[2] <= 0 or row[3] <= 0 or row[2] % 1 or row[3] % 1:
            raise InputError(f"camera {int(row[0])}: focal length must be positive and the "
                             "image size positive integers", path=path)
        out.append(CameraProfile(int(row[0]), row[1], int(row[2]), int(row[3]),
                                 *map(float, row[4:])))
    return out


def write_profiles(path: str | Path, profiles: Sequence[CameraProfile]) -> None:
    """Write profile rows (12 columns, space-separated) in the given order."""
    lines = []
    for k, p in enumerate(profiles, start=1):
        if p.camera != k:
            raise InputError(f"profile {k} is numbered {p.camera}; number cameras 1..n",
                             path=path)
        values = [p.f, p.width, p.height, p.cx, p.cy, p.ar, p.k1, p.k2, p.t1, p.t2, p.k3]
        lines.append(" ".join([str(p.camera), *(repr(float(v)) for v in values)]))
    Path(path).write_text("\n".join(lines) + "\n")


def _header_and_body(path: Path) -> tuple[list[str], NDArray[np.float64]]:
    rows = _rows(path, ",")
    if len(rows) < 2:
        raise InputError("no data rows (a header line, then one row per point)", path=path)
    header = [h.strip() for h in rows[0]]
    body = _table(rows[1:], path, 2)
    if body.shape[1] != len(header):
        raise InputError(f"header has {len(header)} columns but rows have {body.shape[1]}",
                         path=path)
    return header, body


def _check_nan_rows(values: NDArray[np.float64], path: Path, what: str) -> None:
    finite = np.isfinite(values)
    partial = np.flatnonzero(finite.any(axis=-1) & ~finite.all(axis=-1))
    if partial.size:
        raise InputError(f"line {partial[0] + 2}: {what} is partly NaN (a point is either "
                         "complete or all NaN)", path=path)


def read_object_points(path: str | Path) -> NDArray[np.float64]:
    """Read an object points CSV (header ``x,y,z``), shape (N, 3); NaN rows kept."""
    path = Path(path)
    header, xyz = _header_and_body(path)
    if [h.lower() for h in header] != ["x", "y", "z"]:
        raise InputError(f"header is {','.join(header)!r}; expected 'x,y,z'", path=path)
    _check_nan_rows(xyz, path, "an object point")
    return xyz


def read_image_points(path: str | Path, n_cameras: int | None = None) -> NDArray[np.float64]:
    """Read an image points CSV (``cam1_X,cam1_Y,cam2_X,...``), shape (N, C, 2).

    Pixels stay in the file's convention; NaN where a camera does not see a point.
    """
    path = Path(path)
    header, body = _header_and_body(path)
    n_cams = len(header) // 2
    expected = [f"cam{k}_{a}" for k in range(1, n_cams + 1) for a in "XY"]
    if len(header) % 2 or [h.lower() for h in header] != [e.lower() for e in expected]:
        raise InputError(f"header is {','.join(header)!r}; expected "
                         f"'{','.join(expected) or 'cam1_X,cam1_Y,...'}'", path=path)
    if n_cameras is not None and n_cams != n_cameras:
        raise InputError(f"has {n_cams} camera(s), expected {n_cameras}", path=path)
    uv = body.reshape(len(body), n_cams, 2)
    _check_nan_rows(uv, path, "an image point")
    return uv


def read_calibration_points(object_csv: str | Path, image_csv: str | Path
                            ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Read matching object (N, 3) and image (N, C, 2) point files (same row order).

    Every camera must see at least :data:`~gaptrack.calibration.dlt.MIN_POINTS` of the
    finite object points.
    """
    xyz = read_object_points(object_csv)
    uv = read_image_points(image_csv)
    if len(xyz) != len(uv):
        raise InputError(f"{len(uv)} image point rows but {Path(object_csv).name} has "
                         f"{len(xyz)} object point rows; the rows must match", path=image_csv)
    seen = (np.isfinite(xyz).all(axis=1)[:, None] & np.isfinite(uv).all(axis=2)).sum(axis=0)
    few = np.flatnonzero(seen < MIN_POINTS)
    if few.size:
        raise InputError(f"camera {few[0] + 1} sees {seen[few[0]]} of the finite object "
                         f"points; a DLT needs at least {MIN_POINTS}", path=image_csv)
    return xyz, uv


def write_object_points(path: str | Path, xyz: ArrayLike) -> None:
    """Write object points (N, 3) with header ``x,y,z``."""
    pts = np.asarray(xyz, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise GeometryError(f"object points must have shape (N, 3), got {pts.shape}")
    _write_table(Path(path), ["x", "y", "z"], pts)


def write_image_points(path: str | Path, uv: ArrayLike) -> None:
    """Write image points (N, C, 2) with header ``cam1_X,cam1_Y,...``."""
    pts = np.asarray(uv, dtype=float)
    if pts.ndim != 3 or pts.shape[2] != 2:
        raise GeometryError(f"image points must have shape (N, C, 2), got {pts.shape}")
    header = [f"cam{k}_{a}" for k in range(1, pts.shape[1] + 1) for a in "XY"]
    _write_table(Path(path), header, pts.reshape(len(pts), -1))


def _write_table(path: Path, header: list[str], values: NDArray[np.float64]) -> None:
    lines = [",".join(header)]
    lines += [",".join("nan" if np.isnan(v) else repr(float(v)) for v in row) for row in values]
    path.write_text("\n".join(lines) + "\n")
