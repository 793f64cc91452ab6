"""Writers of high-speed camera formats for the tests, in each format's documented layout.

They share no code with the readers (:mod:`gaptrack.io.mraw`, :mod:`gaptrack.io.cine`):
pixels are bit-packed here through an explicit bit string (``numpy.packbits``), the
readers unpack with shifts and masks.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np


def pack_bits(values: np.ndarray, bits: int) -> bytes:
    """Pixels as a big-endian bit string, ``bits`` each, most significant bit first."""
    v = np.asarray(values, dtype=np.uint32).ravel()
    assert v.max(initial=0) < (1 << bits)
    string = (v[:, None] >> np.arange(bits - 1, -1, -1)) & 1
    return np.packbits(string.astype(np.uint8).ravel()).tobytes()


def frame_bytes(frame: np.ndarray, bits: int) -> bytes:
    if bits == 8:
        return frame.astype(np.uint8).tobytes()
    if bits == 16:
        return frame.astype("<u2").tobytes()
    return pack_bits(frame, bits)


CIHX_PREAMBLE = bytes(range(256))[:64] + b"\x00\xff binary preamble \x00"


def write_mraw(path: Path, frames: list[np.ndarray], *, bits: int, fps: float,
               start_frame: int | None = 0, trigger_frame: int | None = 0,
               header: str = "cihx", preamble: bool = True,
               effective: tuple[int, str] | None = None, colour: str = "Mono",
               file_format: str = "MRaw") -> Path:
    """``path`` (.mraw) and its header (``.cihx`` XML, or ``.cih`` text)."""
    path.write_bytes(b"".join(frame_bytes(f, bits) for f in frames))
    h, w = frames[0].shape
    depth, side = effective or (bits, "Lower")
    if header == "cihx":
        frame_info = f"<totalFrame>{len(frames)}</totalFrame><recordedFrame>{len(frames)}" \
                     "</recordedFrame>"
        if start_frame is not None:
            frame_info += f"<startFrame>{start_frame}</startFrame>"
        if trigger_frame is not None:
            frame_info += f"<correctTriggerFrame>{trigger_frame}</correctTriggerFrame>"
        xml = (f'<?xml version="1.0" encoding="UTF-8" standalone="yes"?>\n<cih>'
               f"<fileInfo><date>2026/12/21</date></fileInfo>"
               f"<recordInfo><recordRate>{fps:g}</recordRate><shutterSpeed>0.0005"
               f"</shutterSpeed></recordInfo><frameInfo>{frame_info}</frameInfo>"
               f"<imageDataInfo><resolution><width>{w}</width><height>{h}</height>"
               f"</resolution><colorInfo><type>{colour}</type><bit>{bits}</bit></colorInfo>"
               f"<effectiveBit><depth>{depth}</depth><side>{side}</side></effectiveBit>"
               f"</imageDataInfo><imageFileInfo><fileFormat>{file_format}</fileFormat>"
               "</imageFileInfo></cih>\n")
        path.with_suffix(".cihx").write_bytes((CIHX_PREAMBLE if preamble else b"")
                                              + xml.encode())
    else:
        lines = ["#Camera Information Header", f"Record Rate(fps) : {fps:g}",
                 f"Total Frame : {len(frames)}", f"Image Width : {w}", f"Image Height : {h}",
                 f"Color Type : {colour}", f"Color Bit : {bits}",
                 f"EffectiveBit Depth : {depth}", f"EffectiveBit Side : {side}",
                 f"File Format : {file_format}"]
        if start_frame is not None:
            lines.append(f"Start Frame : {start_frame}")
        if trigger_frame is not None:
            lines.append(f"Correct Trigger Frame : {trigger_frame}")
        path.with_suffix(".cih").write_text("\n".join(lines) + "\nEND\n")
    return path


_SETUP_LENGTH = 0x163C


def write_cine(path: Path, frames: list[np.ndarray], *, layout: str, fps: int,
               first_image: int, real_bpp: int, compression: int = 0,
               annotation: bytes = b"note") -> Path:
    """A grey CINE file. ``layout``: ``8``, ``16`` (bottom-up rows), ``p10`` or ``p12``
    (packed, top-down). Images carry an annotation block of ``annotation`` bytes."""
    h, w = frames[0].shape
    bit_count, bi_compression, bits = {"8": (8, 0, 8), "16": (16, 0, 16),
                                       "p10": (16, 256, 10), "p12": (16, 1024, 12)}[layout]
    if bi_compression == 0:
        pixels = [frame_bytes(f[::-1], bits) for f in frames]  # bottom-up
    else:
        pixels = [frame_bytes(f, bits) for f in frames]
    off_bitmap = 44
    off_setup = off_bitmap + 40
    off_offsets = off_setup + _SETUP_LENGTH
    first_image_at = off_offsets + 8 * len(frames)
    setup = bytearray(_SETUP_LENGTH)
    struct.pack_into("<H", setup, 0, min(fps, 65535))  # FrameRate16
    setup[140:142] = b"ST"
    struct.pack_into("<H", setup, 142, _SETUP_LENGTH)
    struct.pack_into("<I", setup, 768, fps)
    struct.pack_into("<I", setup, 896, real_bpp)
    blocks, offsets, at = [], [], first_image_at
    for data in pixels:
        block = struct.pack("<I", 8 + len(annotation)) + annotation + struct.pack(
            "<I", len(data)) + data
        offsets.append(at)
        blocks.append(block)
        at += len(block)
    header = struct.pack("<2sHHHiIiIIII8s", b"CI", 44, compression, 1, first_image,
                         len(frames), first_image, len(frames), off_bitmap, off_setup,
                         off_offsets, bytes(8))
    bitmap = struct.pack("<IiiHHIIiiII", 40, w, h, 1, bit_count, bi_compression,
                         len(pixels[0]), 0, 0, 0, 0)
    path.write_bytes(header + bitmap + bytes(setup) + struct.pack(f"<{len(frames)}q", *offsets)
                     + b"".join(blocks))
    return path
