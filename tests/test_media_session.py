"""Sessions from high-speed camera media (issue 19): trials as folders of numbered frames
(8-bit, and 16-bit PNG of 12-bit values) give the tables of the same session in H.264
within the detector's corner noise, on the studio's exact truth; MRAW and CINE cameras
are aligned by their trigger frames."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from gaptrack.config import load_config
from gaptrack.errors import InputError
from gaptrack.io.media import MediaInfo, iter_frames, probe
from gaptrack.reconstruct.run import align_to_triggers, reconstruct_trial
from gaptrack.session import find_videos, reconstruct_session
from gaptrack.session.cache import media_digest
from gaptrack.synth.hazards import Hazards
from gaptrack.synth.presets import ANIMAL
from gaptrack.synth.studio import RenderSettings, render_trial, simulate_session
from gaptrack.synth.trial import TrialSpec
from tests.formats import write_cine, write_mraw

N_FRAMES = 16
TRIALS = {"t0": ("png-sequence", 0.04), "t1": ("png12-sequence", 0.03)}
COM = ["com_x_m", "com_y_m", "com_z_m"]
CORNERS = [f"{a}{i}" for i in range(4) for a in "uv"]
SAMPLE_CONFIG = Path(__file__).resolve().parents[1] / "sample_videos" / "animal" / "session.toml"


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> Path:
    """One studio session rendered as H.264 videos, and again (the same scene, noise and
    truth) as frame folders: t0 in 8-bit PNG, t1 in 16-bit PNG of 12-bit values; both
    reconstructed."""
    root = tmp_path_factory.mktemp("media")
    specs = {name: TrialSpec(gap, 0.6, np.radians(12), n_frames=N_FRAMES,
                             encounter_fraction=0.5) for name, (_, gap) in TRIALS.items()}
    settings = RenderSettings(supersample=1, max_shutter_samples=1, hazards=Hazards.none())
    simulate_session(ANIMAL, list(specs.items()), root / "h264", settings=settings, jobs=2)
    shutil.copytree(root / "h264", root / "frames", ignore=shutil.ignore_patterns("*.mp4"))
    for name, (media, _) in TRIALS.items():
        render_trial(ANIMAL, specs[name], root / "frames" / "trials" / name, name,
                     ANIMAL.cameras(), settings, force=True, media=media)
    for kind in ("h264", "frames"):
        reconstruct_session(load_config(root / kind / "session.toml"), root / f"out-{kind}",
                            jobs=1, recording=kind == "frames")
    return root


def test_frame_folder_sessions_give_the_h264_tables_within_corner_noise(sessions):
    frames = sessions / "frames" / "trials"
    assert probe(frames / "t0" / "dorsal1").bit_depth == 8
    t1 = probe(frames / "t1" / "dorsal1")
    assert t1.bit_depth == 16 and t1.n_frames == N_FRAMES and t1.container == "sequence"
    assert max(int(f.max()) for _, f in iter_frames(frames / "t1" / "dorsal1", 0, 2)) > 255
    h264, seq = sessions / "out-h264", sessions / "out-frames"
    cols = ["trial", "status", "reason", "outcome", "n_frames", "warnings"]
    pd.testing.assert_frame_equal(pd.read_parquet(seq / "session.parquet")[cols],
                                  pd.read_parquet(h264 / "session.parquet")[cols])
    for name in TRIALS:
        a = pd.read_parquet(h264 / name / "detections.parquet")
        b = pd.read_parquet(seq / name / "detections.parquet")
        assert len(a) == len(b) == 3 * N_FRAMES  # the tag, in every frame of every camera
        both = a.merge(b, on=["camera", "frame", "tag_id"], suffixes=("_v", "_f"))
        assert len(both) == len(a)
        d = both[[f"{c}_v" for c in CORNERS]].to_numpy() - both[[f"{c}_f" for c in CORNERS]
                                                                 ].to_numpy()
        assert np.sqrt(np.mean(d**2)) < 0.1 and np.abs(d).max() < 0.5  # px
        truth = pd.read_parquet(frames / name / "truth" / "body.parquet")[COM].to_numpy()
        com_v = pd.read_parquet(h264 / name / "body.parquet")[COM].to_numpy()
        com_f = pd.read_parquet(seq / name / "body.parquet")[COM].to_numpy()
        assert 1e3 * np.abs(com_v - com_f).max() < 0.05  # mm; measured 0.011
        assert 1e3 * np.abs(com_f - truth).max() < 0.2 and 1e3 * np.abs(com_v - truth).max() < 0.2
        ta = pd.read_parquet(h264 / name / "trial.parquet")
        tb = pd.read_parquet(seq / name / "trial.parquet")
        assert ta[["status", "reason", "outcome"]].equals(tb[["status", "reason", "outcome"]])
        np.testing.assert_allclose(tb[["v0_m_s", "beta0_deg"]], ta[["v0_m_s", "beta0_deg"]],
                                   atol=0.1)
        assert (seq / name / "recording.rrd").stat().st_size > 0


@pytest.fixture(scope="module")
def twelve_bit_trial(tmp_path_factory) -> Path:
    """A studio trial's three cameras as folders of 16-bit PNG frames of 12-bit values."""
    out = tmp_path_factory.mktemp("twelve") / "t"
    spec = TrialSpec(0.03, 0.6, np.radians(12), n_frames=N_FRAMES, encounter_fraction=0.5)
    render_trial(ANIMAL, spec, out, "t", ANIMAL.cameras(),
                 RenderSettings(supersample=1, max_shutter_samples=1, hazards=Hazards.none()),
                 force=True, media="png12-sequence")
    return out


def test_mraw_and_cine_cameras_are_aligned_by_their_trigger_frames(twelve_bit_trial, tmp_path):
    """The 12-bit frames as three recordings that start and end at different frames:
    aligned by their triggers, they give the frame folders' body poses."""
    names = [c.name for c in ANIMAL.cameras()]
    frames = {c: [f for _, f in iter_frames(twelve_bit_trial / c)] for c in names}
    videos = [write_mraw(tmp_path / "dorsal1.mraw", frames["dorsal1"], bits=12, fps=500,
                         start_frame=-5),  # trigger at frame 5
              write_cine(tmp_path / "dorsal2.cine", frames["dorsal2"][2:], layout="p12",
                         fps=500, first_image=-3, real_bpp=12),  # its first 2 frames lost
              write_mraw(tmp_path / "lateral.mraw", frames["lateral"][:-3], bits=16, fps=500,
                         start_frame=-5, effective=(12, "Lower"))]  # its last 3 lost
    config = load_config(SAMPLE_CONFIG)
    reference = reconstruct_trial([twelve_bit_trial / c for c in names], ANIMAL.cameras(),
                                  config, jobs=1)
    result = reconstruct_trial(videos, ANIMAL.cameras(), config, jobs=1)
    assert reference.frame_offsets == {}
    assert result.frame_offsets == {"dorsal1": 0, "dorsal2": -2, "lateral": 0}
    assert len(result.body) == len(reference.body) == N_FRAMES
    all_three = slice(2, N_FRAMES - 3)
    np.testing.assert_allclose(result.body[COM].to_numpy()[all_three],
                               reference.body[COM].to_numpy()[all_three], atol=2e-5)
    assert (result.body.n_cameras.to_numpy()[all_three] == 3).all()
    assert (result.body.n_cameras.to_numpy()[:2] == 2).all()
    assert (result.body.n_cameras.to_numpy()[-3:] == 2).all()


def _info(trigger: int | None) -> MediaInfo:
    return MediaInfo(Path("x"), 10, 500.0, 8, 8, True, trigger_frame=trigger)


def test_trigger_offsets_and_the_configs_own_offsets():
    config = load_config(SAMPLE_CONFIG)
    aligned, warnings = align_to_triggers(config, {"a": _info(100), "b": _info(40)})
    assert aligned.frame_offsets == {"a": 0, "b": -60} and warnings == []
    mixed, warnings = align_to_triggers(config, {"a": _info(100), "b": _info(None)})
    assert mixed is config
    assert warnings == ["camera(s) b record no trigger frame: the cameras are not aligned by "
                        "their triggers (set session.frame_offsets)"]
    explicit = replace(config, frame_offsets={"a": 3})
    kept, warnings = align_to_triggers(explicit, {"a": _info(100), "b": _info(40)})
    assert kept is explicit and "session.frame_offsets overrides" in warnings[0]
    same = replace(config, frame_offsets={"a": 70, "b": 10})
    assert align_to_triggers(same, {"a": _info(100), "b": _info(40)}) == (same, [])
    assert align_to_triggers(config, {"a": _info(None), "b": _info(None)}) == (config, [])


def test_a_trial_folder_may_hold_frame_folders_mraw_and_cine(tmp_path):
    trial = tmp_path / "t"
    (trial / "dorsal1").mkdir(parents=True)
    (trial / "truth").mkdir()
    (trial / "dorsal2.mraw").touch()
    (trial / "dorsal2.cihx").touch()
    (trial / "lateral.cine").touch()
    (trial / "spare.cine").touch()
    videos, warnings = find_videos(trial, ["dorsal1", "dorsal2", "lateral"])
    assert videos == {"dorsal1": trial / "dorsal1", "dorsal2": trial / "dorsal2.mraw",
                      "lateral": trial / "lateral.cine"}
    assert warnings == [f"{trial}: video(s) of no configured camera ignored: spare.cine"]
    (trial / "dorsal1.mp4").touch()
    with pytest.raises(InputError, match=r"several videos of camera\(s\) dorsal1: dorsal1, "
                                         r"dorsal1\.mp4"):
        find_videos(trial, ["dorsal1", "dorsal2", "lateral"])


def test_a_cameras_media_digest_covers_every_file_of_it(tmp_path):
    frames = [np.full((4, 4), k, np.uint8) for k in range(3)]
    folder = tmp_path / "dorsal1"
    folder.mkdir()
    for k, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"f{k}.png"), frame)
    before = media_digest(folder)
    cv2.imwrite(str(folder / "f1.png"), frames[0])
    changed = media_digest(folder)
    (folder / "f1.png").rename(folder / "f5.png")  # a frame moved to another number
    assert len({before, changed, media_digest(folder)}) == 3
    mraw = write_mraw(tmp_path / "dorsal2.mraw", frames, bits=8, fps=500)
    before = media_digest(mraw)
    mraw.with_suffix(".cihx").write_bytes(mraw.with_suffix(".cihx").read_bytes().replace(
        b"<recordRate>500", b"<recordRate>1000"))
    assert media_digest(mraw) != before
