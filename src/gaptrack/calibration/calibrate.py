"""Calibrating every camera: from images of a tagged object, or from digitised points.

From images (the paper's Lego grid): each camera's image (or the per-pixel median of the
first frames of a short video, which removes noise and passers-by) is searched for the
object's tags, decoding against the object's own IDs; each tag's four outer corners are
matched by ID to their 3-D positions. A linear DLT (Hartley-normalised) starts a
nonlinear refinement of the full camera model with lens distortion and robust outlier
flagging (:func:`gaptrack.calibration.dlt.refine`).

From digitised points (DLTcal/easyWand layout): with DLTdv camera profiles the points
are undistorted as DLTdv does it and an 11-coefficient DLT is fitted, exactly as DLTdv
and easyWand do; with ``estimate_distortion`` the distortion is estimated from the same
points instead.

Object frames from DLTdv/easyWand wand calibrations may be left-handed (mirrored). The
cameras of such a calibration (all of them: cameras that disagree are an error) are
built in gaptrack's right-handed working frame, the object frame with ``y`` negated
(:data:`~gaptrack.calibration.dlt.MIRROR`); the calibration records ``mirrored``, and its
DLT coefficients, camera centres and exports stay in the user's frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from gaptrack.calibration.dlt import (
    DISTORTION_TERMS,
    MIN_POINTS,
    MIRROR,
    DltFit,
    camera_from_dlt,
    dlt_from_camera,
    fit_dlt,
    is_mirrored,
    refine,
    reflect_coefs,
)
from gaptrack.calibration.formats import (
    CameraProfile,
    Convention,
    coefs_from_gaptrack,
    coefs_to_gaptrack,
    read_dlt_coefs,
    to_gaptrack_pixels,
    write_dlt_coefs,
    write_profiles,
)
from gaptrack.calibration.objects import CalibrationObject
from gaptrack.errors import GeometryError, InputError
from gaptrack.geometry.camera import Camera
from gaptrack.io.atomic import write_atomic
from gaptrack.io.cameras import cameras_from_frame, cameras_to_frame
from gaptrack.io.media import is_image, iter_frames, read_image, to_grey
from gaptrack.io.tables import CALIBRATION, read_table, write_table
from gaptrack.tags.codebook import Codebook
from gaptrack.tags.detect import detect

MEDIAN_FRAMES = 15
"""Frames of a calibration video whose per-pixel median is searched for tags."""

GRID_DISTORTION = ("k1", "k2", "p1", "p2")
"""Terms estimated from object images by default: a grid rarely reaches the image
corners, where ``k3`` would be constrained."""


@dataclass(frozen=True)
class CameraCalibration:
    """The calibration of one camera.

    Attributes
    ----------
    camera : Camera
        Full model (gaptrack pixel convention), distortion included; in the right-handed
        working frame (the object frame with ``y`` negated) when ``mirrored``.
    coefs : ndarray, shape (11,)
        DLT coefficients of the distortion-free part (gaptrack pixels), in the user's
        object frame.
    labels : list of str
        One label per calibration point (object labels, e.g. ``"13102:0"``).
    residuals_px : ndarray, shape (N, 2)
        Projected minus observed pixels per point.
    rmse_px : float
        RMS over both coordinates of the points in the fit (as DLTdv/easyWand report it).
    n_points : int
    outliers : ndarray of int
        Indices of points flagged as misclicked or misdetected (left out of the fit).
    condition_number : float
        Of the normalised linear DLT system.
    source : str
        ``images`` or ``points``.
    mirrored : bool
        The object frame is left-handed; ``camera`` works in its reflection by
        :data:`~gaptrack.calibration.dlt.MIRROR`.
    """

    camera: Camera
    coefs: NDArray[np.float64]
    labels: list[str]
    residuals_px: NDArray[np.float64]
    rmse_px: float
    n_points: int
    outliers: NDArray[np.int64]
    condition_number: float
    source: str
    mirrored: bool = False

    @property
    def centre(self) -> NDArray[np.float64]:
        """The camera centre (3,) in the user's object frame, metres."""
        return self.camera.centre @ MIRROR if self.mirrored else self.camera.centre

    def worst_points(self, k: int = 3) -> list[tuple[str, float]]:
        """The ``k`` points with the largest residual: (label, residual length px)."""
        err = np.linalg.norm(self.residuals_px, axis=1)
        order = np.argsort(np.where(np.isfinite(err), -err, np.inf))[:k]
        return [(self.labels[i], float(err[i])) for i in order if np.isfinite(err[i])]


DETECTED_OUTLIER_PX = 0.5
"""Smallest residual flagged for detected tag corners, px. The detector places corners
within about 0.1 px; a corner half a pixel off its camera's fit belongs to a tag partly
hidden behind a brick, whose visible edge is the brick's."""


def calibrate_camera(name: str, xyz: NDArray, uv: NDArray, *, width: int, height: int,
                     estimate_distortion: bool, labels: Sequence[str] | None = None,
                     distortion_terms: Sequence[str] = DISTORTION_TERMS,
                     source: str = "points", outlier_min_px: float = 1.0,
                     robust: bool = True, fit: DltFit | None = None,
                     dist: NDArray | None = None) -> CameraCalibration:
    """Linear DLT then nonlinear refinement of one camera (right-handed object frame).

    Parameters
    ----------
    xyz : ndarray, shape (N, 3)
        Object points (m); NaN rows are ignored.
    uv : ndarray, shape (N, 2)
        Observed pixels; NaN where unseen. At least 6 finite, non-coplanar pairs.
    outlier_min_px : float
        Smallest residual flagged as an outlier (beyond 5 robust sigmas): 1 px for
        digitised clicks, less for detected tag corners (``DETECTED_OUTLIER_PX``).
    robust : bool
        Leave flagged outliers out of the fit; otherwise every finite point is fitted
        and nothing is flagged (as DLTdv and easyWand do).
    fit : DltFit, optional
        The linear DLT to start from (default: fitted to ``xyz``, ``uv``).
    dist : (5,) array, optional
        Distortion to start from (default none).
    """
    labels = list(labels) if labels is not None else [str(i) for i in range(len(xyz))]
    fit = fit_dlt(xyz, uv) if fit is None else fit
    result = refine(fit, xyz, uv, width=width, height=height,
                    estimate_distortion=estimate_distortion, robust=robust,
                    distortion_terms=distortion_terms, name=name,
                    outlier_min_px=outlier_min_px,
                    dist=np.zeros(5) if dist is None else dist)
    outliers = result.outliers if robust else np.zeros(0, dtype=np.int64)
    return CameraCalibration(result.camera, dlt_from_camera(result.camera), labels,
                             result.residuals_px, result.rmse_px, result.n_points,
                             outliers, result.condition_number, source)


def _handedness(names: Sequence[str], mirrored: Sequence[bool], *, imported: bool) -> bool:
    """Whether the object frame is mirrored: every camera must agree."""
    if all(mirrored) or not any(mirrored):
        return bool(mirrored[0])
    left = [n for n, m in zip(names, mirrored, strict=True) if m]
    right = [n for n, m in zip(names, mirrored, strict=True) if not m]
    what = "coefficients" if imported else "points"
    raise GeometryError(
        "the cameras disagree on the handedness of the object frame: mirrored "
        f"(left-handed) for {', '.join(left)}, right-handed for {', '.join(right)}",
        hint=f"the {what} of one side are probably in another pixel convention (e.g. a "
        "top-left instead of DLTdv's lower-left origin); a mirrored object frame mirrors "
        "every camera alike")


def calibrate_points(xyz: NDArray, uv: NDArray, *, names: Sequence[str] | None = None,
                     profiles: Sequence[CameraProfile] | None = None,
                     image_sizes: Sequence[tuple[int, int]] | None = None,
                     estimate_distortion: bool = False) -> list[CameraCalibration]:
    """Calibrate from digitised points in the DLTcal/easyWand layout.

    Every finite point is used (no outlier flagging), as DLTdv and easyWand do. A
    left-handed object frame (every camera's DLT mirrored, see
    :func:`~gaptrack.calibration.dlt.is_mirrored`) gives ``mirrored`` calibrations whose
    cameras work in its reflection by :data:`~gaptrack.calibration.dlt.MIRROR`.

    Parameters
    ----------
    xyz : ndarray, shape (N, 3)
        Object points (m), NaN rows allowed.
    uv : ndarray, shape (N, C, 2)
        Image points in the **DLTdv pixel convention** (lower-left origin, pixel centres
        at 1), NaN where unseen, as read by ``formats.read_image_points``.
    names : sequence of str, optional
        Camera names (default ``cam1`` ...).
    profiles : sequence of CameraProfile, optional
        DLTdv profiles: points are undistorted with them and a plain 11-coefficient DLT
        is fitted (DLTdv/easyWand's procedure); the camera keeps the profile's distortion.
    image_sizes : sequence of (width, height), optional
        Needed when there are no profiles.
    estimate_distortion : bool
        Estimate (k1, k2, p1, p2, k3) from the points, starting from the profile's
        distortion if there is one (else from none).

    Raises
    ------
    GeometryError
        A camera cannot be fitted, or the cameras disagree on the handedness of the
        object frame (the message names them).
    """
    n_cams = uv.shape[1]
    names = list(names) if names is not None else [f"cam{c + 1}" for c in range(n_cams)]
    if len(names) != n_cams:
        raise InputError(f"{len(names)} camera names for {n_cams} cameras in the points")
    if profiles is not None and len(profiles) != n_cams:
        raise InputError(f"{len(profiles)} camera profiles for {n_cams} cameras in the points")
    if profiles is None and (image_sizes is None or len(image_sizes) != n_cams):
        raise InputError("image sizes are needed without camera profiles",
                         hint="pass --profiles camera_profiles.txt or --image-size WxH")
    sizes = ([(p.width, p.height) for p in profiles] if profiles is not None
             else list(image_sizes))
    pixels = [to_gaptrack_pixels(uv[:, c], sizes[c][1], "dltdv") for c in range(n_cams)]
    linear = [to_gaptrack_pixels(profiles[c].undistort(uv[:, c]), sizes[c][1], "dltdv")
              if profiles is not None else pixels[c] for c in range(n_cams)]
    fits = []
    for name, points in zip(names, linear, strict=True):
        try:
            fits.append(fit_dlt(xyz, points))
        except GeometryError as err:
            raise GeometryError(f"camera {name}: {err.message}", hint=err.hint) from err
    mirrored = _handedness(names, [is_mirrored(f.coefs, xyz[f.used]) for f in fits],
                           imported=False)
    work = xyz @ MIRROR if mirrored else xyz
    out = []
    for c, (name, fit) in enumerate(zip(names, fits, strict=True)):
        width, height = sizes[c]
        dist = profiles[c].intrinsics("dltdv")[1] if profiles is not None else np.zeros(5)
        if profiles is not None and not estimate_distortion:
            coefs = reflect_coefs(fit.coefs) if mirrored else fit.coefs
            pinhole = camera_from_dlt(coefs, name=name, width=width, height=height,
                                      points=work[fit.used])
            camera = Camera(name, pinhole.K, dist, pinhole.R, pinhole.t, width, height)
            cal = CameraCalibration(camera, fit.coefs, [str(i) for i in range(len(xyz))],
                                    fit.residuals_px, fit.rmse_px, fit.n_points,
                                    np.zeros(0, dtype=np.int64), fit.condition_number,
                                    "points")
        else:
            start = fit_dlt(work, linear[c])
            cal = calibrate_camera(name, work, pixels[c], width=width, height=height,
                                   estimate_distortion=estimate_distortion, robust=False,
                                   fit=start, dist=dist)
            if mirrored:
                cal = dataclasses.replace(cal, coefs=reflect_coefs(cal.coefs))
        out.append(dataclasses.replace(cal, mirrored=mirrored))
    return out


def calibration_image(path: str | Path) -> NDArray[np.uint8] | NDArray[np.uint16]:
    """A grey calibration image: the image itself, or the median of a recording's first
    frames, in the recording's own depth (uint16 for 10- to 16-bit frames)."""
    path = Path(path)
    if is_image(path):
        return to_grey(read_image(path), path)
    frames = np.stack([f for _, f in zip(range(MEDIAN_FRAMES), (f for _, f in iter_frames(path)),
                                         strict=False)])
    return np.median(frames, axis=0).astype(frames.dtype)


def object_correspondences(obj: CalibrationObject, image: NDArray
                           ) -> tuple[NDArray, NDArray, list[str]]:
    """Detect the object's tags and pair their corners with the object's 3-D points.

    Returns object points (M, 3), pixels (M, 2) and labels ``"<tag_id>:<corner>"``.
    """
    if not obj.tags:
        raise InputError(f"calibration object {obj.name!r} carries no tags",
                         hint="give digitised points with --points instead")
    book = Codebook([t.tag_id for t in obj.tags], name=obj.name)
    xyz, uv, labels = [], [], []
    for det in detect(image, codebook=book):
        corners = obj.tag_points(det.tag_id)[:4]
        xyz.append(corners)
        uv.append(det.corners)
        labels.extend(f"{det.tag_id}:{i}" for i in range(4))
    if not xyz:
        return np.zeros((0, 3)), np.zeros((0, 2)), []
    return np.concatenate(xyz), np.concatenate(uv), labels


def calibrate_images(obj: CalibrationObject, images: Mapping[str, str | Path], *,
                     estimate_distortion: bool = True,
                     distortion_terms: Sequence[str] = GRID_DISTORTION,
                     ) -> list[CameraCalibration]:
    """Calibrate each camera from its image (or short video) of a tagged object.

    Parameters
    ----------
    obj : CalibrationObject
        With tags (e.g. a Lego grid).
    images : mapping of camera name to image or video path
    estimate_distortion : bool
        Estimate lens distortion jointly with the camera (default).
    distortion_terms : sequence of str
        Which of ``k1, k2, p1, p2, k3`` to estimate.

    Raises
    ------
    GeometryError
        For the first camera the object cannot calibrate (:func:`calibrate_each` leaves
        such cameras out instead).
    """
    cals, failed = calibrate_each(obj, images, estimate_distortion=estimate_distortion,
                                  distortion_terms=distortion_terms)
    if failed:
        raise next(iter(failed.values()))
    return cals


def calibrate_each(obj: CalibrationObject, images: Mapping[str, str | Path], *,
                   estimate_distortion: bool = True,
                   distortion_terms: Sequence[str] = GRID_DISTORTION,
                   ) -> tuple[list[CameraCalibration], dict[str, GeometryError]]:
    """Calibrate every camera that the object's image can calibrate, leaving out the rest.

    Parameters are those of :func:`calibrate_images`.

    Returns
    -------
    cals : the calibrated cameras, in the order of ``images``.
    failed : camera name -> why it could not be calibrated (too few of the object's tags
        seen, e.g. a side camera that sees every tower top edge-on, or a failed fit).
    """
    out, failed = [], {}
    for name, path in images.items():
        image = calibration_image(path)
        xyz, uv, labels = object_correspondences(obj, image)
        n_tags = len(labels) // 4
        if n_tags * 4 < max(MIN_POINTS, 16 if estimate_distortion else MIN_POINTS):
            failed[name] = GeometryError(f"camera {name}: found {n_tags} of the object's "
                                         f"{len(obj.tags)} tags, too few to calibrate",
                                         path=path, hint="check that the image shows the "
                                         "calibration object; a side camera sees tags on "
                                         "tower sides (docs/calibration.md)")
            continue
        try:
            out.append(calibrate_camera(name, xyz, uv, width=image.shape[1],
                                        height=image.shape[0],
                                        estimate_distortion=estimate_distortion,
                                        labels=labels, distortion_terms=distortion_terms,
                                        source="images",
                                        outlier_min_px=DETECTED_OUTLIER_PX))
        except GeometryError as err:
            failed[name] = GeometryError(f"camera {name}: {err.message}", path=path,
                                         hint=err.hint)
    return out, failed


def calibration_frame(cals: Sequence[CameraCalibration]) -> pd.DataFrame:
    """The ``calibration`` table: one row per camera."""
    df = cameras_to_frame([c.camera for c in cals])
    for k in range(11):
        df[f"L{k + 1}"] = [c.coefs[k] for c in cals]
    centres = np.array([c.centre for c in cals])
    df["centre_x_m"], df["centre_y_m"], df["centre_z_m"] = centres.T
    df["n_points"] = [c.n_points for c in cals]
    df["n_outliers"] = [len(c.outliers) for c in cals]
    df["rmse_px"] = [c.rmse_px for c in cals]
    df["condition_number"] = [c.condition_number for c in cals]
    df["source"] = [c.source for c in cals]
    df["mirrored"] = [c.mirrored for c in cals]
    return df[CALIBRATION.names]


def write_calibration(cals: Sequence[CameraCalibration], path: str | Path, *,
                      force: bool = False) -> Path:
    """Write ``calibration.parquet`` atomically."""
    return write_table(calibration_frame(cals), path, CALIBRATION, force=force)


def _calibration_table(path: str | Path) -> pd.DataFrame:
    df = read_table(path, CALIBRATION)
    if df.empty:
        raise InputError("calibration holds no camera", path=path)
    return df


def read_calibration(path: str | Path) -> list[Camera]:
    """Cameras of a ``calibration.parquet`` (validated), in the right-handed working
    frame: the object frame, or its reflection by
    :data:`~gaptrack.calibration.dlt.MIRROR` when :func:`read_mirrored`."""
    return cameras_from_frame(_calibration_table(path))


def read_mirrored(path: str | Path) -> bool:
    """Whether a ``calibration.parquet``'s object frame is mirrored (left-handed)."""
    df = _calibration_table(path)
    if df.mirrored.nunique() != 1:
        raise InputError("the cameras disagree on the handedness of the object frame "
                         "(column mirrored)", path=path,
                         hint="calibrate the cameras together")
    return bool(df.mirrored.iloc[0])


def report(cals: Sequence[CameraCalibration]) -> dict:
    """A JSON-ready summary: whether the object frame is mirrored, and per camera RMSE,
    points, outliers, position (user's frame), worst points."""
    return {"mirrored": any(c.mirrored for c in cals), "cameras": [{
        "camera": c.camera.name, "rmse_px": c.rmse_px, "n_points": c.n_points,
        "n_outliers": len(c.outliers), "condition_number": c.condition_number,
        "centre_m": [float(v) for v in c.centre],
        "focal_px": float(c.camera.K[0, 0]),
        "distortion": [float(v) for v in c.camera.dist],
        "worst_points": [{"point": lab, "residual_px": r} for lab, r in c.worst_points()],
    } for c in cals]}


def export_dlt(cameras: Sequence[Camera], path: str | Path, *,
               convention: Convention = "dltdv",
               profiles_path: str | Path | None = None, mirrored: bool = False) -> None:
    """Write DLTdv/easyWand ``*_dltCoefs.csv`` (or Argus) coefficients, and optionally a
    DLTdv profile file carrying the lens distortion the 11 coefficients cannot hold.

    ``mirrored``: the cameras work in the reflection of a left-handed object frame
    (:func:`read_mirrored`); the coefficients are written for the object frame itself.
    """
    coefs = np.column_stack([dlt_from_camera(c) for c in cameras])
    if mirrored:
        coefs = reflect_coefs(coefs)
    coefs = coefs_from_gaptrack(coefs, [c.height for c in cameras], convention)
    write_atomic(path, lambda p: write_dlt_coefs(p, coefs))
    if profiles_path is not None:
        profiles = [CameraProfile.from_camera(c, k + 1, convention)
                    for k, c in enumerate(cameras)]
        write_atomic(profiles_path, lambda p: write_profiles(p, profiles))


def import_dlt(path: str | Path, *, image_sizes: Sequence[tuple[int, int]],
               names: Sequence[str] | None = None, convention: Convention = "dltdv",
               profiles: Sequence[CameraProfile] | None = None) -> list[CameraCalibration]:
    """Cameras from DLTdv/easyWand/Argus coefficients (11 x C), with optional profiles.

    Coefficients of a mirrored (left-handed) object frame give ``mirrored`` calibrations.
    Without points, the handedness is judged at the point nearest to every camera's
    optical axis (which the cameras look at), or at the object frame's origin for one
    camera; cameras that disagree are an error.
    """
    raw = read_dlt_coefs(path)
    n = raw.shape[1]
    names = list(names) if names is not None else [f"cam{c + 1}" for c in range(n)]
    if len(names) != n or len(image_sizes) != n:
        raise InputError(f"the file holds {n} cameras but {len(names)} names and "
                         f"{len(image_sizes)} image sizes were given", path=path)
    coefs = coefs_to_gaptrack(raw, [h for _, h in image_sizes], convention)
    target = _viewed_point(coefs, image_sizes)
    mirrored = _handedness(names, [is_mirrored(coefs[:, k], target) for k in range(n)],
                           imported=True)
    work = reflect_coefs(coefs) if mirrored else coefs
    out = []
    for k, name in enumerate(names):
        width, height = image_sizes[k]
        cam = camera_from_dlt(work[:, k], name=name, width=width, height=height,
                              points=target @ MIRROR if mirrored else target)
        if profiles is not None:
            _, dist = profiles[k].intrinsics(convention)
            cam = Camera(name, cam.K, dist, cam.R, cam.t, width, height)
        out.append(CameraCalibration(cam, coefs[:, k], [], np.zeros((0, 2)), float("nan"), 0,
                                     np.zeros(0, dtype=np.int64), float("nan"),
                                     f"{convention}-import", mirrored))
    return out


def _viewed_point(coefs: NDArray[np.float64], image_sizes: Sequence[tuple[int, int]]
                  ) -> NDArray[np.float64]:
    """The point (1, 3) nearest (least squares) to the lines through each camera's centre
    and image centre (gaptrack pixels), or the origin for a single camera. (A singular
    camera gives some line here and its error in :func:`camera_from_dlt`.)"""
    if coefs.shape[1] < 2:
        return np.zeros((1, 3))
    A, b = np.zeros((3, 3)), np.zeros(3)
    for k, (width, height) in enumerate(image_sizes):
        P = np.append(coefs[:, k], 1.0).reshape(3, 4)
        centre, d = np.linalg.lstsq(P[:, :3], np.c_[-P[:, 3], [(width - 1) / 2,
                                                               (height - 1) / 2, 1.0]],
                                    rcond=None)[0].T
        d /= max(np.linalg.norm(d), np.finfo(float).tiny)
        proj = np.eye(3) - np.outer(d, d)
        A += proj
        b += proj @ centre
    return np.linalg.lstsq(A, b, rcond=None)[0][None]
