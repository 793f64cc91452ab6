"""The paper's accuracy check (section 2.4.4): tags at designed poses, measured in 3-D.

Each tag of the object is found in every camera's image and its pose estimated from all
cameras. The object's placement in the calibration frame is unknown, so the measured tag
centres are aligned to the designed ones by the best rigid motion (Kabsch); the errors are
what remains: position error per axis (mm) and yaw, pitch and roll error (deg) of each
tag in the object's frame. The paper reports the standard deviation of these errors
(1.2 mm, 1.1 deg); so does :func:`validate_object`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from gaptrack.calibration.calibrate import calibrate_images, calibration_image
from gaptrack.calibration.objects import CalibrationObject, load_object
from gaptrack.errors import GeometryError
from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import euler_to_matrix, matrix_to_euler
from gaptrack.reconstruct.pose import _kabsch, estimate_tag_pose
from gaptrack.tags.codebook import Codebook
from gaptrack.tags.detect import detect


@dataclass(frozen=True)
class Validation:
    """Per-tag errors and their standard deviations.

    Attributes
    ----------
    errors : DataFrame
        One row per measured tag: ``placement, tag_id, n_cameras, dx_mm, dy_mm, dz_mm,
        dyaw_deg, dpitch_deg, droll_deg``.
    missing : list of (placement, tag_id)
        Tags not measured (seen by no camera).
    """

    errors: pd.DataFrame
    missing: list[tuple[int, int]]

    @property
    def sd_position_mm(self) -> float:
        """Standard deviation of all position errors (x, y, z pooled)."""
        return float(np.std(self.errors[["dx_mm", "dy_mm", "dz_mm"]].to_numpy(), ddof=1))

    @property
    def sd_angle_deg(self) -> float:
        """Standard deviation of all orientation errors (yaw, pitch, roll pooled)."""
        return float(np.std(self.errors[["dyaw_deg", "dpitch_deg", "droll_deg"]].to_numpy(),
                            ddof=1))

    def summary(self) -> dict:
        cols = ["dx_mm", "dy_mm", "dz_mm", "dyaw_deg", "dpitch_deg", "droll_deg"]
        return {"n_tags": len(self.errors), "missing": len(self.missing),
                "sd_position_mm": self.sd_position_mm, "sd_angle_deg": self.sd_angle_deg,
                "sd_per_axis": {c: float(self.errors[c].std(ddof=1)) for c in cols}}


def _wrap_deg(a: NDArray) -> NDArray:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def measure_object(obj: CalibrationObject, images: Mapping[str, str | Path | NDArray],
                   cameras: Sequence[Camera], placement: int = 0
                   ) -> tuple[pd.DataFrame, list[tuple[int, int]]]:
    """Measure one placement of the object: per-tag errors after rigid alignment."""
    calibrated = {c.name: c for c in cameras}
    book = Codebook([t.tag_id for t in obj.tags], name=obj.name)
    corners: dict[int, dict[str, NDArray]] = {}
    for name, image in images.items():
        if name not in calibrated:
            raise GeometryError(f"no calibration for camera {name}")
        grey = image if isinstance(image, np.ndarray) else calibration_image(image)
        for det in detect(grey, codebook=book):
            corners.setdefault(det.tag_id, {})[name] = det.corners
    poses, missing = {}, []
    for tag in obj.tags:
        if tag.tag_id in corners:
            poses[tag.tag_id] = estimate_tag_pose(calibrated, corners[tag.tag_id], tag.size_m)
        else:
            missing.append((placement, tag.tag_id))
    if len(poses) < 3:
        raise GeometryError(f"only {len(poses)} of the object's {len(obj.tags)} tags were "
                            "measured; at least 3 are needed to align it")
    design = {t.tag_id: t for t in obj.tags}
    ids = list(poses)
    A, b = _kabsch(np.array([poses[i].p for i in ids]),
                   np.array([design[i].centre for i in ids]))
    rows = []
    for i in ids:
        p = A @ poses[i].p + b
        R = A @ poses[i].R
        d = design[i]
        err_deg = np.degrees(np.array(matrix_to_euler(R)) - np.array(matrix_to_euler(d.R)))
        rows.append({"placement": placement, "tag_id": i, "n_cameras": poses[i].n_cameras,
                     **dict(zip(("dx_mm", "dy_mm", "dz_mm"), 1e3 * (p - d.centre),
                                strict=True)),
                     **dict(zip(("dyaw_deg", "dpitch_deg", "droll_deg"), _wrap_deg(err_deg),
                                strict=True))})
    return pd.DataFrame(rows), missing


def validate_object(obj: CalibrationObject,
                    placements: Sequence[Mapping[str, str | Path | NDArray]],
                    cameras: Sequence[Camera]) -> Validation:
    """Errors over one or more placements of the object (one image per camera each)."""
    tables, missing = [], []
    for k, images in enumerate(placements):
        table, miss = measure_object(obj, images, cameras, placement=k)
        tables.append(table)
        missing += miss
    return Validation(pd.concat(tables, ignore_index=True), missing)


def studio_inputs(preset_name: str = "animal", *, placements: int = 5,
                  noise_sigma: float = 2.0, seed: int = 0, supersample: int = 3
                  ) -> tuple[CalibrationObject, list[dict[str, NDArray]], list[Camera]]:
    """Studio renders for the check: the object (scaled to the preset's tag size), one
    image per camera for each random placement, and cameras calibrated from a render of
    the preset's Lego grid (not the true cameras)."""
    from gaptrack.synth.presets import preset
    from gaptrack.synth.render import Renderer, finish
    from gaptrack.synth.scenes import Placement, accuracy_object, tag_board_quads
    from gaptrack.synth.studio import RenderSettings, grid_placement, render_calibration

    studio = preset(preset_name)
    cams = studio.cameras()
    grid = load_object(studio.grid)
    where = grid_placement(grid, studio)
    rng = np.random.default_rng(seed)
    settings = RenderSettings(supersample=supersample, noise_sigma=noise_sigma, seed=seed)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        render_calibration(grid, where, cams, Path(tmp), settings, force=True)
        cals = calibrate_images(grid, {c.name: Path(tmp) / f"{c.name}.png" for c in cams})
    calibrated = [c.camera for c in cals]
    # the object's frame in the track frame, then in the calibration (grid) frame
    obj = accuracy_object(tag_size_m=studio.body.tag_size_m,
                          spacing_m=0.07 * studio.view_scale_m / 0.30)
    sets = []
    for _ in range(placements):
        R = euler_to_matrix(rng.uniform(-np.pi, np.pi), 0.0, 0.0)
        centre = np.array([0.1 * studio.view_scale_m, 0.0, 0.02]) + np.r_[
            rng.uniform(-0.01, 0.01, 2) * studio.view_scale_m / 0.3, 0.0]
        quads = tag_board_quads(obj.tags, Placement(R, centre))
        images = {}
        for cam in cams:
            radiance = Renderer(cam, quads, supersample=supersample).static_image
            images[cam.name] = finish(radiance, rng=rng, noise_sigma=noise_sigma,
                                      vignetting=0.25)
        sets.append(images)
    return obj, sets, calibrated


def simulate_validation(preset_name: str = "animal", *, placements: int = 5,
                        noise_sigma: float = 2.0, seed: int = 0,
                        supersample: int = 3) -> tuple[Validation, list[Camera]]:
    """The check in the studio (:func:`studio_inputs`, then :func:`validate_object`)."""
    obj, sets, cameras = studio_inputs(preset_name, placements=placements,
                                       noise_sigma=noise_sigma, seed=seed,
                                       supersample=supersample)
    return validate_object(obj, sets, cameras), cameras
