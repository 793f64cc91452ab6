"""High-speed camera inputs (issue 19): numbered image sequences, Photron MRAW/CIHX and
Phantom CINE, read back frame-exact with the header's rate, bit depth and trigger."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaptrack.calibration.calibrate import calibration_image
from gaptrack.errors import InputError, OutputExistsError
from gaptrack.io.media import iter_frames, keyframe_segments, media_files, probe
from gaptrack.io.packed import unpack
from gaptrack.io.sequence import SequenceWriter
from gaptrack.tags.run import DetectOptions, camera_name, detect_files
from tests.formats import pack_bits, write_cine, write_mraw
from tests.test_track import trial_frames  # noqa: F401  (fixture)

H, W = 6, 8


def _frames(n: int, bits: int, seed: int = 0) -> list[np.ndarray]:
    """Random frames using the full range of ``bits`` (uint8 up to 8 bits, else uint16)."""
    rng = np.random.default_rng(seed)
    dtype = np.uint8 if bits <= 8 else np.uint16
    frames = [rng.integers(0, 1 << bits, (H, W)).astype(dtype) for _ in range(n)]
    frames[0][0, :2] = [0, (1 << bits) - 1]  # both ends of the range
    return frames


def _read(path) -> list[tuple[int, np.ndarray]]:
    return [(i, f.copy()) for i, f in iter_frames(path)]


def _assert_exact(read, frames, indices=None) -> None:
    assert [i for i, _ in read] == (list(range(len(frames))) if indices is None else indices)
    for (_, got), want in zip(read, frames, strict=True):
        assert got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(got, want)


# ---------------------------------------------------------------------------- packing


@settings(max_examples=50, deadline=None)
@given(st.sampled_from([10, 12]), st.integers(1, 40), st.integers(0, 2**32 - 1))
def test_packed_pixels_unpack_to_the_values_packed(bits, groups, seed):
    n = groups * (4 if bits == 10 else 2)
    values = np.random.default_rng(seed).integers(0, 1 << bits, n).astype(np.uint16)
    data = np.frombuffer(pack_bits(values, bits), np.uint8)
    assert len(data) == n * bits // 8
    np.testing.assert_array_equal(unpack(data, bits), values)


def test_twelve_bit_packing_is_two_pixels_in_three_bytes_high_nibble_first():
    data = np.frombuffer(bytes([0xAB, 0xCD, 0xEF]), np.uint8)
    assert unpack(data, 12).tolist() == [0xABC, 0xDEF]
    data = np.frombuffer(bytes([0b11111111, 0b11000000, 0b00010000, 0b00000100, 0b00000011]),
                         np.uint8)
    assert unpack(data, 10).tolist() == [1023, 1, 1, 3]


# ---------------------------------------------------------------------------- MRAW


@pytest.mark.parametrize("bits", [8, 10, 12, 16])
def test_mraw_reads_back_frame_exact_with_rate_depth_and_trigger(tmp_path, bits):
    frames = _frames(5, bits)
    path = write_mraw(tmp_path / "dorsal1.mraw", frames, bits=bits, fps=2000,
                      start_frame=-3, trigger_frame=0)
    info = probe(path)
    assert (info.n_frames, info.width, info.height, info.fps) == (5, W, H, 2000.0)
    assert info.bit_depth == bits and info.trigger_frame == 3 and info.dropped == ()
    assert info.container == "mraw" and info.is_video
    _assert_exact(_read(path), frames)
    _assert_exact(list(iter_frames(path, 2, 4)), frames[2:4], [2, 3])
    assert media_files(path) == [path, path.with_suffix(".cihx")]
    assert camera_name(path) == "dorsal1"


def test_mraw_header_may_be_the_old_text_cih_and_either_file_may_be_named(tmp_path):
    frames = _frames(3, 12)
    path = write_mraw(tmp_path / "lateral.mraw", frames, bits=12, fps=500, header="cih",
                      start_frame=10, trigger_frame=0)
    info = probe(path.with_suffix(".cih"))
    assert (info.fps, info.bit_depth, info.trigger_frame) == (500.0, 12, -10)
    _assert_exact(_read(path.with_suffix(".cih")), frames)


def test_cihx_without_a_preamble_and_without_trigger_fields(tmp_path):
    path = write_mraw(tmp_path / "c.mraw", _frames(2, 8), bits=8, fps=1000, preamble=False,
                      start_frame=None, trigger_frame=None)
    assert probe(path).trigger_frame is None


def test_sixteen_bit_mraw_reports_its_effective_depth(tmp_path):
    frames = _frames(2, 12)
    lower = write_mraw(tmp_path / "a.mraw", frames, bits=16, fps=500, effective=(12, "Lower"))
    higher = write_mraw(tmp_path / "b.mraw", [f << 4 for f in frames], bits=16, fps=500,
                        effective=(12, "Higher"))
    assert probe(lower).bit_depth == 12
    assert probe(higher).bit_depth == 16  # values kept as stored, scaled up
    _assert_exact(_read(higher), [f << 4 for f in frames])


def test_mraw_errors_name_the_file_and_the_field(tmp_path):
    frames = _frames(4, 12)
    path = write_mraw(tmp_path / "cam.mraw", frames, bits=12, fps=500)
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(InputError, match=r"cam\.mraw: the file holds 283 bytes, 3\.93.* "
                                         r"header says 4 frames"):
        probe(path)
    lone = tmp_path / "lone.mraw"
    lone.write_bytes(b"\0" * 96)
    with pytest.raises(InputError, match=r"lone\.mraw: no camera information header") as err:
        probe(lone)
    assert "lone.cihx" in err.value.hint
    colour = write_mraw(tmp_path / "col.mraw", frames, bits=12, fps=500, colour="Color")
    with pytest.raises(InputError, match=r"col\.cihx: colour MRAW \(colorInfo/type 'Color'\)"):
        probe(colour)
    tiff = write_mraw(tmp_path / "tif.mraw", frames, bits=12, fps=500, header="cih",
                      file_format="Tiff")
    with pytest.raises(InputError, match=r"tif\.cih: File Format is 'Tiff'"):
        probe(tiff)
    text = (tmp_path / "cam.cihx").read_bytes().replace(b"<recordRate>500", b"<recordRate>fast")
    (tmp_path / "cam.cihx").write_bytes(text)
    with pytest.raises(InputError, match=r"cam\.cihx: recordRate is 'fast', not a number"):
        probe(path)
    (tmp_path / "cam.cihx").write_bytes(b"\0\1 not xml")
    with pytest.raises(InputError, match=r"no <cih> element"):
        probe(path)


# ---------------------------------------------------------------------------- CINE


@pytest.mark.parametrize(("layout", "bits", "real_bpp"),
                         [("8", 8, 8), ("16", 12, 12), ("p10", 10, 10), ("p12", 12, 12)])
def test_cine_reads_back_frame_exact_top_down_with_rate_and_signed_first_image(
        tmp_path, layout, bits, real_bpp):
    frames = _frames(4, bits, seed=1)
    path = write_cine(tmp_path / "dorsal2.cine", frames, layout=layout, fps=1500,
                      first_image=-2, real_bpp=real_bpp)
    info = probe(path)
    assert (info.n_frames, info.width, info.height, info.fps) == (4, W, H, 1500.0)
    assert info.bit_depth == bits and info.trigger_frame == 2 and info.container == "cine"
    read = _read(path)
    _assert_exact(read, frames)
    assert read[0][1][0, :2].tolist() == [0, (1 << bits) - 1]  # the top row comes first
    _assert_exact(list(iter_frames(path, 1, 3)), frames[1:3], [1, 2])


def test_cine_trigger_may_lie_after_the_file(tmp_path):
    path = write_cine(tmp_path / "c.cine", _frames(2, 8), layout="8", fps=500,
                      first_image=-10, real_bpp=8, annotation=b"")
    assert probe(path).trigger_frame == 10
    path = write_cine(tmp_path / "d.cine", _frames(2, 8), layout="8", fps=500,
                      first_image=7, real_bpp=8)
    assert probe(path).trigger_frame == -7


def test_cine_errors_name_the_file_and_the_field(tmp_path):
    frames = _frames(3, 8)
    jpeg = write_cine(tmp_path / "j.cine", frames, layout="8", fps=500, first_image=0,
                      real_bpp=8, compression=1)
    with pytest.raises(InputError, match=r"j\.cine: Compression is 1 \(JPEG"):
        probe(jpeg)
    bad = tmp_path / "x.cine"
    bad.write_bytes(b"RIFF" + bytes(100))
    with pytest.raises(InputError, match=r"x\.cine: not a Phantom CINE file"):
        probe(bad)
    cut = write_cine(tmp_path / "cut.cine", frames, layout="8", fps=500, first_image=0,
                     real_bpp=8)
    cut.write_bytes(cut.read_bytes()[:-60])
    with pytest.raises(InputError, match=r"cut\.cine: image 2's offset .* outside the file"):
        probe(cut)
    short = write_cine(tmp_path / "short.cine", frames, layout="8", fps=500, first_image=0,
                       real_bpp=8)
    short.write_bytes(short.read_bytes()[:-10])
    with pytest.raises(InputError, match=r"short\.cine: image 2 holds 38 bytes, 48 needed"):
        _read(short)


# ---------------------------------------------------------------------------- sequences


def _write_sequence(folder: Path, frames, numbers, name="dorsal1_{:d}.png") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for number, frame in zip(numbers, frames, strict=True):
        assert cv2.imwrite(str(folder / name.format(number)), frame)
    return folder


def test_a_sequence_is_read_in_natural_order_with_gaps_as_dropped_frames(tmp_path):
    frames = _frames(5, 8)
    numbers = [8, 9, 10, 11, 14]  # "10" sorts before "8" as text; 12 and 13 were dropped
    folder = _write_sequence(tmp_path / "dorsal1", frames, numbers)
    (folder / "notes.txt").write_text("not a frame")
    info = probe(folder)
    assert (info.n_frames, info.dropped) == (7, (4, 5))
    assert np.isnan(info.fps) and info.container == "sequence" and info.bit_depth == 8
    assert info.dropped_summary() == "2 dropped frames (frame numbers jump at frames 4)"
    _assert_exact(_read(folder), frames, [0, 1, 2, 3, 6])
    _assert_exact(list(iter_frames(folder, 2, 6)), frames[2:4], [2, 3])
    assert keyframe_segments(info, 3) == [(0, 3), (3, 7)]
    assert camera_name(folder) == "dorsal1" and len(media_files(folder)) == 5


def test_sixteen_bit_frames_keep_their_twelve_bit_values(tmp_path):
    frames = _frames(3, 12)
    folder = _write_sequence(tmp_path / "cam", frames, [1, 2, 3], "C001H001S0001{:06d}.tif")
    info = probe(folder)
    assert info.bit_depth == 16 and info.n_frames == 3
    _assert_exact(_read(folder), frames)


def test_a_sequence_folder_must_hold_one_numbered_series(tmp_path):
    frames = _frames(2, 8)
    mixed = _write_sequence(tmp_path / "mixed", frames, [1, 2])
    _write_sequence(mixed, frames[:1], [1], "other_{:d}.png")
    with pytest.raises(InputError, match=r"mixed: the frame folder mixes 2 numbered series: "
                                         r"dorsal1_#\.png \(2 files\); other_#\.png \(1 files\)"):
        probe(mixed)
    suffixes = _write_sequence(tmp_path / "suffixes", frames, [1, 2])
    _write_sequence(suffixes, frames[:1], [3], "dorsal1_{:d}.bmp")
    with pytest.raises(InputError, match=r"mixes 2 numbered series"):
        probe(suffixes)
    nameless = _write_sequence(tmp_path / "nameless", frames[:1], [0], "grid.png")
    with pytest.raises(InputError, match=r"image 'grid.png' has no frame number"):
        probe(nameless)
    twice = _write_sequence(tmp_path / "twice", frames, [1, 2], "f{:d}.png")
    _write_sequence(twice, frames[:1], [1], "f{:02d}.png")
    with pytest.raises(InputError, match=r"frames 'f01.png' and 'f1.png' have the same number"):
        probe(twice)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"empty: no image files in the frame folder"):
        probe(tmp_path / "empty")
    sizes = _write_sequence(tmp_path / "sizes", frames, [1, 2])
    cv2.imwrite(str(sizes / "dorsal1_3.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(InputError, match=r"dorsal1_3\.png: frame is 4x4 8-bit but the "
                                         r"sequence's first frame dorsal1_1\.png is 8x6 8-bit"):
        _read(sizes)


# ---------------------------------------------------------------------------- detection


def test_detections_are_the_same_from_a_sequence_an_mraw_and_a_cine(trial_frames, tmp_path):  # noqa: F811
    """The same 8-bit frames in three lossless formats, and as 16-bit values (v * 257):
    the same detections, frame for frame, tracked alike (16-bit frames go to 8 bits
    whole before tracking); the sequence in segments (every frame is a keyframe) as one
    pass would."""
    frames = trial_frames[:12]
    (tmp_path / "sixteen").mkdir()
    folder = _write_sequence(tmp_path / "seq" / "dorsal", frames, range(100, 112),
                             "img{:04d}.png")
    recordings = [write_mraw(tmp_path / "dorsal.mraw", frames, bits=8, fps=500),
                  write_cine(tmp_path / "dorsal.cine", frames, layout="8", fps=500,
                             first_image=0, real_bpp=8),
                  write_mraw(tmp_path / "sixteen" / "dorsal.mraw",
                             [f.astype(np.uint16) * 257 for f in frames], bits=16, fps=500)]
    options = DetectOptions(segment_frames=5)
    reference = detect_files([folder], options, jobs=1)
    assert len(reference) == len(frames) and reference.camera.unique().tolist() == ["dorsal"]
    assert reference.frame.tolist() == list(range(len(frames)))
    for path in recordings:
        got = detect_files([path], options, jobs=1)
        assert got.drop(columns="source").equals(reference.drop(columns="source"))
    whole = detect_files([folder], DetectOptions(segment_frames=1000), jobs=2)
    assert whole[["frame", "tag_id"]].equals(reference[["frame", "tag_id"]])


# ---------------------------------------------------------------------------- calibration


def test_a_one_frame_folder_or_a_recording_is_a_calibration_image(tmp_path):
    frame = _frames(1, 8)[0]
    folder = _write_sequence(tmp_path / "dorsal1", [frame], [1])
    np.testing.assert_array_equal(calibration_image(folder), frame)
    mraw = write_mraw(tmp_path / "dorsal2.mraw", [frame] * 3, bits=8, fps=500)
    np.testing.assert_array_equal(calibration_image(mraw), frame)  # the frames' median


def test_a_twelve_bit_one_frame_folder_is_a_calibration_image(tmp_path):
    frame = _frames(1, 12)[0]
    folder = _write_sequence(tmp_path / "dorsal1", [frame], [1])
    np.testing.assert_array_equal(calibration_image(folder), frame)


# ---------------------------------------------------------------------------- writing


def test_a_sequence_writer_replaces_a_folder_whole_and_only_with_force(tmp_path):
    frames = _frames(3, 12)
    with SequenceWriter(tmp_path / "cam", "cam_") as writer:
        writer.write(frames[0])
        writer.write(frames[1], 2)  # frame 1 dropped
        writer.write(frames[2])
    info = probe(tmp_path / "cam")
    assert (info.n_frames, info.dropped) == (4, (1,))
    _assert_exact(_read(tmp_path / "cam"), frames, [0, 2, 3])
    with pytest.raises(OutputExistsError):
        SequenceWriter(tmp_path / "cam", "cam_", force=False).__enter__()
    with pytest.raises(RuntimeError), SequenceWriter(tmp_path / "cam", "cam_") as writer:
        writer.write(frames[0])
        raise RuntimeError("interrupted")
    assert probe(tmp_path / "cam").n_frames == 4  # the old folder is kept whole
    with SequenceWriter(tmp_path / "cam", "cam_") as writer:
        writer.write(frames[1])
    _assert_exact(_read(tmp_path / "cam"), frames[1:2])  # no frame of the old folder left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cam"]


def test_the_cli_reads_recordings_and_reports_their_errors_in_one_line(tmp_path):
    from typer.testing import CliRunner

    from gaptrack.cli import app

    runner = CliRunner()
    path = write_cine(tmp_path / "dorsal1.cine", _frames(2, 12), layout="p12", fps=500,
                      first_image=0, real_bpp=12)
    result = runner.invoke(app, ["detect", str(path), "--json"])
    assert result.exit_code == 0 and result.output.strip() == "[]"
    mixed = _write_sequence(tmp_path / "mixed", _frames(2, 8), [1, 2])
    _write_sequence(mixed, _frames(1, 8), [1], "b{:d}.png")
    result = runner.invoke(app, ["detect", str(mixed), "--json"])
    assert result.exit_code == 1 and "mixes 2 numbered series" in result.output
    assert "Traceback" not in result.output
    result = runner.invoke(app, ["simulate", "--format", "webm", "-o", str(tmp_path / "s")])
    assert result.exit_code == 1 and "unknown studio media format 'webm'" in result.output


def test_an_mraw_probe_follows_a_change_of_its_header(tmp_path):
    path = write_mraw(tmp_path / "cam.mraw", _frames(2, 8), bits=8, fps=500)
    assert probe(path).fps == 500.0
    header = path.with_suffix(".cihx")
    header.write_bytes(header.read_bytes().replace(b"<recordRate>500", b"<recordRate>2000"))
    assert probe(path).fps == 2000.0
