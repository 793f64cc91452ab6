"""Tests of video reading (gaptrack.io.media): luma frames, keyframe segments, seeking."""

from __future__ import annotations

from itertools import pairwise
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gaptrack.errors import InputError
from gaptrack.io.media import (
    MediaInfo,
    VideoWriter,
    iter_frames,
    keyframe_segments,
    probe,
    probe_all,
)
from gaptrack.tags.run import DetectOptions, detect_files
from tests.test_track import trial_frames  # noqa: F401  (fixture)

SIZE = (160, 96)


def _noise_video(path: Path, n: int, keyframe_every: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (SIZE[1], SIZE[0]), dtype=np.uint8) for _ in range(n)]
    with VideoWriter(path, 500.0, SIZE, keyframe_every=keyframe_every) as writer:
        for f in frames:
            writer.write(f)
    return frames


def test_probing_several_files_gives_each_file_its_info_and_the_first_error(tmp_path):
    good = [tmp_path / f"cam{k}.mp4" for k in range(3)]
    for k, path in enumerate(good):
        _noise_video(path, 4 + k, 2)
    assert [info.n_frames for info in probe_all(good)] == [4, 5, 6]
    bad = [tmp_path / "bad1.mp4", tmp_path / "bad2.mp4"]
    for path in bad:
        path.write_bytes(b"not a video")
    with pytest.raises(InputError, match=r"bad1\.mp4"):
        probe_all([good[0], bad[0], good[1], bad[1]])


def test_frames_are_the_stored_limited_range_luma(tmp_path):
    """Grey levels g are stored as luma 16 + g * 219 / 255 and handed over unchanged."""
    path = tmp_path / "flat.mp4"
    levels = [0, 64, 128, 255]
    with VideoWriter(path, 500.0, SIZE) as writer:
        for g in levels:
            writer.write(np.full((SIZE[1], SIZE[0]), g, np.uint8))
    frames = [f for _, f in iter_frames(path)]
    assert all(f.dtype == np.uint8 and f.shape == (SIZE[1], SIZE[0]) for f in frames)
    for g, f in zip(levels, frames, strict=True):
        assert abs(float(np.median(f)) - (16 + g * 219 / 255)) <= 1


def test_segments_decode_exactly_the_frames_of_a_full_pass(tmp_path):
    path = tmp_path / "gop.mp4"
    _noise_video(path, 60, keyframe_every=10)
    info = probe(path)
    assert info.keyframes[:1] == (0,) and len(info.keyframes) >= 5
    assert info.codec == "h264" and "mp4" in info.container
    segments = keyframe_segments(info, 15)
    assert len(segments) >= 2 and all(start in info.keyframes for start, _ in segments)
    full = [(i, f.copy()) for i, f in iter_frames(path)]
    parts = [(i, f.copy()) for start, stop in segments for i, f in iter_frames(path, start, stop)]
    assert [i for i, _ in parts] == [i for i, _ in full] == list(range(60))
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(full, parts, strict=True))
    # a range that starts between keyframes decodes from the keyframe before it
    middle = [(i, f) for i, f in iter_frames(path, 33, 37)]
    assert [i for i, _ in middle] == [33, 34, 35, 36]
    assert all(np.array_equal(f, full[i][1]) for i, f in middle)


@given(n=st.integers(1, 400), min_frames=st.integers(1, 120),
       keys=st.sets(st.integers(1, 399), max_size=40))
def test_keyframe_segments_cover_the_video_in_long_enough_ranges(n, min_frames, keys):
    keyframes = tuple(sorted({0} | {k for k in keys if k < n}))
    info = MediaInfo(Path("v.mp4"), n, 500.0, 8, 8, True, keyframes=keyframes)
    segments = keyframe_segments(info, min_frames)
    assert segments[0][0] == 0 and segments[-1][1] == n
    assert all(a[1] == b[0] for a, b in pairwise(segments))
    assert all(start in keyframes for start, _ in segments)
    if len(segments) > 1:
        assert all(stop - start >= min_frames for start, stop in segments)


def test_segmented_detection_is_the_same_for_any_worker_count(trial_frames, tmp_path):  # noqa: F811
    """A video cut into keyframe segments gives one table whatever the worker count, with
    the tags an uncut pass finds. Each segment starts with a full-frame detection; tracked
    corners converge to the same edge fit from different starts, so cut and uncut passes
    agree to twice the refinement's tolerance (0.01 px each)."""
    path = tmp_path / "dorsal.mp4"
    h, w = trial_frames[0].shape
    with VideoWriter(path, 500.0, (w, h), keyframe_every=8) as writer:
        for f in trial_frames:
            writer.write(np.clip((f.astype(float) - 16) * 255 / 219, 0, 255).astype(np.uint8))
    segments = keyframe_segments(probe(path), 8)
    assert len(segments) >= 2
    cut = DetectOptions(segment_frames=8)
    one = detect_files([path], cut, jobs=1)
    two = detect_files([path], cut, jobs=2)
    whole = detect_files([path], DetectOptions(segment_frames=10_000), jobs=1)
    full_frame = detect_files([path], DetectOptions(tracking=False), jobs=1)
    assert one.equals(two)
    parts: list = []
    for jobs in (1, 2):  # each segment is handed over once, in order, as the table has it
        parts.clear()
        table = detect_files([path], cut, jobs=jobs, on_part=lambda *part: parts.append(part))
        assert sorted(seg for _, seg, _ in parts) == segments
        assert {camera for camera, _, _ in parts} == {"dorsal"}
        assert pd.concat([d for _, _, d in sorted(parts, key=lambda p: p[1])],
                         ignore_index=True).equals(table)
    assert len(one) == len(trial_frames) and one.frame.tolist() == list(range(len(trial_frames)))
    assert one[["frame", "tag_id"]].equals(whole[["frame", "tag_id"]])
    assert one[["frame", "tag_id"]].equals(full_frame[["frame", "tag_id"]])
    corners = [f"{a}{i}" for i in range(4) for a in "uv"]
    starts = [start for start, _ in segments]
    np.testing.assert_allclose(one.loc[starts, corners], full_frame.loc[starts, corners],
                               atol=1e-9)
    np.testing.assert_allclose(one[corners].to_numpy(), whole[corners].to_numpy(), atol=0.02)


@pytest.mark.parametrize("stop", [0, 1])
def test_an_image_is_one_frame_zero(tmp_path, stop):
    import cv2

    path = tmp_path / "a.png"
    cv2.imwrite(str(path), np.zeros((8, 8), np.uint8))
    assert keyframe_segments(probe(path), 5) == [(0, None)]  # the whole file
    assert [i for i, _ in iter_frames(path, 0, stop)] == list(range(stop))


def test_a_video_corrupt_in_the_middle_is_an_error_naming_the_frame(tmp_path):
    """OpenCV stops quietly at damaged data, which loses the rest of the trial unseen;
    gaptrack's reader says where decoding failed."""
    from gaptrack.errors import InputError

    path = tmp_path / "damaged.mp4"
    _noise_video(path, 60, keyframe_every=10)
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 20_000] = np.random.default_rng(1).integers(0, 256, 20_000,
                                                                      dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"cannot be decoded after frame \d+") as info:
        for _ in iter_frames(path):
            pass
    assert str(path) in str(info.value)


@pytest.mark.parametrize(("codec", "pix_fmt", "suffix", "tolerance"), [
    ("rawvideo", "gray", ".avi", 0.0),  # uncompressed 8-bit mono, as high-speed cameras save
    ("rawvideo", "bgr24", ".avi", 0.0),  # uncompressed colour: converted to grey by FFmpeg
    ("png", "rgb24", ".mov", 0.0),
    ("ffv1", "gray16le", ".mkv", 0.0),  # lossless 16-bit mono: handed over as uint16
    ("mjpeg", "yuvj420p", ".avi", 2.0),  # full-range luma plane (lossy)
])
def test_camera_formats_read_back_as_their_grey_levels(tmp_path, codec, pix_fmt, suffix,
                                                       tolerance):
    import av

    rng = np.random.default_rng(2)
    ramp = np.linspace(10, 245, 64)[None, :] + np.zeros((48, 1))  # the full grey range
    frames = [np.clip(ramp + rng.normal(0, 3, ramp.shape), 0, 255).astype(np.uint8)
              for _ in range(5)]
    deep = pix_fmt == "gray16le"
    path = tmp_path / f"camera{suffix}"
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=500)
        stream.width, stream.height, stream.pix_fmt = 64, 48, pix_fmt
        stream.bit_rate = 50_000_000  # 100 kB a frame: MJPEG at camera quality
        for k, frame in enumerate(frames):
            picture = (av.VideoFrame.from_ndarray(frame.astype(np.uint16) * 257, format=pix_fmt)
                       if deep else
                       av.VideoFrame.from_ndarray(frame, format="gray").reformat(format=pix_fmt))
            picture.pts = k
            container.mux(stream.encode(picture))
        container.mux(stream.encode())
    out = list(iter_frames(path))
    assert [i for i, _ in out] == list(range(5)) and probe(path).n_frames == 5
    for (_, got), want in zip(out, frames, strict=True):
        assert got.shape == (48, 64) and got.dtype == (np.uint16 if deep else np.uint8)
        levels = got / 257.0 if deep else got.astype(float)
        if tolerance == 0:
            np.testing.assert_array_equal(levels, want)
        else:  # lossy: the grey range is kept (column means along the ramp)
            assert np.abs(levels.mean(0) - want.mean(0)).max() <= tolerance


def _encoded(path: Path, frames: list[np.ndarray], codec: str = "libx264",
             keyframe_every: int = 9) -> None:
    """Encode grey frames with PyAV into the container that ``path``'s suffix names."""
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=500)
        stream.width, stream.height, stream.pix_fmt = SIZE[0], SIZE[1], "yuv420p"
        stream.codec_context.gop_size = keyframe_every
        for k, frame in enumerate(frames):
            picture = av.VideoFrame.from_ndarray(frame, format="gray")
            picture.pts = k
            container.mux(stream.encode(picture))
        container.mux(stream.encode())


@pytest.mark.parametrize("suffix", [".mkv", ".ts", ".mov"])
def test_segments_are_exact_in_every_container(tmp_path, suffix):
    """MPEG-TS seeks by bytes and can land after the keyframe asked for: the reader then
    decodes from the start, so no frame is lost."""
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, (SIZE[1], SIZE[0]), dtype=np.uint8) for _ in range(60)]
    path = tmp_path / f"v{suffix}"
    _encoded(path, frames)
    info = probe(path)
    full = [(i, f.copy()) for i, f in iter_frames(path)]
    assert [i for i, _ in full] == list(range(60)) and info.n_frames == 60
    segments = keyframe_segments(info, 9)
    assert len(segments) >= 3
    parts = [(i, f.copy()) for a, b in segments for i, f in iter_frames(path, a, b)]
    assert [i for i, _ in parts] == list(range(60))
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(full, parts, strict=True))
    assert [i for i, _ in iter_frames(path, 20, 25)] == [20, 21, 22, 23, 24]


def test_a_video_without_timestamps_is_read_whole(tmp_path):
    """A raw H.264 stream has no container timestamps: its frames are counted, and it is
    one segment, read to its end."""
    rng = np.random.default_rng(4)
    frames = [rng.integers(0, 256, (SIZE[1], SIZE[0]), dtype=np.uint8) for _ in range(30)]
    path = tmp_path / "raw.h264"
    _encoded(path, frames)
    info = probe(path)
    assert info.keyframes == () and info.n_frames == 30
    assert keyframe_segments(info, 10) == [(0, None)]
    assert [i for i, _ in iter_frames(path)] == list(range(30))
    table = detect_files([path], DetectOptions(segment_frames=10), jobs=1)
    assert table.empty  # noise, no tags; the point is that it ran to the end


def test_segment_length_must_be_positive():
    from gaptrack.errors import ConfigError

    with pytest.raises(ConfigError, match="segment_frames"):
        DetectOptions(segment_frames=0)
    with pytest.raises(ConfigError, match="at least one frame"):
        keyframe_segments(MediaInfo(Path("v.mp4"), 10, 500.0, 8, 8, True, keyframes=(0,)), 0)


def test_a_file_given_twice_is_detected_twice(trial_frames, tmp_path):  # noqa: F811
    path = tmp_path / "dorsal.mp4"
    h, w = trial_frames[0].shape
    with VideoWriter(path, 500.0, (w, h), keyframe_every=8) as writer:
        for f in trial_frames:
            writer.write(f)
    once = detect_files([path], DetectOptions(segment_frames=8), jobs=1)
    twice = detect_files([path, path], DetectOptions(segment_frames=8), jobs=2)
    assert len(twice) == 2 * len(once) > 0
    assert twice.iloc[len(once):].reset_index(drop=True).equals(once)
