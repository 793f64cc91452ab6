"""Poses that must not be plausible wrong numbers (issue 17): a single-camera tag's
mirror-image pose."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

import gaptrack.reconstruct.run as run
from gaptrack.config import load_config
from gaptrack.geometry import Camera, euler_to_matrix, matrix_to_euler
from gaptrack.reconstruct.pose import fit_poses

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
ANIMAL = load_config(PIPELINES / "animal.toml")
# a camera straight above the track and one from the side: a body pitched by 5 degrees
# shows its tag nearly face-on to the first
TOP = Camera.look_at("dorsal1", [0.0, 0.0, 0.5], [0.0, 0.0, 0.0], width=1280, height=1024,
                     focal_px=5000.0, up=(1.0, 0.0, 0.0))
SIDE = Camera.look_at("dorsal2", [0.35, -0.3, 0.35], [0.0, 0.0, 0.0], width=1280,
                      height=1024, focal_px=5000.0)


def _corners(cameras, config, R, p, rng, sigma_px):
    """Noisy pixels (C, N, 4 T, 2) of the body's T tags at body poses R (N, 3, 3), p (N, 3)."""
    model = np.vstack([tag.corners() for tag in config.body.tags])
    world = p[:, None] + np.einsum("nij,pj->npi", R, model)
    return np.stack([c.project(world) for c in cameras]) + rng.normal(
        0, sigma_px, (len(cameras), *world.shape[:2], 2))


def _detections(cameras, config, uv, keep=None) -> pd.DataFrame:
    """The detections table of pixels (C, N, 4 T, 2); ``keep(c, frame)`` says whether
    camera ``c`` saw the frame (default: every camera every frame)."""
    rows = []
    for c, cam in enumerate(cameras):
        for f in range(uv.shape[1]):
            if keep is not None and not keep(c, f):
                continue
            for t, tag in enumerate(config.body.tags):
                q = uv[c, f, 4 * t:4 * t + 4]
                rows.append({"camera": cam.name, "frame": f, "tag_id": tag.tag_id,
                             **{f"{a}{i}": q[i, k] for i in range(4)
                                for k, a in enumerate("uv")}})
    return pd.DataFrame(rows)


def _estimate(monkeypatch, cameras, config, detections, n_frames):
    monkeypatch.setattr(run, "probe", lambda path: type("Info", (), {"n_frames": n_frames}))
    by_camera = {c.name: Path(f"{c.name}.mp4") for c in cameras}
    return run.estimate_poses(detections, by_camera, list(cameras), config)


def _rotations(table: pd.DataFrame) -> np.ndarray:
    return euler_to_matrix(*np.radians(table[["yaw_deg", "pitch_deg", "roll_deg"]]
                                       .to_numpy(float).T))


def _angle_deg(A, B) -> np.ndarray:
    return np.degrees(np.linalg.norm(
        Rotation.from_matrix(np.swapaxes(A, -1, -2) @ B).as_rotvec(), axis=-1))


def _face_on_trial(seed, n=200, every=8):
    """The animal's tag pitched by 5 +- 1 degrees below a camera looking straight down,
    0.3 px corner noise; every ``every``-th frame also seen by a side camera. Returns
    detections, the true body rotations and whether each frame has the side camera."""
    rng = np.random.default_rng(seed)
    f = np.arange(n)
    pitch = np.radians(5.0 + np.sin(2 * np.pi * f / 100))
    R = np.stack([euler_to_matrix(0.3 + 0.002 * k, b, 0.0) for k, b in zip(f, pitch,
                                                                         strict=True)])
    p = np.column_stack([-0.02 + 1e-4 * f, np.zeros(n), np.full(n, 0.005)])
    uv = _corners([TOP, SIDE], ANIMAL, R, p, rng, 0.3)
    both = f % every == 0
    return _detections([TOP, SIDE], ANIMAL, uv, keep=lambda c, k: c == 0 or both[k]), R, both


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_face_on_tag_in_one_camera_never_flips_its_pitch(monkeypatch, seed):
    """Single-camera frames of a nearly face-on tag, two-camera frames every 8th frame:
    no kept pitch is the mirror image's (sign flipped); frames the neighbours cannot
    decide have no pose and are counted in a warning; the errors of the kept frames
    scatter as their reported s.d. says (the code before took the mirror image in 22 %
    of the single-camera frames, 4.5 degrees scatter against 1.2 reported)."""
    det, R_true, both = _face_on_trial(seed)
    poses, body, warnings = _estimate(monkeypatch, [TOP, SIDE], ANIMAL, det, len(both))
    true_pitch = np.degrees(matrix_to_euler(R_true)[1])
    expected_warnings = []
    for name, table in (("tag 2615", poses), ("body", body)):
        kept = ~both & np.isfinite(table.pitch_deg.to_numpy())
        pitch = table.pitch_deg.to_numpy()[kept]
        assert (np.abs(pitch - true_pitch[kept]) < np.abs(pitch + true_pitch[kept])).all()
        assert kept.sum() >= 0.85 * (~both).sum()
        error = pitch - true_pitch[kept]
        assert 0.7 < np.std(error) / np.mean(table.sd_pitch_deg.to_numpy()[kept]) < 1.4
        dropped = ~both & ~kept
        assert (table.n_cameras.to_numpy()[dropped] == 0).all()
        if dropped.any():
            expected_warnings.append(f"{name}: {dropped.sum()} single-camera frame(s) left "
                                     "without a pose: two mirror-image poses fit")
    mirror_warnings = [w for w in warnings if "mirror-image" in w]
    assert len(mirror_warnings) == len(expected_warnings)
    for got, start in zip(mirror_warnings, expected_warnings, strict=True):
        assert got.startswith(start)


def test_ambiguous_frames_with_no_neighbour_to_decide_have_no_pose(monkeypatch):
    """The same tag seen by one camera only: nothing tells the two images apart, so no
    frame gets a pose (rather than a coin flip of the noise), and the warning says so."""
    det, R_true, _ = _face_on_trial(3, n=40, every=1)
    det = det[det.camera == "dorsal1"]
    poses, body, warnings = _estimate(monkeypatch, [TOP, SIDE], ANIMAL, det, len(R_true))
    assert body.pitch_deg.isna().all() and poses.pitch_deg.isna().all()
    assert (body.n_tags == 1).all() and (body.n_cameras == 0).all()
    assert warnings[0] == (
        "tag 2615: 40 single-camera frame(s) left without a pose: two mirror-image poses "
        "fit equally well and no unambiguous frame within 25 frames tells them apart "
        "(frames 0-39; 0 other such frame(s) decided by their neighbours)")


def test_mirror_decisions_do_not_depend_on_how_frames_arrive(monkeypatch):
    """Frames fitted in chunks as detection segments arrive give the tables of one fit of
    all frames: an ambiguous frame fitted in one chunk (9-12, before the two-camera
    frame 16 is in) stays undecided until all frames are in, then takes the right
    image."""
    det, R_true, _ = _face_on_trial(4, n=60)
    n = len(R_true)
    expected = _estimate(monkeypatch, [TOP, SIDE], ANIMAL, det, n)
    solver = run.PoseSolver({c.name: Path(f"{c.name}.mp4") for c in (TOP, SIDE)},
                            [TOP, SIDE], ANIMAL)
    for camera, (start, stop) in [("dorsal1", (0, 13)), ("dorsal2", (0, 30)),
                                  ("dorsal1", (13, 41)), ("dorsal2", (30, None)),
                                  ("dorsal1", (41, None))]:
        part = det[(det.camera == camera) & (det.frame >= start)
                   & (det.frame < (n if stop is None else stop))]
        solver.add_segment(camera, (start, stop), part)
        if camera == "dorsal2" and start == 0:
            assert sorted(solver.solved) == list(range(13))
            assert all("_mirror" in solver.solved[f][1] for f in range(9, 13))
    got = solver.finish()
    pitch = got[1].pitch_deg.to_numpy()[9:13]
    true_pitch = np.degrees(matrix_to_euler(R_true[9:13])[1])
    assert (np.abs(pitch - true_pitch) < 3).all()
    pd.testing.assert_frame_equal(got[0], expected[0], rtol=1e-12, atol=1e-12)
    pd.testing.assert_frame_equal(got[1], expected[1], rtol=1e-12, atol=1e-12)
    assert got[2] == expected[2]


@pytest.mark.parametrize("tilt_deg, noise_px, ambiguous", [(5.0, 0.3, True),
                                                           (45.0, 0.05, False)])
def test_fit_poses_returns_the_mirror_image_of_an_ambiguous_single_camera_pose(
        tilt_deg, noise_px, ambiguous):
    """A nearly face-on tag in one camera: the pose comes with its mirror image, and the
    truth is near one of the two; a strongly tilted tag has no mirror image that fits."""
    rng = np.random.default_rng(5)
    n = 50
    R = np.stack([euler_to_matrix(rng.uniform(-3, 3), np.radians(tilt_deg), 0.0)
                  for _ in range(n)])
    p = np.column_stack([rng.uniform(-0.02, 0.02, (n, 2)), np.zeros(n)])
    uv = _corners([TOP], ANIMAL, R, p, rng, noise_px)
    batch = fit_poses([TOP], ANIMAL.body.tags[0].corners(), uv)
    assert batch.ambiguous.all() == ambiguous and batch.ambiguous.any() == ambiguous
    nearest = np.minimum(_angle_deg(batch.R, R),
                         _angle_deg(batch.mirror.R, R) if ambiguous else np.inf)
    assert nearest.max() < 8 * np.degrees(np.linalg.norm(batch.sd_angles_rad, axis=1)).max()
    pose = batch.pose(0)
    assert (pose.mirror is not None) == ambiguous and pose.single_camera
