"""The synthetic studio: complete sessions with media, ground truth and a pipeline config.

``simulate_session`` writes::

    OUT/session.toml                     pipeline config for the session
    OUT/calibration/<camera>.png         Lego-grid image per camera
    OUT/calibration/object.toml          the grid's definition (copied)
    OUT/truth/cameras.parquet            true cameras (track frame)
    OUT/truth/calibration_corners.parquet  true grid-tag corners per camera
    OUT/trials/<trial>/<camera>.mp4      one video per camera
    OUT/trials/<trial>/truth/{trial,body,tags,corners}.parquet

Every file is written atomically; existing sessions are only replaced with ``force``.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from gaptrack.calibration.objects import OBJECT_DIR, CalibrationObject, load_object
from gaptrack.errors import OutputExistsError
from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import matrix_to_euler
from gaptrack.io.atomic import write_atomic
from gaptrack.io.cameras import write_cameras
from gaptrack.io.media import VideoWriter
from gaptrack.io.tables import TRUTH_BODY, TRUTH_CORNERS, TRUTH_TAGS, TRUTH_TRIAL, write_table
from gaptrack.synth.presets import StudioPreset
from gaptrack.synth.render import Renderer, finish
from gaptrack.synth.scenes import (
    Placement,
    body_quads,
    calibration_object_quads,
    track_quads,
)
from gaptrack.synth.trial import PHASES, Motion, TrialSpec, simulate_motion
from gaptrack.tags.codebook import TAG_CORNERS

Progress = Callable[[str, int, int], None]
"""Callback ``progress(task, done, total)`` for long renders."""



@dataclass(frozen=True)
class RenderSettings:
    """Image-formation choices of a studio render.

    Attributes
    ----------
    supersample : int
        Samples per pixel along each axis (antialiasing).
    max_shutter_samples : int
        Time samples over the shutter for motion blur; fewer are used when the tag
        moves less than a quarter pixel during the exposure.
    noise_sigma : float
        Sensor noise (8-bit grey levels).
    vignetting : float
        Fractional darkening at the image corners.
    gain : float
        Exposure multiplier on radiance.
    seed : int
        Seed of every random choice (noise, textures).
    """

    supersample: int = 3
    max_shutter_samples: int = 4
    noise_sigma: float = 2.0
    vignetting: float = 0.25
    gain: float = 1.0
    seed: int = 0


def quaternion(R: NDArray) -> NDArray:
    """Scalar-first unit quaternions (N, 4) of rotation matrices (N, 3, 3)."""
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(R).as_quat()
    return np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)


def project_tag(camera: Camera, R: NDArray, centre: NDArray, size: float) -> NDArray:
    """Pixel positions (..., 5, 2) of a tag's four corners and centre."""
    local = np.vstack([TAG_CORNERS * size, [[0.0, 0.0, 0.0]]])  # (5, 3)
    world = centre[..., None, :] + local @ np.swapaxes(R, -1, -2)
    return camera.project(world)


def _visible(renderer: Renderer, R: NDArray, centre: NDArray, size: float,
             uv: NDArray) -> bool:
    cam = renderer.camera
    inside = bool(np.all((uv[:4, 0] >= 0) & (uv[:4, 0] <= cam.width - 1)
                         & (uv[:4, 1] >= 0) & (uv[:4, 1] <= cam.height - 1)))
    if not inside or np.dot(R[:, 2], cam.centre - centre) <= 0:
        return False
    world = centre + (TAG_CORNERS * size) @ R.T
    return not bool(renderer.occluded(world).any())


def _shutter_times(motion: Motion, t: float, cameras: Sequence[Camera], preset: StudioPreset,
                   max_samples: int) -> NDArray:
    """Shutter sample times: enough that the tag moves < 0.25 px between samples."""
    if max_samples <= 1:
        return np.array([t])
    half = preset.shutter_s / 2
    _, com = motion.pose(np.array([t - half, t + half]))
    focal = max(c.K[0, 0] / max(np.linalg.norm(c.centre - com[0]), 1e-6) for c in cameras)
    blur_px = np.linalg.norm(com[1] - com[0]) * focal
    n = int(np.clip(np.ceil(blur_px / 0.25), 1, max_samples))
    return t + (np.linspace(-half, half, n) if n > 1 else np.zeros(1))


def truth_body_frame(motion: Motion, times: NDArray) -> pd.DataFrame:
    """The ``truth_body`` table of a motion sampled at ``times`` (one row per frame)."""
    R, com = motion.pose(times)
    head = com + R @ motion.body.head_offset
    yaw, pitch, roll = matrix_to_euler(R)
    q = quaternion(R)
    return pd.DataFrame({
        "frame": np.arange(len(times)), "time_s": times,
        "com_x_m": com[:, 0], "com_y_m": com[:, 1], "com_z_m": com[:, 2],
        "head_x_m": head[:, 0], "head_y_m": head[:, 1], "head_z_m": head[:, 2],
        "yaw_deg": np.degrees(yaw), "pitch_deg": np.degrees(pitch), "roll_deg": np.degrees(roll),
        "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
        "phase": [PHASES[i] for i in motion.phase_at(times)],
    })


def render_trial(preset: StudioPreset, spec: TrialSpec, out: Path, name: str,
                 cameras: Sequence[Camera], settings: RenderSettings,
                 progress: Progress | None = None, force: bool = False) -> Motion:
    """Render one trial's videos (one per camera) and write its ground truth."""
    motion = simulate_motion(spec, preset)
    body = preset.body
    static = track_quads(preset, spec.gap_length_m, seed=settings.seed)
    renderers = [Renderer(c, static, supersample=settings.supersample) for c in cameras]
    rng = np.random.default_rng(settings.seed + 1)
    frame_times = np.arange(spec.n_frames) / preset.fps
    R_all, com_all = motion.pose(frame_times)
    tag_centres = com_all + R_all @ np.asarray(body.tag_offset_m)
    corner_rows = []
    writers = [VideoWriter(out / f"{c.name}.mp4", preset.fps, (c.width, c.height), force=force)
               for c in cameras]
    for w in writers:
        w.__enter__()
    try:
        for k, t in enumerate(frame_times):
            times = _shutter_times(motion, t, cameras, preset, settings.max_shutter_samples)
            R_s, com_s = motion.pose(times)
            dynamic = [body_quads(body, R_s[j], com_s[j]) for j in range(len(times))]
            for renderer, writer in zip(renderers, writers, strict=True):
                radiance = renderer.render(dynamic)
                writer.write(finish(radiance, rng=rng, noise_sigma=settings.noise_sigma,
                                    vignetting=settings.vignetting, gain=settings.gain))
                uv = project_tag(renderer.camera, R_all[k], tag_centres[k], body.tag_size_m)
                corner_rows.append(_corner_row(renderer.camera.name, k, body.tag_id, uv,
                                               _visible(renderer, R_all[k], tag_centres[k],
                                                        body.tag_size_m, uv)))
            if progress:
                progress(name, k + 1, spec.n_frames)
    except BaseException as err:
        for w in writers:
            w.__exit__(type(err), err, None)
        raise
    for w in writers:
        w.__exit__(None, None, None)
    _write_trial_truth(out / "truth", name, preset, spec, motion, frame_times, R_all, com_all,
                       tag_centres, corner_rows, force)
    return motion


def _corner_row(camera: str, frame: int, tag_id: int, uv: NDArray, visible: bool) -> dict:
    row = {"camera": camera, "frame": frame, "tag_id": tag_id}
    for i in range(4):
        row[f"u{i}"], row[f"v{i}"] = uv[i]
    row["uc"], row["vc"] = uv[4]
    row["visible"] = visible
    return row


def _write_trial_truth(folder: Path, name, preset, spec, motion, times, R_all, com_all,
                       tag_centres, corner_rows, force) -> None:
    body = preset.body
    body_df = truth_body_frame(motion, times)
    q = quaternion(R_all)
    tags_df = pd.DataFrame({
        "frame": np.arange(len(times)), "tag_id": body.tag_id, "size_m": body.tag_size_m,
        "x_m": tag_centres[:, 0], "y_m": tag_centres[:, 1], "z_m": tag_centres[:, 2],
        "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
    })
    trial_df = pd.DataFrame([{
        "trial": name, "preset": preset.name, "fps": preset.fps, "n_frames": spec.n_frames,
        "gap_length_m": spec.gap_length_m, "gap_depth_m": preset.gap_depth_m,
        "body_length_m": body.template.length_m, "hip_height_m": body.template.hip_height_m,
        "t_encounter_s": motion.t_encounter, "speed_m_s": spec.speed_m_s,
        "v0_m_s": motion.v0, "beta0_deg": np.degrees(motion.beta_encounter),
        "omega0_deg_s": np.degrees(motion.omega_encounter),
        "theta0_deg": abs(np.degrees(motion.yaw_encounter)),
        "head_bridged": motion.head_bridged, "traversed": motion.traversed,
        "outcome": motion.outcome,
        "max_reach_m": motion.max_reach_m,
    }])
    write_table(trial_df, folder / "trial.parquet", TRUTH_TRIAL, force=force)
    write_table(body_df, folder / "body.parquet", TRUTH_BODY, force=force)
    write_table(tags_df, folder / "tags.parquet", TRUTH_TAGS, force=force)
    write_table(pd.DataFrame(corner_rows), folder / "corners.parquet", TRUTH_CORNERS, force=force)


def grid_placement(obj: CalibrationObject, preset: StudioPreset) -> Placement:
    """Where the studio puts a calibration grid: centred under the cameras' aim point."""
    lo, hi = obj.towers[0].lo, obj.towers[0].hi
    centre = (lo + hi) / 2
    aim = np.array([0.10 * preset.view_scale_m, 0.0, 0.0])
    return Placement(np.eye(3), aim - np.array([centre[0], centre[1], 0.0]))


def render_calibration(obj: CalibrationObject, placement: Placement, cameras: Sequence[Camera],
                       out: Path, settings: RenderSettings, force: bool = False) -> pd.DataFrame:
    """Render the calibration object in every camera; returns its true corner table.

    Corner rows are in the object's own frame convention: ``tag_id`` and the projected
    corners of each object tag, with visibility.
    """
    import cv2

    rng = np.random.default_rng(settings.seed + 2)
    quads = calibration_object_quads(obj, placement)
    rows = []
    for cam in cameras:
        renderer = Renderer(cam, quads, supersample=settings.supersample)
        image = finish(renderer.static_image, rng=rng, noise_sigma=settings.noise_sigma,
                       vignetting=settings.vignetting, gain=settings.gain)
        write_atomic(out / f"{cam.name}.png", lambda p, im=image: _imwrite(cv2, p, im),
                     force=force)
        for tag in obj.tags:
            R = placement.R @ tag.R
            centre = placement.apply(tag.centre)
            uv = project_tag(cam, R, centre, tag.size_m)
            rows.append(_corner_row(cam.name, 0, tag.tag_id, uv,
                                    _visible(renderer, R, centre, tag.size_m, uv)))
    return pd.DataFrame(rows)


def _imwrite(cv2, path: Path, image: NDArray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"OpenCV could not write {path}")


def simulate_session(preset: StudioPreset, trials: Sequence[tuple[str, TrialSpec]], out: Path,
                     *, settings: RenderSettings | None = None, force: bool = False,
                     progress: Progress | None = None, jobs: int = 1) -> Path:
    """Write a complete studio session (see the module docstring); returns ``out``.

    With ``jobs > 1`` trials render in that many worker processes (progress is then
    reported per finished trial).
    """
    settings = settings or RenderSettings()
    out = Path(out)
    config = out / "session.toml"
    if config.exists() and not force:
        raise OutputExistsError("a session already exists here", path=out,
                                hint="pass --force to overwrite it, or choose another folder")
    cameras = preset.cameras()
    obj_path = OBJECT_DIR / f"{preset.grid}.toml"
    obj = load_object(obj_path)
    placement = grid_placement(obj, preset)
    (out / "calibration").mkdir(parents=True, exist_ok=True)
    write_atomic(out / "calibration" / "object.toml",
                 lambda p: shutil.copyfile(obj_path, p), force=True)
    calib_truth = render_calibration(obj, placement, cameras, out / "calibration", settings,
                                     force=True)
    write_cameras(cameras, out / "truth" / "cameras.parquet")
    write_table(calib_truth, out / "truth" / "calibration_corners.parquet", TRUTH_CORNERS)
    if jobs <= 1:
        for name, spec in trials:
            render_trial(preset, spec, out / "trials" / name, name, cameras, settings,
                         progress, force=True)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(render_trial, preset, spec, out / "trials" / name, name,
                                   cameras, settings, None, True): (name, spec)
                       for name, spec in trials}
            for done, fut in enumerate(as_completed(futures), 1):
                fut.result()
                if progress:
                    progress(futures[fut][0], done, len(trials))
    write_atomic(config, lambda p: p.write_text(_session_toml(preset, trials, cameras,
                                                               placement)), force=True)
    return out


def body_toml(preset: StudioPreset) -> list[str]:
    """The ``[body]`` table of a preset's simulated body (gaptrack.body.model format)."""
    body = preset.body
    tb = body.template
    lines = ["[body]", f'name = "{preset.name}"', f"length_m = {tb.length_m}",
             f"mass_kg = {tb.mass_kg}", f"hip_height_m = {tb.hip_height_m}"]
    if tb.inertia_kg_m2 is not None:
        lines.append(f"inertia_kg_m2 = {tb.inertia_kg_m2}")
    head = ", ".join(f"{v}" for v in body.head_offset)
    offset = ", ".join(f"{v}" for v in body.tag_offset_m)
    box = ", ".join(f"{v}" for v in (body.length_m, body.width_m, body.thickness_m))
    return [*lines, f"head_m = [{head}]", f"box_m = [{box}]", "", "[[body.tags]]",
            f"id = {body.tag_id}",
            f"size_m = {body.tag_size_m}", f"position_m = [{offset}]", ""]


def _session_toml(preset: StudioPreset, trials, cameras, placement: Placement) -> str:
    """The pipeline config of a studio session (track placed in the calibration frame)."""
    # the calibration (object) frame relates to the track frame by X_track = R X_obj + p,
    # so the track origin sits at -R^T p in the calibration frame
    origin = -placement.R.T @ placement.p
    lines = [
        "# Pipeline config written by `gaptrack simulate` (synthetic studio).",
        "[session]", f'preset = "{preset.name}"', f"fps = {preset.fps}",
        "cameras = [" + ", ".join(f'"{c.name}"' for c in cameras) + "]", "",
        "[calibration]", 'object = "calibration/object.toml"',
        'images = "calibration/{camera}.png"', "",
        "[track]", "# the track frame in the calibration frame: origin and yaw of +x",
        f"origin_m = [{origin[0]:.6f}, {origin[1]:.6f}, {origin[2]:.6f}]", "yaw_deg = 0.0",
        f"width_m = {preset.track_width_m}", f"gap_depth_m = {preset.gap_depth_m:.6f}", "",
        *body_toml(preset),
    ]
    for name, spec in trials:
        gap = "inf" if not np.isfinite(spec.gap_length_m) else f"{spec.gap_length_m:.6f}"
        lines += ["[[trial]]", f'name = "{name}"', f'folder = "trials/{name}"',
                  f"gap_length_m = {gap}", ""]
    return "\n".join(lines)


__all__ = ["RenderSettings", "render_calibration", "render_trial",
           "simulate_session"]
