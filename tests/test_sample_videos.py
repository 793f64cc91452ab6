"""The shipped sample sessions are complete, valid and detectable."""

from __future__ import annotations

import tomllib
from itertools import islice
from pathlib import Path

import numpy as np
import pytest

from gaptrack.io.cameras import read_cameras
from gaptrack.io.media import iter_frames, probe
from gaptrack.io.tables import TRUTH_BODY, TRUTH_CORNERS, TRUTH_TAGS, TRUTH_TRIAL, read_table
from gaptrack.tags.detect import detect

SAMPLES = Path(__file__).resolve().parents[1] / "sample_videos"


@pytest.mark.parametrize("name", ["animal", "robot"])
def test_sample_session_is_complete(name):
    session = SAMPLES / name
    config = tomllib.loads((session / "session.toml").read_text())
    cameras = config["session"]["cameras"]
    assert [c.name for c in read_cameras(session / "truth" / "cameras.parquet")] == cameras
    for trial in config["trial"]:
        folder = session / trial["folder"]
        truth = read_table(folder / "truth" / "trial.parquet", TRUTH_TRIAL).iloc[0]
        for schema, file in ((TRUTH_BODY, "body"), (TRUTH_TAGS, "tags"),
                             (TRUTH_CORNERS, "corners")):
            read_table(folder / "truth" / f"{file}.parquet", schema)
        for cam in cameras:
            assert probe(folder / f"{cam}.mp4").n_frames == truth.n_frames
        assert (session / "calibration" / f"{cameras[0]}.png").is_file()


@pytest.mark.parametrize("name", ["animal", "robot"])
def test_sample_video_frames_match_truth(name):
    session = SAMPLES / name
    trial = tomllib.loads((session / "session.toml").read_text())["trial"][0]
    folder = session / trial["folder"]
    corners = read_table(folder / "truth" / "corners.parquet", TRUTH_CORNERS)
    truth = corners[corners.camera == "dorsal1"].set_index("frame")
    checked = 0
    for frame, image in islice(iter_frames(folder / "dorsal1.mp4"), 0, 120, 8):
        row = truth.loc[frame]
        if not row.visible:
            continue
        checked += 1
        found = detect(image)
        expected = np.array([[row[f"u{i}"], row[f"v{i}"]] for i in range(4)])
        assert [d.tag_id for d in found] == [int(row.tag_id)]
        np.testing.assert_allclose(found[0].corners, expected, atol=0.3)
    assert checked >= 5
