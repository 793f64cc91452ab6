"""Rerun recordings: written from a real (short) reconstruction, read back with rerun's reader."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from collections import defaultdict
from itertools import islice
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from gaptrack.config import load_config
from gaptrack.errors import InputError
from gaptrack.geometry import Camera
from gaptrack.geometry.rotations import euler_to_matrix
from gaptrack.io.cameras import read_cameras
from gaptrack.io.media import VideoWriter, iter_frames
from gaptrack.reconstruct.run import reconstruct_trial
from gaptrack.viz import (
    find_recordings,
    finite_difference_kinematics,
    viewer_command,
    write_recording,
    write_session_recording,
)
from gaptrack.viz.recording import _video_bytes, outcome_colour

SAMPLE = Path(__file__).resolve().parents[1] / "sample_videos" / "animal"
FIRST, N_FRAMES, LATERAL_OFFSET = 20, 30, 2


def _copy(src: Path, dst: Path, start: int, n: int, fps: float) -> Path:
    frames = [f for _, f in islice(iter_frames(src), start, start + n)]
    with VideoWriter(dst, fps, (frames[0].shape[1], frames[0].shape[0])) as writer:
        for frame in frames:
            writer.write(frame)
    return dst


def _in_calibration_frame(cam: Camera, cfg) -> Camera:
    """A track-frame camera re-expressed in the calibration frame of ``cfg``."""
    R = cam.R @ cfg.track.R.T
    return Camera(cam.name, cam.K, cam.dist, R, cam.t - R @ cfg.track.origin, cam.width,
                  cam.height)


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    """30 frames of the animal sample (lateral camera 2 frames ahead), reconstructed."""
    folder = tmp_path_factory.mktemp("viz")
    cfg = load_config(SAMPLE / "session.toml")
    cfg = dataclasses.replace(cfg, frame_offsets={"lateral": LATERAL_OFFSET})
    source = cfg.trials[0].folder
    videos = {}
    for c in cfg.cameras:
        offset = cfg.offset(c)
        videos[c] = _copy(source / f"{c}.mp4", folder / f"{c}.mp4", FIRST - offset,
                          N_FRAMES + offset, cfg.fps)
    truth = read_cameras(SAMPLE / "truth" / "cameras.parquet")
    cameras = [_in_calibration_frame(c, cfg) for c in truth]
    result = reconstruct_trial(list(videos.values()), cameras, cfg, jobs=1)
    path = write_recording(folder / "recording.rrd", cameras=cameras, config=cfg, videos=videos,
                           result=result, trial_name="animal-test", gap_length_m=0.04,
                           trial_info={"outcome": "traversed", "v0_m_s": 0.6},
                           template_head_path=np.array([[0.0, 0.01], [0.02, 0.009],
                                                        [0.04, 0.005]]))
    return {"cfg": cfg, "videos": videos, "cameras": cameras, "truth": truth,
            "result": result, "path": path, "folder": folder}


def _chunks(path: Path) -> tuple[dict[str, pa.Table], dict[str, pa.Table]]:
    """Temporal (sorted by frame) and static data per entity path."""
    temporal, static = defaultdict(list), defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        (static if chunk.is_static else temporal)[chunk.entity_path].append(
            chunk.to_record_batch())

    def table(batches):
        return pa.concat_tables([pa.Table.from_batches([b]) for b in batches],
                                promote_options="default")

    out_t = {k: table(v).sort_by("frame") for k, v in temporal.items()}
    return out_t, {k: table(v) for k, v in static.items()}


@pytest.fixture(scope="module")
def contents(trial):
    return _chunks(trial["path"])


def test_reconstruction_is_usable(trial):
    body = trial["result"].body
    assert len(body) == N_FRAMES
    assert (body.n_cameras > 0).sum() >= 10


def test_entities_and_rows_per_frame(trial, contents):
    temporal, static = contents
    cams = trial["cfg"].cameras
    per_frame = ["/world/body/shape", "/world/body/axes", "/world/com", "/world/head",
                 "/world/tags"] + [f"/world/cameras/{c}/{k}" for c in cams
                                   for k in ("detections", "reprojection",
                                             "reprojection/axis", "video")]
    for entity in per_frame:
        assert entity in temporal, entity
        assert temporal[entity].num_rows == N_FRAMES, entity
        assert temporal[entity]["frame"].to_pylist() == list(range(N_FRAMES)), entity
    for entity in ["/world", "/world/track", "/world/paths/com", "/world/paths/head",
                   "/world/paths/template_head", "/trial/info",
                   *[f"/world/cameras/{c}" for c in cams],
                   *[f"/world/cameras/{c}/video" for c in cams]]:
        assert entity in static, entity
    for name in ("speed", "pitch", "pitch_rate", "head_height"):
        assert f"/plots/{name}" in temporal
    time = temporal["/world/com"]["time"].cast(pa.int64()).to_numpy()
    np.testing.assert_array_equal(time, np.round(np.arange(N_FRAMES) / trial["cfg"].fps * 1e9))


def test_a_body_never_posed_still_gives_a_recording(trial, tmp_path):
    """A trial whose body was never seen (every body row NaN) is recorded with empty
    per-frame reprojections, not an error."""
    import dataclasses

    result = trial["result"]
    body = result.body.copy()
    body.loc[:, [c for c in body.columns if c.endswith("_m") or c.endswith("_deg")]] = np.nan
    body["n_cameras"] = 0
    blind = dataclasses.replace(result, body=body)
    path = write_recording(tmp_path / "blind.rrd", cameras=trial["cameras"], config=trial["cfg"],
                           videos=trial["videos"], result=blind, trial_name="blind",
                           gap_length_m=0.04)
    temporal, _ = _chunks(path)
    for cam in trial["cfg"].cameras:
        for entity in ("reprojection", "reprojection/axis"):
            strips = temporal[f"/world/cameras/{cam}/{entity}"]["LineStrips2D:strips"]
            assert all(not s for s in strips.to_pylist())


def test_body_values_equal_the_table(trial, contents):
    temporal, _ = contents
    body = trial["result"].body
    seen = np.isfinite(body.com_x_m.to_numpy())
    for entity, cols in (("/world/com", ["com_x_m", "com_y_m", "com_z_m"]),
                         ("/world/head", ["head_x_m", "head_y_m", "head_z_m"])):
        positions = temporal[entity]["Points3D:positions"].to_pylist()
        assert [len(p) for p in positions] == seen.astype(int).tolist()
        got = np.array([p[0] for p in positions if p])
        np.testing.assert_allclose(got, body.loc[seen, cols].to_numpy(), atol=1e-6)
    transform = temporal["/world/body"]
    assert transform.num_rows == seen.sum()
    np.testing.assert_allclose(np.array(transform["Transform3D:translation"].to_pylist())[:, 0],
                               body.loc[seen, ["com_x_m", "com_y_m", "com_z_m"]], atol=1e-6)
    pitch = temporal["/plots/pitch"]
    finite = np.isfinite(body.pitch_deg.to_numpy())
    assert pitch.num_rows == finite.sum()
    np.testing.assert_allclose(np.concatenate(pitch["Scalars:scalars"].to_pylist()),
                               body.pitch_deg[finite])
    poses = trial["result"].poses
    tags = temporal["/world/tags"]["Boxes3D:centers"].to_pylist()
    assert sum(len(t) for t in tags) == (poses.n_cameras > 0).sum()


def test_detections_follow_the_frame_offsets(trial, contents):
    temporal, _ = contents
    det = trial["result"].detections
    for c in trial["cfg"].cameras:
        mine = det[det.camera == c].sort_values("frame", kind="stable")
        trial_frame = mine.frame - trial["cfg"].offset(c)
        mine = mine[(trial_frame >= 0) & (trial_frame < N_FRAMES)]
        strips = temporal[f"/world/cameras/{c}/detections"]["LineStrips2D:strips"].to_pylist()
        assert sum(len(s) for s in strips) == len(mine) > 0
        first = next(s for s in strips if s)[0]
        np.testing.assert_allclose(first[0], mine[["u0", "v0"]].iloc[0] + 0.5, atol=1e-4)
        assert first[0] == first[-1]  # closed outline
        stamps = rr.AssetVideo(path=trial["videos"][c]).read_frame_timestamps_nanos()
        refs = temporal[f"/world/cameras/{c}/video"]["VideoFrameReference:timestamp"]
        offset = trial["cfg"].offset(c)
        assert refs.to_pylist()[0][0] == stamps[offset]


def test_reprojection_matches_detections(contents):
    temporal, _ = contents
    for cam in ("dorsal1", "lateral"):
        det = temporal[f"/world/cameras/{cam}/detections"]["LineStrips2D:strips"].to_pylist()
        rep = temporal[f"/world/cameras/{cam}/reprojection"]["LineStrips2D:strips"].to_pylist()
        errors = [np.abs(np.array(d[0][:4]) - np.array(r[0][:4])).max()
                  for d, r in zip(det, rep, strict=True) if d and r]
        assert errors and np.median(errors) < 1.0
        axis = temporal[f"/world/cameras/{cam}/reprojection/axis"]["LineStrips2D:strips"]
        lines = [strips for strips in axis.to_pylist() if strips]
        assert lines and all(len(s) == 1 and len(s[0]) == 2 for s in lines)


def _static(table: pa.Table, column: str):
    """The one value of a static component (its rows hold other components as null)."""
    return next(v for v in table[column].to_pylist() if v is not None)


def test_cameras_are_in_the_track_frame(trial, contents):
    _, static = contents
    for truth in trial["truth"]:
        table = static[f"/world/cameras/{truth.name}"]
        np.testing.assert_allclose(_static(table, "Transform3D:translation")[0], truth.centre,
                                   atol=1e-5)
        R = np.array(_static(table, "Transform3D:mat3x3")[0]).reshape(3, 3).T  # column-major
        np.testing.assert_allclose(R, truth.R.T, atol=1e-6)
        assert _static(table, "Pinhole:resolution")[0] == [truth.width, truth.height]


def test_track_and_info(contents):
    _, static = contents
    assert _static(static["/world/track"], "Boxes3D:labels") == ["near side", "gap floor",
                                                                 "far side"]
    text = _static(static["/trial/info"], "TextDocument:text")[0]
    assert "animal-test" in text and "traversed" in text


def test_rrd_verify_accepts_the_file(trial):
    run = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(trial["path"])],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr


def test_writing_is_atomic(trial, tmp_path):
    target = tmp_path / "recording.rrd"
    target.write_bytes(b"old")
    videos = dict(trial["videos"], dorsal1=tmp_path / "missing.mp4")
    with pytest.raises(InputError):
        write_recording(target, cameras=trial["cameras"], config=trial["cfg"], videos=videos,
                        result=trial["result"], trial_name="t")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["recording.rrd"]


def test_kinematics_table_is_plotted_when_given(trial, tmp_path):
    body = trial["result"].body
    kin = pd.DataFrame({"frame": body.frame, "speed_m_s": np.linspace(0.0, 1.0, len(body))})
    path = write_recording(tmp_path / "k.rrd", cameras=trial["cameras"], config=trial["cfg"],
                           videos={}, result=trial["result"], trial_name="t", kinematics=kin)
    temporal, _ = _chunks(path)
    speed = np.concatenate(temporal["/plots/speed"]["Scalars:scalars"].to_pylist())
    np.testing.assert_allclose(speed, kin.speed_m_s)
    assert "/world/cameras/dorsal1/video" not in temporal


def test_finite_difference_kinematics():
    t = np.arange(5) / 100.0
    body = pd.DataFrame({"frame": np.arange(5), "time_s": t, "com_x_m": 0.5 * t,
                         "com_y_m": 0.0 * t, "com_z_m": 3.0 * t, "pitch_deg": 10.0 * t,
                         "yaw_deg": 0.0 * t, "roll_deg": 0.0 * t, "head_z_m": t})
    kin = finite_difference_kinematics(body)
    np.testing.assert_allclose(kin.speed_m_s, 0.5)
    np.testing.assert_allclose(kin.pitch_rate_deg_s, 10.0)
    np.testing.assert_allclose(kin.head_z_m, t)
    # pitching down through -90 deg, as the Euler angles of the body table show it
    body["pitch_deg"] = [-80.0, -85.0, -90.0, -85.0, -80.0]
    body["yaw_deg"] = body["roll_deg"] = [0.0, 0.0, 0.0, 180.0, 180.0]
    kin = finite_difference_kinematics(body)
    np.testing.assert_allclose(kin.pitch_deg, [-80, -85, -90, -95, -100], atol=1e-9)
    np.testing.assert_allclose(kin.pitch_rate_deg_s, -500.0, atol=1e-6)


def test_session_recording_colours_by_outcome(trial, tmp_path):
    body = trial["result"].body
    path = write_session_recording(tmp_path / "session.rrd",
                                   [("t1", body, "traversed"), ("t2", body, "fell")],
                                   trial["cfg"])
    temporal, static = _chunks(path)
    for name, outcome in (("t1", "traversed"), ("t2", "fell")):
        colours = _static(static[f"/world/trials/{name}"], "LineStrips3D:colors")
        r, g, b = outcome_colour(outcome)
        assert set(colours) == {(r << 24) | (g << 16) | (b << 8) | 0xFF}
        assert temporal[f"/plots/head_height/{name}"].num_rows == np.isfinite(body.head_z_m).sum()


def test_non_h264_video_is_reencoded(tmp_path):
    src = tmp_path / "mpeg4.mp4"
    writer = cv2.VideoWriter(str(src), cv2.VideoWriter_fourcc(*"mp4v"), 50.0, (64, 48))
    for k in range(5):
        writer.write(np.full((48, 64, 3), 40 * k, np.uint8))
    writer.release()
    data = _video_bytes(src, 50.0, tmp_path)
    out = tmp_path / "out.mp4"
    out.write_bytes(data)
    import av

    with av.open(str(out)) as container:
        assert container.streams.video[0].codec_context.name == "h264"
        assert sum(1 for _ in container.decode(video=0)) == 5
    stamps = rr.AssetVideo(path=out).read_frame_timestamps_nanos()
    np.testing.assert_allclose(stamps - stamps[0], np.arange(5) * 1e9 / 50.0, atol=1e3)


def test_viewer_command_and_finding_recordings(tmp_path):
    assert viewer_command("a.rrd")[-1] == "a.rrd"
    web = viewer_command(["a.rrd", "b.rrd"], web=True, port=9123)
    assert web[3:5] == ["a.rrd", "b.rrd"]
    assert "--web-viewer" in web and web[web.index("--web-viewer-port") + 1] == "9123"
    for name in ("t1", "t2"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "recording.rrd").write_bytes(b"")
    assert find_recordings(tmp_path) == [tmp_path / "t1" / "recording.rrd",
                                         tmp_path / "t2" / "recording.rrd"]
    assert find_recordings(tmp_path / "t1") == [tmp_path / "t1" / "recording.rrd"]
    with pytest.raises(InputError):
        find_recordings(tmp_path / "t3")


def test_a_camera_left_out_of_the_calibration_keeps_its_video(trial, tmp_path):
    """Side cameras (issue 19): the video of a camera without a calibration goes into the
    recording on its own (``videos/<camera>``), without a pinhole or reprojections."""
    kept = [c for c in trial["cameras"] if c.name != "lateral"]
    path = write_recording(tmp_path / "left-out.rrd", cameras=kept, config=trial["cfg"],
                           videos=trial["videos"], result=trial["result"],
                           trial_name="left-out", gap_length_m=0.04)
    temporal, static = _chunks(path)
    assert temporal["/videos/lateral"]["frame"].to_pylist() == list(range(N_FRAMES))
    assert "/videos/lateral" in static
    assert not any(k.startswith("/world/cameras/lateral") for k in [*temporal, *static])
    assert "/world/cameras/dorsal1/video" in static


class _BodyWithTail:
    """A stand-in for a body config with hinged segments (``RigidBody.segments``)."""

    def __init__(self, body, segments):
        self._body, self.segments = body, segments

    def __getattr__(self, name):
        return getattr(self._body, name)


def _tail_config(cfg):
    from types import SimpleNamespace

    from gaptrack.tags.placement import TagPlacement

    tip = TagPlacement(404, 0.004, np.eye(3), np.array([-0.03, 0.0, 0.0]))
    tail = SimpleNamespace(name="tail", hinge=np.array([-0.02, 0.0, 0.004]),
                           rotation="sagittal", tags=(tip,))
    return dataclasses.replace(cfg, body=_BodyWithTail(cfg.body, (tail,))), tail


def _tail_table(n: int) -> pd.DataFrame:
    angle = np.linspace(100.0, 55.0, n)
    angle[3] = np.nan  # not posed in frame 3
    return pd.DataFrame({"frame": np.arange(n), "time_s": np.arange(n) / 500.0,
                         "segment": "tail", "angle_deg": angle})


def test_the_tail_is_drawn_from_its_hinge_and_its_angle_plotted(trial, tmp_path):
    cfg, tail = _tail_config(trial["cfg"])
    table = _tail_table(N_FRAMES)
    path = write_recording(tmp_path / "tail.rrd", cameras=trial["cameras"], config=cfg,
                           videos={}, result=trial["result"], trial_name="tail",
                           segments=table)
    temporal, _ = _chunks(path)
    strips = temporal["/world/segments/tail"]["LineStrips3D:strips"].to_pylist()
    assert len(strips) == N_FRAMES
    body = trial["result"].body
    for k, frame_strips in enumerate(strips):
        posed = np.isfinite(body.loc[k, ["com_x_m", "yaw_deg"]].astype(float)).all()
        if k == 3 or not posed:
            assert frame_strips == []
            continue
        hinge, tip = np.array(frame_strips[0])
        R = euler_to_matrix(*np.radians(body.loc[k, ["yaw_deg", "pitch_deg", "roll_deg"]]
                                        .to_numpy(float)))
        com = body.loc[k, ["com_x_m", "com_y_m", "com_z_m"]].to_numpy(float)
        a = np.radians(table.angle_deg[k])  # Ry(a) turns the backward -x to (-cos a, 0, sin a)
        tip_body = tail.hinge + 0.03 * np.array([-np.cos(a), 0.0, np.sin(a)])
        np.testing.assert_allclose(hinge, com + R @ tail.hinge, atol=1e-6)
        np.testing.assert_allclose(tip, com + R @ tip_body, atol=1e-6)
    assert sum(bool(s) for s in strips) >= 10
    angles = np.concatenate(temporal["/plots/segments/tail"]["Scalars:scalars"].to_pylist())
    np.testing.assert_allclose(angles, table.angle_deg.dropna())


def test_a_segments_table_beside_the_recording_is_found(trial, tmp_path):
    from gaptrack.io.tables import SEGMENTS, write_table

    cfg, _ = _tail_config(trial["cfg"])
    table = _tail_table(N_FRAMES)
    for name, value in (("lateral_deg", 0.0), ("twist_deg", 0.0),
                        ("angular_velocity_deg_s", 0.0), ("reproj_rms_px", 0.1),
                        ("sd_angle_deg", 0.1)):
        table[name] = value
    table["n_tags"] = table["n_cameras"] = 1
    write_table(table[SEGMENTS.names], tmp_path / "segments.parquet", SEGMENTS)
    path = write_recording(tmp_path / "recording.rrd", cameras=trial["cameras"], config=cfg,
                           videos={}, result=trial["result"], trial_name="t")
    temporal, _ = _chunks(path)
    assert temporal["/world/segments/tail"].num_rows == N_FRAMES
    # a body without segments draws none, whatever the table holds
    plain = write_recording(tmp_path / "plain.rrd", cameras=trial["cameras"],
                            config=trial["cfg"], videos={}, result=trial["result"],
                            trial_name="t", segments=table)
    assert not any(k.startswith("/world/segments") for k in _chunks(plain)[0])
