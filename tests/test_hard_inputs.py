"""Hard inputs (issue 8): malformed configs, trials by folder, dropped frames, full disks,
unwritable folders and broken trial inputs each give one clear error or warning.

Covered elsewhere (not repeated here): a video named after no calibrated camera and a
calibration at another resolution (test_reconstruct_pipeline.test_hard_inputs), the body
tag never seen (same test), videos of different lengths
(test_reconstruct_pipeline.test_frame_offsets_and_different_lengths), a header-only MP4
given to ``detect`` (test_cli.test_detect_bad_inputs_name_the_file), a video damaged in
the middle (test_media.test_a_video_corrupt_in_the_middle_is_an_error_naming_the_frame),
a second run on the same output folder
(test_session.test_a_second_run_on_the_same_folder_fails_at_once).
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from gaptrack.calibration.calibrate import calibrate_camera, write_calibration
from gaptrack.cli import app
from gaptrack.config import load_config
from gaptrack.errors import ConfigError, DiskFullError, OutputError
from gaptrack.geometry import Camera
from gaptrack.io.atomic import check_writable, write_atomic
from gaptrack.io.media import VideoWriter, iter_frames, probe
from gaptrack.reconstruct.run import reconstruct_trial
from gaptrack.synth.render import Renderer, finish, tag_quad
from gaptrack.tags.run import DetectOptions, detect_files

runner = CliRunner()
TAG = 2615
N_FRAMES = 8
CONFIG = """\
# a two-camera test session
[session]
fps = 500.0
cameras = ["top", "side"]
codebook = "master"

[track]
origin_m = [0.0, 0.0, 0.0]
yaw_deg = 0.0
gap_depth_m = 0.035

[body]
length_m = 0.05
mass_kg = 0.0025
hip_height_m = 0.005
head_m = [0.025, 0.0, 0.0]
width_m = 0.023
height_m = 0.007

[[body.tags]]
id = 2615
size_m = 0.02
position_m = [0.0, 0.0, 0.0]
"""
TRIALS = """
[[trial]]
name = "t01"
folder = "t01"
gap_length_m = 0.04

[[trial]]
name = "t02"
folder = "t02"
gap_length_m = "abc"
individual = "A1"
"""


def _line(text: str, start: str, nth: int = 1) -> int:
    """Line (from 1) of the nth line of ``text`` starting with ``start``."""
    hits = [n for n, line in enumerate(text.splitlines(), 1) if line.startswith(start)]
    return hits[nth - 1]


def _write(folder: Path, text: str, name: str = "session.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


# --- 1. malformed config: file, line and key ---------------------------------------------

@pytest.mark.parametrize(("old", "new", "line_of", "match"), [
    # TOML syntax errors
    ("fps = 500.0", "fps = \n", "fps =", "malformed TOML: Invalid value"),
    ('cameras = ["top", "side"]', 'cameras = ["top" "side"]', "cameras", "malformed TOML"),
    ("[track]", "[track", "[track", "malformed TOML"),
    # values of the wrong kind, missing keys and tables
    ("fps = 500.0", 'fps = "fast"', "fps",
     r"session\.fps must be a positive number \(got 'fast'\)"),
    ("[track]\norigin_m = [0.0, 0.0, 0.0]\nyaw_deg = 0.0\ngap_depth_m = 0.035\n", "", "# a two",
     r"missing table \[track\]"),  # an absent table: the document's first line
    ("yaw_deg = 0.0", 'yaw_deg = "north"', "yaw_deg", r"track\.yaw_deg must be a number"),
    ("origin_m = [0.0, 0.0, 0.0]", "origin_m = [0.0, 0.0]", "origin_m", r"track\.origin_m"),
    ('codebook = "master"', 'codebook = "mastr"', "codebook", r"session\.codebook"),
    ('codebook = "master"', 'codebook = "master"\nmin_tag_side_px = 0', "min_tag",
     r"session\.min_tag_side_px must be a positive number"),
    ("size_m = 0.02", 'size_m = "big"', "size_m", r"body\.tags\[0\]\.size_m"),
    ("id = 2615\n", "", "[[body.tags]]", r"missing key body\.tags\[0\]\.id"),
    ("id = 2615", "id = 2615.5", "id =", r"body\.tags\[0\]\.id must be an integer"),
    ("mass_kg = 0.0025\n", "", "[body]", r"missing key body\.mass_kg"),
    ("head_m = [0.025, 0.0, 0.0]", "head_m = [0.025, 0.0, 0.0]\ninertia_kg_m2 = -1",
     "inertia", r"body\.inertia_kg_m2 must be a positive number"),
    # contact tests need a shape: no silent CoM-and-head stand-in
    ("width_m = 0.023\nheight_m = 0.007\n", "", "[body]", r"the body has no shape"),
    ("height_m = 0.007", "height_m = 0", "height_m", r"body\.height_m must be a positive"),
])
def test_config_errors_give_file_line_and_key(tmp_path, old, new, line_of, match):
    assert old in CONFIG
    text = CONFIG.replace(old, new)
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=match) as info:
        load_config(path)
    line = _line(text, line_of)
    assert info.value.line == line and str(info.value).startswith(f"{path}:{line}: ")


def test_errors_in_later_tables_of_an_array_name_their_own_block(tmp_path):
    second = "\n[[body.tags]]\nid = 2615\nsize_m = 0.02\nposition_m = [0.05, 0.0, 0.0]\n"
    path = _write(tmp_path, CONFIG + second)
    with pytest.raises(ConfigError, match=r"body\.tags\[1\]\.id: tag 2615 appears twice") as info:
        load_config(path)
    assert info.value.line == _line(CONFIG + second, "id =", nth=2)
    text = CONFIG + TRIALS + '\n[[trial]]\nname = "t03"\n'
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=r"trial\[2\]\.folder must be given") as info:
        load_config(path)
    assert info.value.line == _line(text, "[[trial]]", nth=3)  # absent key: its table
    text = CONFIG + "\n[classify]\nfloor_tol_m = 0.01\n"
    with pytest.raises(ConfigError, match=r"unknown classify option classify\.floor_tol_m"):
        load_config(_write(tmp_path, text))


def test_a_gap_length_needs_the_gap_depth(tmp_path):
    text = CONFIG.replace("gap_depth_m = 0.035\n", "") + TRIALS.replace('"abc"', "0.05")
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=r"track\.gap_depth_m is missing") as info:
        load_config(path)
    assert info.value.line == _line(text, "[track]")
    # without a gap length, no depth is needed
    assert load_config(_write(tmp_path, CONFIG.replace("gap_depth_m = 0.035\n", "")))


def test_malformed_trial_values_are_kept_per_trial(tmp_path):
    """A bad gap length marks its trial only; loading the session goes on."""
    text = CONFIG + TRIALS
    cfg = load_config(_write(tmp_path, text))
    t01, t02 = cfg.trials
    assert (t01.name, t01.gap_length_m, t01.problem) == ("t01", 0.04, "")
    assert t02.individual == "A1" and np.isnan(t02.gap_length_m)
    line = _line(text, 'gap_length_m = "abc"')
    assert t02.problem.startswith(f"{tmp_path / 'session.toml'}:{line}: trial[1].gap_length_m")
    assert "'abc'" in t02.problem


def test_cli_prints_file_and_line(tmp_path):
    path = _write(tmp_path, CONFIG.replace("fps = 500.0", 'fps = "fast"'))
    result = runner.invoke(app, ["reconstruct", "--config", str(path), "-o", str(tmp_path)])
    assert result.exit_code == 1
    assert f"error: {path}:{_line(CONFIG, 'fps')}: session.fps" in result.output
    assert "Traceback" not in result.output


# --- 2. trials by folder pattern ---------------------------------------------------------

@pytest.fixture
def trial_folders(tmp_path) -> Path:
    for name in ("t03", "t01", "t02"):
        (tmp_path / "trials" / name).mkdir(parents=True)
    (tmp_path / "trials" / "notes.txt").write_text("not a trial")
    return tmp_path


FOLDERS = '\n[trials]\npattern = "trials/*"\ngap_length_m = 0.04\n'


def test_trials_by_folder_pattern_and_table(trial_folders):
    csv = trial_folders / "trials.csv"
    csv.write_text("trial,gap_length_m,individual,notes\nt01,inf,A1,cliff\nt02,abc,A2,\n"
                   "t03,,A1,\n")
    text = CONFIG + '\n[[trial]]\nname = "extra"\nfolder = "elsewhere"\n' + FOLDERS + (
        'table = "trials.csv"\n')
    cfg = load_config(_write(trial_folders, text))
    assert [t.name for t in cfg.trials] == ["extra", "t01", "t02", "t03"]
    by_name = {t.name: t for t in cfg.trials}
    assert by_name["t01"].gap_length_m == float("inf") and by_name["t01"].individual == "A1"
    assert by_name["t03"].gap_length_m == 0.04  # empty cell: the [trials] default
    assert by_name["t01"].folder == trial_folders / "trials" / "t01"
    t02 = by_name["t02"]
    assert np.isnan(t02.gap_length_m) and t02.problem.startswith(f"{csv}:3: trial t02")
    assert not any(by_name[n].problem for n in ("extra", "t01", "t03"))
    plain = load_config(_write(trial_folders, CONFIG + FOLDERS))
    assert [(t.name, t.gap_length_m) for t in plain.trials] == [
        ("t01", 0.04), ("t02", 0.04), ("t03", 0.04)]


def test_trial_folder_errors(trial_folders):
    text = CONFIG + '\n[[trial]]\nname = "t02"\nfolder = "x"\n' + FOLDERS
    with pytest.raises(ConfigError, match=r"'t02' is defined twice: .*:\d+ \(\[\[trial\]\]\) "
                                          r"and folder .*t02") as info:
        load_config(_write(trial_folders, text))
    assert info.value.line == _line(text, "pattern")
    text = CONFIG + FOLDERS.replace("trials/*", "nothing/*")
    with pytest.raises(ConfigError, match="matches no folder") as info:
        load_config(_write(trial_folders, text))
    assert info.value.line == _line(text, "pattern")
    csv = trial_folders / "trials.csv"
    csv.write_text("trial,gap_length_m\nt01,0.05\nt09,0.05\n")
    with pytest.raises(ConfigError, match=r"trials\.csv:3: no folder named 't09'"):
        load_config(_write(trial_folders, CONFIG + FOLDERS + 'table = "trials.csv"\n'))
    csv.write_text("name,gap\nt01,0.05\n")
    with pytest.raises(ConfigError, match=r"trials\.csv:1: missing column\(s\) trial, "
                                          "gap_length_m"):
        load_config(_write(trial_folders, CONFIG + FOLDERS + 'table = "trials.csv"\n'))
    text = CONFIG + FOLDERS + 'table = "missing.csv"\n'
    with pytest.raises(ConfigError, match=r"trials\.table: cannot read") as info:
        load_config(_write(trial_folders, text))
    assert info.value.line == _line(text, "table")


# --- a tiny two-camera scene -------------------------------------------------------------

def _render(camera: Camera, quads, seed: int = 0) -> np.ndarray:
    radiance = Renderer(camera, quads, supersample=2, ambient_background=0.7).static_image
    return finish(radiance, rng=np.random.default_rng(seed), noise_sigma=1.0)


def _video(path: Path, frames, fps: float = 500.0, indices=None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with VideoWriter(path, fps, (frames[0].shape[1], frames[0].shape[0])) as writer:
        for k, frame in enumerate(frames):
            writer.write(frame, None if indices is None else indices[k])
    return path


def _calibration(cameras, path: Path) -> Path:
    """calibration.parquet of ``cameras`` (DLT from exact projections of a point cloud)."""
    xyz = np.random.default_rng(1).uniform([-0.05, -0.05, 0.0], [0.05, 0.05, 0.04], (40, 3))
    cals = [calibrate_camera(c.name, xyz, c.project(xyz), width=c.width, height=c.height,
                             estimate_distortion=False) for c in cameras]
    write_calibration(cals, path, force=True)
    return path


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> dict:
    """Cameras ``top`` and ``side`` seeing the body tag at rest, videos and config."""
    folder = tmp_path_factory.mktemp("scene")
    cameras = [Camera.look_at("top", [0.02, -0.03, 0.3], [0, 0, 0], width=480, height=360,
                              focal_px=900.0),
               Camera.look_at("side", [-0.03, -0.16, 0.24], [0, 0, 0], width=480, height=360,
                              focal_px=900.0)]
    tag = tag_quad(TAG, 0.02, np.eye(3), [0.0, 0.0, 0.0])
    images = {c.name: _render(c, [tag]) for c in cameras}
    twice = _render(cameras[0], [tag, tag_quad(TAG, 0.02, np.eye(3), [0.035, 0.02, 0.0])])
    blank = np.full_like(images["top"], 150)
    videos = {c: _video(folder / "ok" / f"{c}.mp4", [images[c]] * N_FRAMES) for c in images}
    return {
        "folder": folder, "cameras": cameras, "images": images, "videos": videos,
        "config": load_config(_write(folder, CONFIG)),
        "calibration": _calibration(cameras, folder / "calibration.parquet"),
        "slow_side": _video(folder / "slow" / "side.mp4", [images["side"]] * N_FRAMES, 250.0),
        "twice_top": _video(folder / "twice" / "top.mp4", [twice] * N_FRAMES),
        # 20 frame slots, 4 dropped; the tag shows on every third slot
        "dropped": _video(folder / "drop" / "top.mp4",
                          [images["top"] if i % 3 == 0 else blank for i in DROP_KEPT],
                          indices=DROP_KEPT),
    }


DROP_KEPT = [i for i in range(20) if i not in (5, 6, 7, 13)]


# --- 3. dropped frames -------------------------------------------------------------------

def test_dropped_frames_keep_their_frame_numbers(scene):
    info = probe(scene["dropped"])
    assert (info.n_frames, info.fps, info.dropped) == (20, 500.0, (5, 6, 7, 13))
    assert info.dropped_summary() == "4 dropped frames (timestamps jump at frames 5, 13)"
    assert [i for i, _ in iter_frames(scene["dropped"])] == DROP_KEPT
    assert probe(scene["videos"]["top"]).dropped == ()
    expected = [i for i in DROP_KEPT if i % 3 == 0]
    for tracking in (True, False):
        det = detect_files([scene["dropped"]], DetectOptions(tracking=tracking), jobs=1)
        assert sorted(set(det.frame)) == expected and set(det.tag_id) == {TAG}


def test_dropped_frames_in_a_trial(scene):
    """The frames a camera dropped are seen by the other camera alone."""
    dropped = _video(scene["folder"] / "drop2" / "top.mp4", [scene["images"]["top"]] * 6,
                     indices=[0, 1, 2, 5, 6, 7])
    result = reconstruct_trial([dropped, scene["videos"]["side"]], scene["cameras"],
                               scene["config"], jobs=1)
    assert list(result.body.n_cameras) == [2, 2, 2, 1, 1, 2, 2, 2]
    assert not any("different numbers of trial frames" in w for w in result.warnings)
    assert "camera top: 2 dropped frames (timestamps jump at frames 3)" in result.warnings


# --- 4. disk full, unwritable output -----------------------------------------------------

def test_disk_full_is_one_line_and_leaves_the_target(tmp_path):
    target = tmp_path / "body.parquet"
    target.write_bytes(b"old results")

    def writer(tmp: Path) -> None:
        tmp.write_bytes(b"half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(DiskFullError) as info:
        write_atomic(target, writer, force=True)
    assert str(info.value) == f"disk full while writing {target}"
    assert "free" in info.value.hint
    assert target.read_bytes() == b"old results"
    assert [p.name for p in tmp_path.iterdir()] == ["body.parquet"]


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_disk_full_while_writing_a_video(tmp_path, monkeypatch):
    """FFmpeg's own ENOSPC (the video is muxed into /dev/full)."""
    import av

    target = tmp_path / "top.mp4"
    target.write_bytes(b"old video")
    av_open = av.open
    monkeypatch.setattr(av, "open", lambda path, **kw: av_open("/dev/full", **kw))
    frames = np.random.default_rng(0).integers(0, 255, (60, 48, 64), dtype=np.uint8)
    with pytest.raises(DiskFullError, match=f"disk full while writing {target}"):
        _video(target, list(frames))
    assert target.read_bytes() == b"old video"
    assert [p.name for p in tmp_path.iterdir()] == ["top.mp4"]


def test_disk_full_from_the_cli(scene, tmp_path, monkeypatch):
    image = tmp_path / "top.png"
    cv2.imwrite(str(image), scene["images"]["top"])

    def full(table, where, **kwargs):
        Path(where).write_bytes(b"half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pq, "write_table", full)
    out = tmp_path / "out" / "detections.parquet"
    result = runner.invoke(app, ["detect", str(image), "-o", str(out), "--jobs", "1"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert f"error: disk full while writing {out}" in result.output
    assert "hint: free some space" in result.output
    assert list(out.parent.iterdir()) == []


def _unwritable_output_fails_before_work(folder: Path, monkeypatch) -> None:
    def no_work(*args, **kwargs):
        raise AssertionError("detection ran despite an unwritable output folder")

    monkeypatch.setattr("gaptrack.tags.run.detect_files", no_work)
    with pytest.raises(OutputError, match="the output folder is not writable") as info:
        check_writable(folder / "detections.parquet", force=False)
    assert info.value.path == folder
    result = runner.invoke(app, ["detect", "x.png", "-o", str(folder / "det.parquet")])
    assert result.exit_code == 1 and f"{folder}: the output folder is not writable" in (
        result.output)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores folder permissions")
def test_unwritable_output_folder(tmp_path, monkeypatch):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        _unwritable_output_fails_before_work(folder, monkeypatch)
    finally:
        folder.chmod(0o700)


def test_unwritable_output_folder_as_any_user(tmp_path, monkeypatch):
    """The same check with permissions simulated (root would ignore a chmod)."""
    folder = tmp_path / "ro"
    folder.mkdir()
    access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: Path(p) != folder and access(
        p, mode, **kw))
    _unwritable_output_fails_before_work(folder, monkeypatch)


# --- 5. broken trial inputs --------------------------------------------------------------

def test_different_frame_rates_warn(scene):
    result = reconstruct_trial([scene["videos"]["top"], scene["slow_side"]], scene["cameras"],
                               scene["config"], jobs=1)
    assert any("250 frames/s in the file, 500 in the config" in w for w in result.warnings)
    assert len(result.body) == N_FRAMES and (result.body.n_cameras == 2).all()


def test_duplicate_tag_ids_in_a_frame_are_ignored(scene):
    """Every frame sees the ID twice in ``top``: both copies are ignored in every frame
    (the tracker does not follow an ID seen twice, so every frame is searched in full)."""
    result = reconstruct_trial([scene["twice_top"], scene["videos"]["side"]], scene["cameras"],
                               scene["config"], jobs=1)
    assert any(f"{N_FRAMES} duplicate tag IDs within single frames were ignored" in w
               for w in result.warnings)
    body = result.body
    assert (body.n_cameras == 1).all() and body.single_camera.all()
    assert np.isfinite(body.com_x_m).all()


def _cli_trial(videos, calibration: Path, out: Path, config: Path):
    return runner.invoke(app, ["reconstruct", *map(str, videos), "--config", str(config),
                               "--calibration", str(calibration), "-o", str(out),
                               "--jobs", "1", "--no-recording"])


def _one_line_error(result, *needles: str) -> None:
    assert result.exit_code == 1 and "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and all(n in errors[0] for n in needles), result.output


def test_cli_extra_camera_and_foreign_calibration(scene, tmp_path):
    config = scene["folder"] / "session.toml"
    extra = tmp_path / "extra.mp4"
    extra.write_bytes(scene["videos"]["top"].read_bytes())
    out = tmp_path / "out"
    result = _cli_trial([*scene["videos"].values(), extra], scene["calibration"], out, config)
    _one_line_error(result, "no calibration for camera(s) extra")
    others = [Camera(f"cam{k}", c.K, c.dist, c.R, c.t, c.width, c.height)
              for k, c in enumerate(scene["cameras"])]
    foreign = _calibration(others, tmp_path / "foreign.parquet")
    result = _cli_trial(scene["videos"].values(), foreign, out, config)
    _one_line_error(result, "no calibration for camera(s) side, top", "(calibrated: cam0, cam1)")
    assert list(out.iterdir()) == []


@pytest.mark.parametrize("damage", ["random", "truncated"])
def test_cli_corrupt_or_truncated_video(scene, tmp_path, damage):
    good = scene["videos"]["side"].read_bytes()
    bad = tmp_path / "side.mp4"
    bad.write_bytes(np.random.default_rng(3).bytes(4000) if damage == "random"
                    else good[:len(good) // 2])
    out = tmp_path / "out"
    result = _cli_trial([scene["videos"]["top"], bad], scene["calibration"], out,
                        scene["folder"] / "session.toml")
    _one_line_error(result, str(bad), "truncated")
    assert list(out.iterdir()) == []
