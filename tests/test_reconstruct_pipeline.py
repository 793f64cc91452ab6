"""End-to-end reconstruction of the studio's sample trials against their exact truth."""

from __future__ import annotations

import dataclasses
from itertools import islice
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from gaptrack.calibration import calibrate_images, load_object
from gaptrack.cli import app
from gaptrack.config import load_config
from gaptrack.errors import InputError
from gaptrack.geometry import Camera
from gaptrack.io.media import VideoWriter, iter_frames
from gaptrack.io.tables import BODY, POSES, TRUTH_BODY, read_table
from gaptrack.reconstruct.run import reconstruct_trial

SAMPLES = Path(__file__).resolve().parents[1] / "sample_videos"
LIMITS = {"animal": {"com": 1.0, "head": 1.5, "pitch": 0.7},
          "robot": {"com": 2.0, "head": 3.0, "pitch": 0.7}}


def _session(name):
    folder = SAMPLES / name
    cfg = load_config(folder / "session.toml")
    cals = calibrate_images(load_object(folder / "calibration" / "object.toml"),
                            {c: folder / "calibration" / f"{c}.png" for c in cfg.cameras})
    return cfg, [c.camera for c in cals]


@pytest.fixture(scope="module", params=["animal", "robot"])
def reconstructed(request):
    cfg, cameras = _session(request.param)
    trial = cfg.trials[0]
    videos = [trial.folder / f"{c}.mp4" for c in cfg.cameras]
    return request.param, cfg, reconstruct_trial(videos, cameras, cfg, jobs=1,
                                                 gap_length_m=trial.gap_length_m,
                                                 trial_name=trial.name)


def test_accuracy_against_truth(reconstructed):
    """CoM, head and pitch errors (track frame) with gaptrack's own calibration."""
    name, cfg, result = reconstructed
    truth = read_table(cfg.trials[0].folder / "truth" / "body.parquet", TRUTH_BODY)
    m = result.body.merge(truth, on="frame", suffixes=("", "_t"))
    m = m[m.n_cameras >= 2]
    assert len(m) > 0.8 * len(truth)

    def rms(prefix):
        return 1e3 * np.sqrt(np.mean(sum((m[f"{prefix}_{a}_m"] - m[f"{prefix}_{a}_m_t"]) ** 2
                                         for a in "xyz")))

    assert rms("com") <= LIMITS[name]["com"]
    assert rms("head") <= LIMITS[name]["head"]
    assert np.sqrt(np.mean((m.pitch_deg - m.pitch_deg_t) ** 2)) <= LIMITS[name]["pitch"]
    assert not result.warnings


def test_initial_conditions_and_outcome_match_truth(reconstructed):
    """Issue 6's tolerances, against the same definitions applied to the exact truth."""
    from gaptrack.kinematics import classify_trial

    _, cfg, result = reconstructed
    trial = cfg.trials[0]
    truth_body = read_table(trial.folder / "truth" / "body.parquet", TRUTH_BODY)
    true = classify_trial(truth_body, trial=trial.name, fps=cfg.fps, model=cfg.body,
                          gap_length_m=trial.gap_length_m, gap_depth_m=cfg.track.gap_depth_m,
                          track_width_m=cfg.track.width_m).iloc[0]
    got = result.trial.iloc[0]
    studio = pd.read_parquet(trial.folder / "truth" / "trial.parquet").iloc[0]
    assert got.status == "ok" and got.outcome == true.outcome == studio.outcome
    assert got.head_bridged == true.head_bridged == studio.head_bridged
    assert got.v0_m_s == pytest.approx(true.v0_m_s, rel=0.02)
    assert abs(got.beta0_deg - true.beta0_deg) <= 1.0
    assert abs(got.omega0_deg_s - true.omega0_deg_s) <= 15.0
    if not got.head_bridged:
        assert got.max_reach_m == pytest.approx(studio.max_reach_m, rel=0.03)
    assert list(result.kinematics.frame) == list(result.body.frame)


def test_tables_follow_their_schemas_and_mark_gaps(reconstructed):
    _, cfg, result = reconstructed
    assert list(result.poses.columns) == POSES.names
    assert list(result.body.columns) == BODY.names
    unseen = result.body[result.body.n_cameras == 0]
    assert unseen[["com_x_m", "pitch_deg", "head_z_m"]].isna().all().all()
    assert len(result.body) == result.body.frame.max() + 1  # one row per frame, no gaps
    assert result.body.time_s.iloc[1] == pytest.approx(1 / cfg.fps)


def _short_copy(src: Path, dst: Path, start: int, stop: int) -> Path:
    frames = [f for _, f in islice(iter_frames(src), start, stop)]
    with VideoWriter(dst, 500.0, (frames[0].shape[1], frames[0].shape[0])) as w:
        for f in frames:
            w.write(f)
    return dst


@pytest.fixture(scope="module")
def animal_short(tmp_path_factory):
    """The animal trial's frames 60-100, with dorsal2 starting 5 frames late."""
    cfg, cameras = _session("animal")
    trial = cfg.trials[0].folder
    out = tmp_path_factory.mktemp("short")
    videos = [_short_copy(trial / "dorsal1.mp4", out / "dorsal1.mp4", 60, 100),
              _short_copy(trial / "dorsal2.mp4", out / "dorsal2.mp4", 65, 100)]
    return cfg, cameras, videos


def test_frame_offsets_and_different_lengths(animal_short):
    cfg, cameras, videos = animal_short
    shifted = dataclasses.replace(cfg, frame_offsets={"dorsal2": -5})
    result = reconstruct_trial(videos, cameras, shifted, jobs=1)
    # frames 0-4 are seen by dorsal1 alone; later frames by both, at the same poses
    assert (result.body.n_cameras.iloc[:5] == 1).all()
    assert (result.body.n_cameras.iloc[5:] == 2).all()
    assert result.body.single_camera.iloc[:5].all()
    truth = read_table(cfg.trials[0].folder / "truth" / "body.parquet", TRUTH_BODY)
    truth = truth.iloc[60:100].reset_index(drop=True)
    err = (result.body.com_x_m - truth.com_x_m).iloc[5:].abs().max()
    assert err < 1e-3
    unsynced = reconstruct_trial(videos, cameras, cfg, jobs=1)
    assert any("different numbers of trial frames" in w for w in unsynced.warnings)


def test_poses_fitted_segment_by_segment_equal_one_fit_of_all(animal_short):
    """PoseSolver fed one camera range at a time, in any order (as detection segments
    complete), fits each frame once every camera has done it, and returns the tables
    and warnings of estimate_poses over all the detections."""
    from gaptrack.reconstruct.run import PoseSolver, estimate_poses

    cfg, cameras, videos = animal_short
    shifted = dataclasses.replace(cfg, frame_offsets={"dorsal2": -5})
    det = reconstruct_trial(videos, cameras, shifted, jobs=1).detections
    det = pd.concat([det, det[(det.camera == "dorsal1") & (det.frame == 3)]],
                    ignore_index=True)  # an ID twice in one frame: warned about, not used
    by_camera = {Path(v).stem: Path(v) for v in videos}
    poses, body, warnings, _ = estimate_poses(det, by_camera, cameras, shifted)
    assert warnings and "duplicate" in warnings[0]
    solver = PoseSolver(by_camera, cameras, shifted)
    ranges = [("dorsal2", (20, None)), ("dorsal1", (0, 12)), ("dorsal2", (0, 20)),
              ("dorsal1", (12, None))]
    fitted_early = []
    for camera, (start, stop) in ranges:
        part = det[(det.camera == camera) & (det.frame >= start)
                   & (det.frame < (stop if stop is not None else 10**9))]
        solver.add_segment(camera, (start, stop), part)
        fitted_early.append(len(solver.solved))
    # trial frames 0-4 need dorsal1 only (dorsal2 starts at 5): fitted once it has them;
    # 5-11 once dorsal2's frames 0-19 (trial 5-24) are in too; the rest at the last range
    assert fitted_early == [0, 5, 12, len(body)]
    got = solver.finish()
    pd.testing.assert_frame_equal(got[0], poses, rtol=1e-12, atol=1e-12)
    pd.testing.assert_frame_equal(got[1], body, rtol=1e-12, atol=1e-12)
    assert got[2] == warnings


@pytest.mark.parametrize("jobs", [1, 2])
def test_detection_feeds_the_pose_fit_as_it_goes(animal_short, jobs):
    """detect_trial(poses=...) hands every segment over; the fit equals estimate_poses of
    the table it returns (a camera starting late, so its early trial frames need only the
    other), and detections arriving for a frame already fitted make it fitted again."""
    from gaptrack.reconstruct.run import PoseSolver, detect_trial, estimate_poses

    cfg, cameras, videos = animal_short
    shifted = dataclasses.replace(cfg, frame_offsets={"dorsal1": 3})
    by_camera = {Path(v).stem: Path(v) for v in videos}
    solver = PoseSolver(by_camera, cameras, shifted)
    table = detect_trial(by_camera, shifted, jobs=jobs, poses=solver)
    assert solver.solved  # fitted during detection
    expected = estimate_poses(table, by_camera, cameras, shifted)
    got = solver.finish()
    pd.testing.assert_frame_equal(got[0], expected[0], rtol=1e-12, atol=1e-12)
    pd.testing.assert_frame_equal(got[1], expected[1], rtol=1e-12, atol=1e-12)
    assert got[2] == expected[2]
    # trial frame 5 (dorsal1's frame 8) fitted before dorsal1's detections of it come in
    d1, d2 = table[table.camera == "dorsal1"], table[table.camera == "dorsal2"]
    late = PoseSolver(by_camera, cameras, shifted)
    late.add_segment("dorsal1", (0, None), d1[d1.frame != 8])
    late.add_segment("dorsal2", (0, None), d2)
    assert late.solved[5][1]["n_cameras"] == 1
    late.add(d1[d1.frame == 8])
    pd.testing.assert_frame_equal(late.finish()[1], expected[1], rtol=1e-12, atol=1e-12)


def test_a_larger_smallest_tag_side_finds_the_same_tags(animal_short):
    """``session.min_tag_side_px = 24`` (the sample's tags show 31 px or more) searches
    at half resolution and finds every tag the default finds, at the same corners."""
    from gaptrack.reconstruct.run import detection_options

    cfg, cameras, videos = animal_short
    fast = dataclasses.replace(cfg, min_tag_side_px=24.0)
    assert detection_options(fast).min_side_px == 24.0
    default = reconstruct_trial(videos, cameras, cfg, jobs=1)
    searched_small = reconstruct_trial(videos, cameras, fast, jobs=1)
    keys = ["camera", "frame", "tag_id"]
    assert len(default.detections) > 70
    assert searched_small.detections[keys].equals(default.detections[keys])
    corners = [f"{a}{i}" for i in range(4) for a in "uv"]
    np.testing.assert_allclose(searched_small.detections[corners],
                               default.detections[corners], atol=0.02)


def test_hard_inputs(animal_short, tmp_path):
    cfg, cameras, videos = animal_short
    renamed = tmp_path / "topcam.mp4"
    renamed.write_bytes(videos[0].read_bytes())
    with pytest.raises(InputError, match="no calibration for camera"):
        reconstruct_trial([renamed, videos[1]], cameras, cfg, jobs=1)
    other = [Camera(c.name, c.K, c.dist, c.R, c.t, 1920, 1080) for c in cameras]
    with pytest.raises(InputError, match="calibrated at 1920x1080"):
        reconstruct_trial(videos, other, cfg, jobs=1)
    tag = dataclasses.replace(cfg.body.tags[0], tag_id=1039)
    absent = dataclasses.replace(cfg, body=dataclasses.replace(cfg.body, tags=(tag,)),
                                 codebook=None)
    result = reconstruct_trial(videos, cameras, absent, jobs=1)
    assert any("never seen" in w for w in result.warnings)
    assert result.body.com_x_m.isna().all() and len(result.body) == 40


def test_cli_session_mode(tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["reconstruct", "--config",
                                      str(SAMPLES / "animal" / "session.toml"), "-o", str(out),
                                      "--jobs", "1"])
    assert result.exit_code == 0, result.output
    body = pd.read_parquet(out / "animal-gap0.8bl" / "body.parquet")
    assert body.n_cameras.max() == 3
    assert (out / "calibration.parquet").exists()
    again = CliRunner().invoke(app, ["reconstruct", "--config",
                                     str(SAMPLES / "animal" / "session.toml"), "-o", str(out)])
    assert again.exit_code == 0, again.output  # every stage cached
    (out / "animal-gap0.8bl" / "detections.parquet").unlink()
    (out / "animal-gap0.8bl" / "manifest.json").unlink()
    (out / "animal-gap0.8bl" / "detections.parquet").write_bytes(b"not gaptrack's")
    refused = CliRunner().invoke(app, ["reconstruct", "--config",
                                       str(SAMPLES / "animal" / "session.toml"), "-o", str(out)])
    assert refused.exit_code == 1 and "--force" in refused.output
