"""Reading high-speed camera media (issue 19): frames per second of each reader.

Run from the repository root::

    python benchmarks/bench_media.py [--frames 150]

Decodes the robot sample's dorsal1 video (H.264, 1920x1080), writes the frames as MRAW
(8, 12 packed, 16 bit), CINE (16 bit bottom-up, 12 bit packed) and numbered PNG frames (8
and 16 bit), then times a full pass of :func:`gaptrack.io.media.iter_frames` over each,
one after the other in this run (warm page cache: what is timed is reading and
unpacking, not the disk). 12-bit data are the 8-bit frames times 16.
"""

from __future__ import annotations

import argparse
import platform
import struct
import tempfile
import time
from datetime import date
from pathlib import Path

import cv2
import numpy as np

from gaptrack.io.media import VideoWriter, iter_frames, probe, set_decode_threads

VIDEO = (Path(__file__).resolve().parents[1] / "sample_videos" / "robot" / "trials"
         / "robot-gap0.8bl" / "dorsal1.mp4")


def pack12(frame: np.ndarray) -> bytes:
    """Two 12-bit pixels in three bytes, high nibble first (MRAW, CINE P12L)."""
    v = frame.astype(np.uint16).reshape(-1, 2)
    out = np.empty((len(v), 3), np.uint8)
    out[:, 0] = v[:, 0] >> 4
    out[:, 1] = ((v[:, 0] & 0x0F) << 4) | (v[:, 1] >> 8)
    out[:, 2] = v[:, 1] & 0xFF
    return out.tobytes()


def write_mraw(path: Path, frames: list[np.ndarray], bits: int) -> None:
    with path.open("wb") as f:
        for frame in frames:
            f.write(frame.astype(np.uint8).tobytes() if bits == 8 else
                    pack12(frame << 4) if bits == 12 else (frame.astype("<u2") << 4).tobytes())
    h, w = frames[0].shape
    path.with_suffix(".cih").write_text(
        f"Record Rate(fps) : 500\nTotal Frame : {len(frames)}\nImage Width : {w}\n"
        f"Image Height : {h}\nColor Type : Mono\nColor Bit : {bits}\nFile Format : MRaw\n"
        f"EffectiveBit Depth : 12\nEffectiveBit Side : Lower\nStart Frame : 0\n")


def write_cine(path: Path, frames: list[np.ndarray], packed: bool) -> None:
    h, w = frames[0].shape
    setup_len, n = 0x163C, len(frames)
    setup = bytearray(setup_len)
    setup[140:142] = b"ST"
    struct.pack_into("<H", setup, 142, setup_len)
    struct.pack_into("<I", setup, 768, 500)
    struct.pack_into("<I", setup, 896, 12)
    size = w * h * 3 // 2 if packed else 2 * w * h
    first = 44 + 40 + setup_len + 8 * n
    with path.open("wb") as f:
        f.write(struct.pack("<2sHHHiIiIIII8s", b"CI", 44, 0, 1, 0, n, 0, n, 44, 84,
                            84 + setup_len, bytes(8)))
        f.write(struct.pack("<IiiHHIIiiII", 40, w, h, 1, 16, 1024 if packed else 0, size,
                            0, 0, 0, 0))
        f.write(bytes(setup))
        f.write(struct.pack(f"<{n}q", *(first + k * (size + 8) for k in range(n))))
        for frame in frames:
            f.write(struct.pack("<I", 8) + struct.pack("<I", size))
            f.write(pack12(frame << 4) if packed else (frame[::-1].astype("<u2") << 4).tobytes())


def write_pngs(folder: Path, frames: list[np.ndarray], sixteen: bool) -> None:
    folder.mkdir()
    for k, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"f{k:06d}.png"), frame.astype(np.uint16) << 4 if sixteen
                    else frame)


def timed_pass(path: Path) -> tuple[float, int]:
    start = time.perf_counter()
    n = sum(1 for _ in iter_frames(path))
    return time.perf_counter() - start, n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150)
    args = parser.parse_args()
    set_decode_threads(1)  # one core per reader, as in a worker process
    frames = [f.copy() for _, (_, f) in zip(range(args.frames), iter_frames(VIDEO),
                                            strict=False)]
    h, w = frames[0].shape
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        cut = root / "video.mp4"
        with VideoWriter(cut, 500, (w, h), crf=18) as writer:
            for frame in frames:
                writer.write(frame)
        inputs = {"H.264 (PyAV decode, 1 thread)": cut}
        for bits in (8, 12, 16):
            write_mraw(root / f"m{bits}.mraw", frames, bits)
            inputs[f"MRAW {bits} bit"] = root / f"m{bits}.mraw"
        write_cine(root / "c16.cine", frames, packed=False)
        write_cine(root / "c12.cine", frames, packed=True)
        inputs["CINE 16 bit (bottom-up)"] = root / "c16.cine"
        inputs["CINE 12 bit packed (P12L)"] = root / "c12.cine"
        write_pngs(root / "png8", frames, sixteen=False)
        write_pngs(root / "png16", frames, sixteen=True)
        inputs["PNG sequence 8 bit"] = root / "png8"
        inputs["PNG sequence 16 bit"] = root / "png16"
        for name, path in inputs.items():
            probe(path)
            timed_pass(path)  # warm the page cache
            seconds, n = timed_pass(path)
            assert n == len(frames), (name, n)
            rows.append((name, n / seconds))
    video_fps = rows[0][1]
    print(f"{date.today()}, {platform.processor() or platform.machine()}, {args.frames} frames "
          f"of {w}x{h}\n")
    print("| media | frames/s | vs H.264 decode |\n|---|---|---|")
    for name, fps in rows:
        print(f"| {name} | {fps:.0f} | {fps / video_fps:.1f}x |")


if __name__ == "__main__":
    main()
