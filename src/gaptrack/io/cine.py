"""Phantom CINE recordings (Vision Research): ``<camera>.cine``.

A CINE file starts with a ``CINEFILEHEADER`` (44 bytes, little-endian) pointing to a
``BITMAPINFOHEADER``, the camera ``SETUP`` and an array of 64-bit offsets, one per
image. Fields read, by the layout of Vision Research's *Cine File Format* document:

==================  =========================  =============================================
structure           field (byte offset)        used as
==================  =========================  =============================================
CINEFILEHEADER      ``Type`` (0)               ``"CI"``
\\                  ``Compression`` (4)        0 only: grey (1 is JPEG, 2 raw colour)
\\                  ``FirstImageNo`` (16)      signed number of the first image; the
                                               trigger is image 0, so at index
                                               ``-FirstImageNo`` of the file
\\                  ``ImageCount`` (20)        images in the file
\\                  ``OffImageHeader`` (24),   where the other structures are
                    ``OffSetup`` (28),
                    ``OffImageOffsets`` (32)
BITMAPINFOHEADER    ``biWidth``, ``biHeight``  frame size
\\                  ``biBitCount`` (14)        8 or 16 bits per pixel stored (24, 48:
                                               colour, not read)
\\                  ``biCompression`` (16)     0 unpacked, 256 10-bit packed (``P10``),
                                               1024 12-bit packed (``P12L``)
SETUP               ``Mark`` (140)             ``"ST"``: the fields below exist
\\                  ``FrameRate`` (768)        ``fps`` (older files: ``FrameRate16``, 0)
\\                  ``RealBPP`` (896)          bits in use (e.g. 12 in 16-bit pixels)
==================  =========================  =============================================

Each image offset points to an annotation block: its size (``AnnotationSize``, 4 bytes,
counting itself and the ``ImageSize`` field that ends it), then the pixels. Unpacked
images are stored bottom-up, like a Windows bitmap with a positive ``biHeight``; packed
images top-down, as Vision Research's own reader (``cinereader``) reads them. Frames are
handed over top-down. Packed 10-bit values are handed over as stored (0..1023): they
are the camera's companded codes, not linearised through Phantom's 10-to-12-bit table.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gaptrack.errors import InputError
from gaptrack.io.packed import packed_size, unpack

SUFFIXES = frozenset({".cine"})
_FILE_HEADER = struct.Struct("<2sHHHiIiIIII8s")  # CINEFILEHEADER, 44 bytes
_BITMAP_HEADER = struct.Struct("<IiiHHIIiiII")  # BITMAPINFOHEADER, 40 bytes
_PACKED = {256: 10, 1024: 12}  # biCompression -> packed bits
_SETUP_MARK, _SETUP_LENGTH, _FRAME_RATE, _REAL_BPP = 140, 142, 768, 896


@dataclass(frozen=True)
class CineHeader:
    """What a CINE file's headers say.

    ``bits`` are the stored bits per pixel (8, 16, or 10 and 12 packed), ``bit_depth``
    the bits the values use (``RealBPP``); ``offsets`` the file position of each image.
    """

    path: Path
    width: int
    height: int
    n_frames: int
    fps: float
    bits: int
    bit_depth: int
    first_image: int
    bottom_up: bool
    offsets: NDArray[np.int64]

    @property
    def trigger_frame(self) -> int:
        """Index in the file of image number 0, the trigger (may lie outside the file)."""
        return -self.first_image


def is_cine(path: str | Path) -> bool:
    return Path(path).suffix.lower() in SUFFIXES


def read_header(path: str | Path) -> CineHeader:
    """The headers of a CINE file, checked.

    Raises
    ------
    InputError
        Naming the file and the field: not a CINE file, colour or JPEG images, an
        unsupported bit layout, or offsets outside the file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", path=path)
    try:
        with path.open("rb") as f:
            size = path.stat().st_size
            head = _read(f, 0, _FILE_HEADER.size, path, "CINEFILEHEADER")
            (kind, _, compression, _, _, _, first, count, off_bitmap, off_setup,
             off_offsets, _) = _FILE_HEADER.unpack(head)
            if kind != b"CI":
                raise InputError("not a Phantom CINE file (no 'CI' at its start)", path=path)
            if compression != 0:
                what = {1: "JPEG-compressed", 2: "raw colour (Bayer)"}.get(compression,
                                                                         "unknown")
                raise InputError(f"Compression is {compression} ({what} images): only grey "
                                 "CINE files are read", path=path,
                                 hint="save the cine in PCC as uncompressed grey")
            bitmap = _BITMAP_HEADER.unpack(_read(f, off_bitmap, _BITMAP_HEADER.size, path,
                                                 "BITMAPINFOHEADER"))
            _, width, height, _, bit_count, bi_compression = bitmap[:6]
            setup = _read(f, off_setup, _REAL_BPP + 4, path, "SETUP", short_ok=True)
            offsets = np.frombuffer(_read(f, off_offsets, 8 * count, path, "image offsets"),
                                    "<i8").astype(np.int64)
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror or err}", path=path) from err
    if count < 1 or width < 1 or height == 0:
        raise InputError(f"ImageCount {count}, {width}x{abs(height)} images: the file "
                         "holds no recording", path=path)
    if bi_compression in _PACKED:
        bits = _PACKED[bi_compression]
        if (width * abs(height)) % (4 if bits == 10 else 2):
            raise InputError(f"biCompression {bi_compression} ({bits}-bit packed) images of "
                             f"{width}x{abs(height)} pixels do not fill whole bytes",
                             path=path)
    elif bi_compression == 0 and bit_count in (8, 16):
        bits = bit_count
    else:
        raise InputError(f"biBitCount {bit_count} with biCompression {bi_compression} is "
                         "not read (colour, or an unknown packing)", path=path,
                         hint="grey 8- or 16-bit, P10 or P12L CINE files are read")
    fps, real_bpp = _setup_rate_and_bits(setup)
    bit_depth = bits if bits != 16 or not 8 < real_bpp < 16 else real_bpp
    if (offsets <= 0).any() or (offsets >= size).any():
        k = int(np.flatnonzero((offsets <= 0) | (offsets >= size))[0])
        raise InputError(f"image {k}'s offset {offsets[k]} lies outside the file "
                         f"({size} bytes): truncated or corrupt", path=path)
    # a positive biHeight is a bottom-up bitmap; packed images are stored top-down
    bottom_up = height > 0 and bi_compression == 0
    return CineHeader(path, width, abs(height), count, fps, bits, bit_depth, first,
                      bottom_up, offsets)


def _read(f, offset: int, size: int, path: Path, what: str, *, short_ok: bool = False
          ) -> bytes:
    f.seek(offset)
    data = f.read(size)
    if len(data) < size and not (short_ok and len(data) > _SETUP_LENGTH + 2):
        raise InputError(f"the file ends inside its {what} (at byte {offset})", path=path)
    return data


def _setup_rate_and_bits(setup: bytes) -> tuple[float, int]:
    """``FrameRate`` and ``RealBPP`` of a SETUP (NaN and 0 where it is too old to hold
    them; the rate then from ``FrameRate16``)."""
    mark, length = struct.unpack_from("<2sH", setup, _SETUP_MARK)
    if mark == b"ST" and length >= _REAL_BPP + 4 and len(setup) >= _REAL_BPP + 4:
        rate, = struct.unpack_from("<I", setup, _FRAME_RATE)
        real_bpp, = struct.unpack_from("<I", setup, _REAL_BPP)
    else:
        rate, = struct.unpack_from("<H", setup, 0)
        real_bpp = 0
    return (float(rate) if rate else float("nan")), int(real_bpp)


def frames(header: CineHeader, start: int = 0,
           stop: int | None = None) -> Iterator[tuple[int, NDArray]]:
    """``(index, frame)`` for ``start <= index < stop``, top-down: uint8 (8 bit) or uint16
    values as stored (10, 12, 16 bit), read one image at a time.

    Raises
    ------
    InputError
        For an image whose annotation or pixels do not fit the file.
    """
    stop = header.n_frames if stop is None else min(stop, header.n_frames)
    n_pixels = header.width * header.height
    need = packed_size(n_pixels, header.bits)
    try:
        with header.path.open("rb") as f:
            for index in range(max(start, 0), stop):
                offset = int(header.offsets[index])
                f.seek(offset)
                annotation = f.read(4)
                size = struct.unpack("<I", annotation)[0] if len(annotation) == 4 else 0
                if size < 8:
                    raise InputError(f"image {index} has no annotation block at byte "
                                     f"{offset}: truncated or corrupt", path=header.path)
                f.seek(offset + size - 4)
                image_size = struct.unpack("<I", f.read(4).ljust(4, b"\0"))[0]
                data = np.fromfile(f, np.uint8, count=max(image_size, need))
                if image_size < need or data.size < need:
                    raise InputError(f"image {index} holds {min(image_size, data.size)} "
                                     f"bytes, {need} needed for {header.width}x"
                                     f"{header.height} at {header.bits} bits",
                                     path=header.path)
                yield index, _pixels(header, data)
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror or err}", path=header.path) from err


def _pixels(header: CineHeader, data: NDArray[np.uint8]) -> NDArray:
    shape = (header.height, header.width)
    if header.bits in _PACKED.values():
        return unpack(data[:packed_size(shape[0] * shape[1], header.bits)],
                      header.bits).reshape(shape)
    # unpacked rows may be padded: each takes an equal share of the image's bytes
    stride = len(data) // shape[0]
    row_bytes = shape[1] * header.bits // 8
    rows = data[:stride * shape[0]].reshape(shape[0], stride)[:, :row_bytes]
    image = rows.view("<u2") if header.bits == 16 else rows
    if header.bottom_up:
        image = image[::-1]
    return np.ascontiguousarray(image, dtype=np.uint16 if header.bits == 16 else np.uint8)
