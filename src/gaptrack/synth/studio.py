"""The synthetic studio: complete sessions with media, ground truth and a pipeline config.

``simulate_session`` writes::

    OUT/session.toml                     pipeline config for the session
    OUT/calibration/<camera>.png         Lego-grid image per camera
    OUT/calibration/object.toml          the grid's definition (copied)
    OUT/truth/cameras.parquet            true cameras (track frame)
    OUT/truth/calibration_corners.parquet  true grid-tag corners per camera
    OUT/truth/render.toml                render settings and hazards used
    OUT/trials/<trial>/<camera>.mp4      one video per camera (media "mp4"), or
    OUT/trials/<trial>/<camera>/<camera>_000000.png ...  numbered frames per camera
                                         ("png-sequence": 8 bit; "png12-sequence":
                                         16-bit PNG of 12-bit values)
    OUT/trials/<trial>/truth/{trial,body,tags,corners}.parquet
    OUT/trials/<trial>/truth/segments.parquet  the tail's angle (bodies with a tail)

Every file (and frame folder) is written atomically; existing sessions are only replaced
with ``force``. The media format changes nothing else: the same settings and seed give
the same scene, noise and truth in every format.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from gaptrack.calibration.objects import OBJECT_DIR, CalibrationObject, load_object
from gaptrack.config import TrackMarker
from gaptrack.errors import ConfigError, OutputExistsError
from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import matrix_to_euler
from gaptrack.io.atomic import write_atomic
from gaptrack.io.cameras import write_cameras
from gaptrack.io.media import VideoWriter
from gaptrack.io.sequence import SequenceWriter
from gaptrack.io.tables import (
    TRUTH_BODY,
    TRUTH_CORNERS,
    TRUTH_SEGMENTS,
    TRUTH_TAGS,
    TRUTH_TRIAL,
    write_table,
)
from gaptrack.synth.hazards import Hazards
from gaptrack.synth.presets import BodySpec, StudioPreset, TagSpec
from gaptrack.synth.render import Quad, Renderer, finish
from gaptrack.synth.scenes import (
    FLAT_WHITE,
    Placement,
    body_quads,
    calibration_object_quads,
    marker_quads,
    tag_poses,
    track_markers,
    track_quads,
)
from gaptrack.synth.trial import PHASES, Motion, TrialSpec, simulate_motion
from gaptrack.tags.codebook import TAG_CORNERS

Progress = Callable[[str, int, int], None]
"""Callback ``progress(task, done, total)`` for long renders."""

MEDIA = {"mp4": 8, "png-sequence": 8, "png12-sequence": 12}
"""Trial media formats the studio writes, with their bit depth: H.264 video (at
``hazards.crf``) or a folder of lossless numbered PNG frames per camera."""


def check_media(media: str) -> int:
    """The bit depth of a studio media format; ConfigError for an unknown one."""
    if media not in MEDIA:
        raise ConfigError(f"unknown studio media format {media!r} (formats: "
                          f"{', '.join(MEDIA)})")
    return MEDIA[media]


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
        Exposure multiplier on radiance (``hazards.white_level``, when set, replaces it).
    seed : int
        Seed of every random choice (noise, textures).
    hazards : Hazards or None
        Footage hazards (:mod:`gaptrack.synth.hazards`); None: the preset's. The
        calibration images share the cameras' exposure and focus (white level, blur).
    track_markers : bool
        Render the BEEtags stuck on the track (:func:`gaptrack.synth.scenes.track_markers`)
        in the trial frames.
    """

    supersample: int = 3
    max_shutter_samples: int = 4
    noise_sigma: float = 2.0
    vignetting: float = 0.25
    gain: float = 1.0
    seed: int = 0
    hazards: Hazards | None = None
    track_markers: bool = True

    def resolved(self, preset: StudioPreset | None = None) -> RenderSettings:
        """These settings with ``hazards`` filled in: the preset's (no preset: none)."""
        if self.hazards is not None:
            return self
        return replace(self, hazards=Hazards.none() if preset is None else preset.hazards)

    @property
    def effective_gain(self) -> float:
        """The exposure gain used: from ``hazards.white_level`` if set, else ``gain``."""
        return (self.hazards or Hazards.none()).gain(FLAT_WHITE, self.gain)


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
             uv: NDArray, extra: Sequence[Quad] = ()) -> bool:
    """Whether all four corners are in the image, face the camera and are unoccluded.

    ``extra`` are moving occluders (the body, an antenna); the tag's own quad may be
    among them (its corners lie on it, within the occlusion tolerance).
    """
    cam = renderer.camera
    inside = bool(np.all((uv[:4, 0] >= 0) & (uv[:4, 0] <= cam.width - 1)
                         & (uv[:4, 1] >= 0) & (uv[:4, 1] <= cam.height - 1)))
    if not inside or np.dot(R[:, 2], cam.centre - centre) <= 0:
        return False
    world = centre + (TAG_CORNERS * size) @ R.T
    return not bool(renderer.occluded(world, extra=extra).any())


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


class TrialRender:
    """One trial rendered frame by frame in memory: its motion, truth and camera images.

    Videos (:func:`render_trial`) and in-memory benchmark frames
    (:func:`gaptrack.synth.benchset.trial_frames`) both come from :meth:`frames`.

    Attributes
    ----------
    motion : Motion
    times : ndarray, shape (F,)
        Frame times (s).
    R, com : ndarray, shapes (F, 3, 3) and (F, 3)
        Body pose at each frame time.
    tail_angle : ndarray, shape (F,) or None
        Tail angle at each frame time (rad; None: no tail).
    tags : list of (TagSpec, ndarray (F, 3, 3), ndarray (F, 3))
        Every tag's world pose at each frame time (:func:`gaptrack.synth.scenes.tag_poses`).
    hazards : Hazards
        The hazards rendered (the settings', else the preset's).
    """

    def __init__(self, preset: StudioPreset, spec: TrialSpec, cameras: Sequence[Camera],
                 settings: RenderSettings):
        self.preset, self.spec = preset, spec
        self.settings = settings.resolved(preset)
        self.hazards: Hazards = self.settings.hazards
        self.motion = simulate_motion(spec, preset)
        self.times = np.arange(spec.n_frames) / preset.fps
        self.R, self.com = self.motion.pose(self.times)
        self.tail_angle = self._tail_angle(self.times)
        self.tags = tag_poses(preset.body, self.R, self.com, self.tail_angle)
        static = track_quads(preset, spec.gap_length_m, seed=settings.seed)
        if settings.track_markers:
            static += marker_quads(track_markers(preset), spec.gap_length_m)
        self._renderers = [Renderer(c, static, supersample=settings.supersample)
                           for c in cameras]
        self._rng = np.random.default_rng(settings.seed + 1)

    def _tail_angle(self, times: NDArray) -> NDArray | None:
        return None if self.motion.tail is None else self.motion.tail.angle(times)

    def _body(self, R: NDArray, com: NDArray, t: float, tail_angle: float | None
              ) -> list[Quad]:
        phase = 2 * np.pi * self.preset.stride_hz * t + self.spec.phase
        return body_quads(self.preset, R, com, hazards=self.hazards, stride_phase=phase,
                          tail_angle=tail_angle)

    def frames(self, bit_depth: int = 8
               ) -> Iterator[tuple[list[NDArray[np.unsignedinteger]], list[dict]]]:
        """Per frame: one image per camera and the frame's ``truth_corners`` rows.

        Images are uint8, or uint16 for ``bit_depth`` above 8 (the same scene and noise,
        quantised to ``bit_depth`` bits). Iterate once: the sensor noise continues from
        one pass to the next.
        """
        s = self.settings
        cameras = [r.camera for r in self._renderers]
        for k, t in enumerate(self.times):
            times = _shutter_times(self.motion, t, cameras, self.preset, s.max_shutter_samples)
            R_s, com_s = self.motion.pose(times)
            tail_s = self._tail_angle(times)
            dynamic = [self._body(R_s[j], com_s[j], times[j],
                                  None if tail_s is None else tail_s[j])
                       for j in range(len(times))]
            at_frame = self._body(self.R[k], self.com[k], t,
                                  None if self.tail_angle is None else self.tail_angle[k])
            images, rows = [], []
            for renderer in self._renderers:
                images.append(finish(renderer.render(dynamic), rng=self._rng,
                                     noise_sigma=s.noise_sigma, vignetting=s.vignetting,
                                     gain=s.effective_gain, bit_depth=bit_depth,
                                     blur_sigma=self.hazards.blur_sigma_px))
                for tag, R_tag, centre in self.tags:
                    uv = project_tag(renderer.camera, R_tag[k], centre[k], tag.size_m)
                    visible = _visible(renderer, R_tag[k], centre[k], tag.size_m, uv,
                                       at_frame)
                    rows.append(_corner_row(renderer.camera.name, k, tag.tag_id, uv, visible))
            yield images, rows


def render_trial(preset: StudioPreset, spec: TrialSpec, out: Path, name: str,
                 cameras: Sequence[Camera], settings: RenderSettings,
                 progress: Progress | None = None, force: bool = False,
                 media: str = "mp4") -> Motion:
    """Render one trial's media (one video or frame folder per camera, :data:`MEDIA`) and
    its truth."""
    bit_depth = check_media(media)
    trial = TrialRender(preset, spec, cameras, settings)
    corner_rows = []
    with ExitStack() as stack:
        if media == "mp4":
            writers = [VideoWriter(out / f"{c.name}.mp4", preset.fps, (c.width, c.height),
                                   crf=trial.hazards.crf, force=force) for c in cameras]
        else:
            writers = [SequenceWriter(out / c.name, f"{c.name}_", force=force)
                       for c in cameras]
        for writer in writers:
            stack.enter_context(writer)
        for k, (images, rows) in enumerate(trial.frames(bit_depth)):
            for writer, image in zip(writers, images, strict=True):
                writer.write(image)
            corner_rows.extend(rows)
            if progress:
                progress(name, k + 1, spec.n_frames)
    _write_trial_truth(out / "truth", name, preset, spec, trial, corner_rows, force)
    return trial.motion


def _corner_row(camera: str, frame: int, tag_id: int, uv: NDArray, visible: bool) -> dict:
    row = {"camera": camera, "frame": frame, "tag_id": tag_id}
    for i in range(4):
        row[f"u{i}"], row[f"v{i}"] = uv[i]
    row["uc"], row["vc"] = uv[4]
    row["visible"] = visible
    return row


def truth_tags_frame(tags: Sequence[tuple[TagSpec, NDArray, NDArray]]) -> pd.DataFrame:
    """The ``truth_tags`` table of tag poses (:attr:`TrialRender.tags`), by frame then tag."""
    parts = []
    for tag, R, centre in tags:
        q = quaternion(R)
        parts.append(pd.DataFrame({
            "frame": np.arange(len(centre)), "tag_id": tag.tag_id, "size_m": tag.size_m,
            "x_m": centre[:, 0], "y_m": centre[:, 1], "z_m": centre[:, 2],
            "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
        }))
    return pd.concat(parts).sort_values("frame", kind="stable").reset_index(drop=True)


def truth_segments_frame(motion: Motion, times: NDArray, name: str) -> pd.DataFrame:
    """The ``truth_segments`` table of a motion's tail sampled at ``times``."""
    return pd.DataFrame({
        "frame": np.arange(len(times)), "time_s": times, "segment": name,
        "angle_deg": np.degrees(motion.tail.angle(times)),
        "angular_velocity_deg_s": np.degrees(motion.tail.rate(times)),
    })


def _write_trial_truth(folder: Path, name: str, preset: StudioPreset, spec: TrialSpec,
                       trial: TrialRender, corner_rows: list[dict], force: bool) -> None:
    body, motion = preset.body, trial.motion
    body_df = truth_body_frame(motion, trial.times)
    tail = motion.tail
    actuated = tail is not None and tail.actuated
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
        "tail_actuation_s": tail.onset_s - motion.t_encounter if actuated else np.nan,
        "tail_peak_speed_deg_s": np.degrees(tail.peak_speed) if actuated else np.nan,
    }])
    write_table(trial_df, folder / "trial.parquet", TRUTH_TRIAL, force=force)
    write_table(body_df, folder / "body.parquet", TRUTH_BODY, force=force)
    write_table(truth_tags_frame(trial.tags), folder / "tags.parquet", TRUTH_TAGS, force=force)
    write_table(pd.DataFrame(corner_rows), folder / "corners.parquet", TRUTH_CORNERS, force=force)
    if tail is not None:
        write_table(truth_segments_frame(motion, trial.times, body.tail.name),
                    folder / "segments.parquet", TRUTH_SEGMENTS, force=force)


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
    corners of each object tag, with visibility. Of the hazards, the exposure
    (``white_level``) and the defocus blur apply: the grid is printed, matte and clear.
    """
    import cv2

    settings = settings.resolved()
    rng = np.random.default_rng(settings.seed + 2)
    quads = calibration_object_quads(obj, placement)
    rows = []
    for cam in cameras:
        renderer = Renderer(cam, quads, supersample=settings.supersample)
        image = finish(renderer.static_image, rng=rng, noise_sigma=settings.noise_sigma,
                       vignetting=settings.vignetting, gain=settings.effective_gain,
                       blur_sigma=settings.hazards.blur_sigma_px)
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
                     progress: Progress | None = None, jobs: int = 1,
                     media: str = "mp4", individuals: Mapping[str, BodySpec] | None = None,
                     individual_of: Mapping[str, str] | None = None) -> Path:
    """Write a complete studio session (see the module docstring); returns ``out``.

    With ``jobs > 1`` trials render in that many worker processes (progress is then
    reported per finished trial). The hazards are the settings', else the preset's.
    ``media`` is the trials' format (:data:`MEDIA`).

    ``individuals`` (name -> body: its own tag ID, tag offset, size) makes a session of
    several individuals: trial ``t`` is run by ``individual_of[t]``, and the config gets
    one ``[individuals.<name>]`` body each (the preset's body as the ``[body]`` defaults)
    but says nowhere who ran which trial: the pipeline tells it from the tags seen.

    Raises
    ------
    ConfigError
        For an unknown media format, or a trial without an individual of ``individuals``.
    OutputExistsError
        If a session exists in ``out`` and not ``force``.
    """
    check_media(media)
    individuals = dict(individuals or {})
    individual_of = dict(individual_of or {})
    if individuals:
        lost = [n for n, _ in trials if individual_of.get(n) not in individuals]
        if lost:
            raise ConfigError(f"trial(s) {', '.join(lost)} have no individual of "
                              f"{', '.join(individuals)}", hint="map every trial to one")

    def run_by(name: str) -> StudioPreset:
        """The preset with the body of the individual that runs trial ``name``."""
        return replace(preset, body=individuals[individual_of[name]]) if individuals else preset
    settings = (settings or RenderSettings()).resolved(preset)
    out = Path(out)
    config = out / "session.toml"
    if config.exists() and not force:
        raise OutputExistsError("a session already exists here", path=out,
                                hint="pass --force to overwrite it, or choose another folder")
    cameras = preset.cameras()
    obj_path = (Path(preset.grid) if preset.grid.endswith(".toml")
                else OBJECT_DIR / f"{preset.grid}.toml")
    obj = load_object(obj_path)
    placement = grid_placement(obj, preset)
    (out / "calibration").mkdir(parents=True, exist_ok=True)
    write_atomic(out / "calibration" / "object.toml",
                 lambda p: shutil.copyfile(obj_path, p), force=True)
    calib_truth = render_calibration(obj, placement, cameras, out / "calibration", settings,
                                     force=True)
    write_cameras(cameras, out / "truth" / "cameras.parquet")
    write_table(calib_truth, out / "truth" / "calibration_corners.parquet", TRUTH_CORNERS)
    write_atomic(out / "truth" / "render.toml",
                 lambda p: p.write_text(render_toml(preset, settings)), force=True)
    if jobs <= 1:
        for name, spec in trials:
            render_trial(run_by(name), spec, out / "trials" / name, name, cameras, settings,
                         progress, force=True, media=media)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(render_trial, run_by(name), spec, out / "trials" / name, name,
                                   cameras, settings, None, True, media): (name, spec)
                       for name, spec in trials}
            for done, fut in enumerate(as_completed(futures), 1):
                fut.result()
                if progress:
                    progress(futures[fut][0], done, len(trials))
    write_atomic(config, lambda p: p.write_text(_session_toml(preset, trials, cameras,
                                                               placement, individuals)),
                 force=True)
    return out


def render_toml(preset: StudioPreset, settings: RenderSettings) -> str:
    """``truth/render.toml``: the preset, render settings and hazards of a session."""
    settings = settings.resolved(preset)
    lines = ["# Render settings of a studio session (gaptrack.synth.studio.RenderSettings).",
             "[render]", f'preset = "{preset.name}"', f"supersample = {settings.supersample}",
             f"max_shutter_samples = {settings.max_shutter_samples}",
             f"noise_sigma = {settings.noise_sigma!r}", f"vignetting = {settings.vignetting!r}",
             f"gain = {settings.effective_gain!r}", f"seed = {settings.seed}",
             f"track_markers = {str(settings.track_markers).lower()}", ""]
    return "\n".join(lines) + "\n" + settings.hazards.to_toml()


def body_toml(preset: StudioPreset, *, tags: bool = True) -> list[str]:
    """The ``[body]`` table of a preset's simulated body (gaptrack.body.model format);
    without ``tags``, no ``[[body.tags]]`` (the defaults of individuals' bodies)."""
    lines = _body_lines(preset.body, "body", [f'name = "{preset.name}"'])
    return lines if tags else lines[:lines.index("[[body.tags]]")]


def individuals_toml(individuals: Mapping[str, BodySpec]) -> list[str]:
    """One ``[individuals.<name>]`` table (with its tag) per simulated individual."""
    return [line for name, body in individuals.items()
            for line in _body_lines(body, f'individuals."{name}"', [])]


def _body_lines(body: BodySpec, table: str, first: list[str]) -> list[str]:
    """The body table ``[table]`` of a simulated body, then its ``[[table.tags]]`` and any
    ``[[table.segments]]`` (the tail, gaptrack.body.model format)."""
    tb = body.template
    lines = [f"[{table}]", *first, f"length_m = {tb.length_m}",
             f"mass_kg = {tb.mass_kg}", f"hip_height_m = {tb.hip_height_m}"]
    if tb.inertia_kg_m2 is not None:
        lines.append(f"inertia_kg_m2 = {tb.inertia_kg_m2}")
    box = _floats((body.length_m, body.width_m, body.thickness_m))
    tags = "[[body.tags]]" if table == "body" else f"[[{table}.tags]]"
    lines += [f"head_m = [{_floats(body.head_offset)}]", f"box_m = [{box}]", ""]
    for tag in body.tags:
        lines += [tags, *_tag_lines(tag, rotation=any(tag.rotation)), ""]
    if body.tail is not None:
        tail = body.tail
        lines += [f"[[{table}.segments]]", f'name = "{tail.name}"',
                  f"hinge_m = [{_floats(tail.hinge_m)}]", 'rotation = "sagittal"']
        for tag in tail.tags:
            lines += [f"[[{table}.segments.tags]]", *_tag_lines(tag, rotation=True)]
        lines.append("")
    return lines


def _floats(values) -> str:
    return ", ".join(f"{float(v)}" for v in values)


def _tag_lines(tag: TagSpec, *, rotation: bool) -> list[str]:
    """The keys of one ``[[...tags]]`` table; ``rotation_deg`` only with ``rotation``."""
    lines = [f"id = {tag.tag_id}", f"size_m = {tag.size_m}",
             f"position_m = [{_floats(tag.position_m)}]"]
    if rotation:
        degrees = np.round(np.degrees(tag.rotation), 9)
        lines.append(f"rotation_deg = [{_floats(degrees + 0.0)}]")
    return lines


def markers_toml(markers: Sequence[TrackMarker]) -> list[str]:
    """``[[track.markers]]`` tables of track markers (``gaptrack track locate``)."""
    lines = ["# BEEtags on the track surfaces (x from the surface's gap edge), for "
             "`gaptrack track locate`"]
    for m in markers:
        lines += ["[[track.markers]]", f"tag_id = {m.tag_id}", f"side_m = {m.side_m:.6f}",
                  f'surface = "{m.surface}"',
                  f"offset_m = [{m.offset[0]:.6f}, {m.offset[1]:.6f}]",
                  f"yaw_deg = {np.degrees(m.yaw):.6f}", ""]
    return lines


def _session_toml(preset: StudioPreset, trials, cameras, placement: Placement,
                  individuals: Mapping[str, BodySpec]) -> str:
    """The pipeline config of a studio session (track placed in the calibration frame;
    with ``individuals``, one body each and the preset's as the defaults)."""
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
        *markers_toml(track_markers(preset)), *body_toml(preset, tags=not individuals),
        *individuals_toml(individuals),
    ]
    for name, spec in trials:
        gap = "inf" if not np.isfinite(spec.gap_length_m) else f"{spec.gap_length_m:.6f}"
        condition = ([] if preset.body.tail is None else
                     [f'condition = "tail {"on" if spec.tail_actuated else "off"}"'])
        lines += ["[[trial]]", f'name = "{name}"', f'folder = "trials/{name}"',
                  f"gap_length_m = {gap}", *condition, ""]
    return "\n".join(lines)


__all__ = ["MEDIA", "RenderSettings", "TrialRender", "individuals_toml", "render_calibration",
           "render_toml", "render_trial", "simulate_session"]
