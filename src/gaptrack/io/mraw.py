"""Photron MRAW recordings: ``<camera>.mraw`` with its ``.cihx`` (or older ``.cih``) header.

An MRAW file is the camera's frames back to back with no header of its own: each frame
``width x height`` pixels, rows top-down, at the header's ``Color Bit`` bits per pixel
(8: one byte each; 16: little-endian uint16; 10 and 12: bit-packed, most significant bit
first, :mod:`gaptrack.io.packed`). The camera information header beside it gives what
the frames cannot:

=============================  ============================  ==============================
``.cihx`` element              ``.cih`` key                  used as
=============================  ============================  ==============================
``recordRate``                 ``Record Rate(fps)``          ``fps``
``totalFrame``                 ``Total Frame``               frames in the file
``resolution/width, height``   ``Image Width, Image Height`` frame size
``colorInfo/type``             ``Color Type``                ``Mono`` only
``colorInfo/bit``              ``Color Bit``                 stored bits: 8, 10, 12 or 16
``effectiveBit/depth, side``   ``EffectiveBit Depth, Side``  16-bit files: bits in use
``fileFormat``                 ``File Format``               ``MRaw``
``startFrame``                 ``Start Frame``               number of the first frame
``correctTriggerFrame``        ``Correct Trigger Frame``     number of the trigger frame (0)
=============================  ============================  ==============================

Frame numbers count from the trigger, so the trigger is frame index ``correctTriggerFrame -
startFrame`` of the file (``startFrame = -1000``: the trigger is the 1001st frame). A
``.cihx`` file is XML, in files from PFV after a binary preamble: the XML is read from
its ``<cih>`` element. Frames are read one at a time by seeking; a 12-bit frame is
unpacked on its own, never the whole file.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gaptrack.errors import InputError
from gaptrack.io.packed import PACKED_BITS, packed_size, unpack

SUFFIXES = frozenset({".mraw", ".cihx", ".cih"})
"""File endings of an MRAW recording (the frames or either header)."""

# field -> (.cihx element path below <cih>, .cih key)
_FIELDS = {
    "fps": (".//recordRate", "Record Rate(fps)"),
    "n_frames": (".//totalFrame", "Total Frame"),
    "width": (".//resolution/width", "Image Width"),
    "height": (".//resolution/height", "Image Height"),
    "type": (".//colorInfo/type", "Color Type"),
    "bits": (".//colorInfo/bit", "Color Bit"),
    "depth": (".//effectiveBit/depth", "EffectiveBit Depth"),
    "side": (".//effectiveBit/side", "EffectiveBit Side"),
    "format": (".//fileFormat", "File Format"),
    "start": (".//startFrame", "Start Frame"),
    "trigger": (".//correctTriggerFrame", "Correct Trigger Frame"),
}


@dataclass(frozen=True)
class MrawHeader:
    """What an MRAW recording's header says, checked against the frame file.

    ``bit_depth`` is the bits the values use (8, 10, 12, or a 16-bit file's effective
    depth when its bits sit on the lower side); ``trigger_frame`` is the trigger's frame
    index in the file (None when the header has no ``startFrame``).
    """

    path: Path
    header: Path
    width: int
    height: int
    n_frames: int
    fps: float
    bits: int
    bit_depth: int
    trigger_frame: int | None

    @property
    def frame_bytes(self) -> int:
        return packed_size(self.width * self.height, self.bits)


def is_mraw(path: str | Path) -> bool:
    return Path(path).suffix.lower() in SUFFIXES


def _sibling(path: Path, suffixes: tuple[str, ...]) -> Path | None:
    for suffix in suffixes:
        for candidate in (path.with_suffix(suffix), path.with_suffix(suffix.upper())):
            if candidate.is_file():
                return candidate
    return None


def read_header(path: str | Path) -> MrawHeader:
    """The header of the recording ``path`` names (its ``.mraw``, ``.cihx`` or ``.cih``).

    Raises
    ------
    InputError
        Naming the file: no frame file or header, a malformed header or field, an
        unsupported colour or bit depth, or a frame file whose size disagrees with it.
    """
    path = Path(path)
    if path.suffix.lower() == ".mraw":
        mraw, header = path, _sibling(path, (".cihx", ".cih"))
        if not mraw.is_file():
            raise InputError("no such file", path=mraw)
        if header is None:
            raise InputError("no camera information header beside the MRAW file", path=mraw,
                             hint=f"put {path.stem}.cihx (or .cih) from Photron PFV next to it")
    else:
        mraw, header = _sibling(path, (".mraw",)), path
        if not header.is_file():
            raise InputError("no such file", path=header)
        if mraw is None:
            raise InputError("no MRAW file beside the header", path=header,
                             hint=f"put {path.stem}.mraw next to it")
    xml = header.suffix.lower() == ".cihx"
    return _Fields(header, _read_cihx(header) if xml else _read_cih(header), xml).checked(mraw)


def _read_cihx(header: Path) -> dict[str, str]:
    """Field -> text of a ``.cihx`` file (XML, maybe after a binary preamble)."""
    data = _read_bytes(header)
    start, end = data.find(b"<cih"), data.rfind(b"</cih>")
    if start < 0 or end < start:
        raise InputError("no <cih> element: not a Photron .cihx header", path=header)
    try:
        root = ET.fromstring(data[start:end + len(b"</cih>")])
    except ET.ParseError as err:
        raise InputError(f"malformed XML in the .cihx header ({err})", path=header) from err
    found = {}
    for field, (element, _) in _FIELDS.items():
        node = root.find(element)
        if node is not None and node.text is not None and node.text.strip():
            found[field] = node.text.strip()
    return found


def _read_cih(header: Path) -> dict[str, str]:
    """Field -> text of a ``.cih`` text header (``Key : Value`` lines)."""
    values = {}
    for line in _read_bytes(header).decode("utf-8", errors="replace").splitlines():
        key, sep, value = line.partition(" : ")
        if sep:
            values[key.strip()] = value.strip()
    return {field: values[key] for field, (_, key) in _FIELDS.items() if values.get(key)}


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror or err}", path=path) from err


_GROUP = {10: 4, 12: 2}
"""Pixels per packed group of bytes."""


@dataclass(frozen=True)
class _Fields:
    """A header's field texts, with their names in that header for messages."""

    header: Path
    texts: dict[str, str]
    xml: bool

    def name(self, field: str) -> str:
        element, key = _FIELDS[field]
        return element[3:] if self.xml else key

    def text(self, field: str, default: str) -> str:
        return self.texts.get(field, default)

    def number(self, field: str, kind: type, default: int | None = None) -> int | float:
        if field not in self.texts:
            if default is not None:
                return default
            raise InputError(f"the header has no {self.name(field)}", path=self.header,
                             hint="use the header PFV saved with the recording")
        try:
            return kind(self.texts[field])
        except ValueError:
            raise InputError(f"{self.name(field)} is {self.texts[field]!r}, not "
                             f"{'an integer' if kind is int else 'a number'}",
                             path=self.header) from None

    def checked(self, mraw: Path) -> MrawHeader:
        header = self.header
        kind = self.text("type", "Mono")
        if kind.lower() != "mono":
            raise InputError(f"colour MRAW ({self.name('type')} {kind!r}) is not supported",
                             path=header, hint="record in monochrome, or save the recording "
                             "as an image sequence")
        file_format = self.text("format", "MRaw")
        if file_format.lower() != "mraw":
            raise InputError(f"{self.name('format')} is {file_format!r}: the frames are not "
                             "an MRAW file", path=header,
                             hint="give the folder of image files as the camera's frames")
        fps, n = self.number("fps", float), self.number("n_frames", int)
        width, height = self.number("width", int), self.number("height", int)
        bits = self.number("bits", int)
        if not fps > 0 or n < 1 or width < 1 or height < 1:
            raise InputError(f"{n} frames of {width}x{height} at {fps:g} frames/s: the header "
                             "describes no recording", path=header)
        if bits not in (8, 16, *PACKED_BITS):
            raise InputError(f"{self.name('bits')} is {bits}: MRAW files of 8, 10, 12 or 16 "
                             "bits are read", path=header)
        if (width * height) % _GROUP.get(bits, 1):
            raise InputError(f"{width}x{height} frames of {bits} bits do not fill whole "
                             "bytes", path=header)
        bit_depth = bits
        if bits == 16:
            depth = self.number("depth", int, 16)
            lower = self.text("side", "Lower").lower() == "lower"
            bit_depth = depth if lower and 8 < depth < 16 else 16
        trigger = None
        if "start" in self.texts:
            trigger = self.number("trigger", int, 0) - self.number("start", int)
        result = MrawHeader(mraw, header, width, height, n, fps, bits, bit_depth, trigger)
        size = mraw.stat().st_size
        if size != n * result.frame_bytes:
            raise InputError(f"the file holds {size} bytes, {size / result.frame_bytes:g} "
                             f"frames of {width}x{height} at {bits} bits, but its header "
                             f"says {n} frames", path=mraw,
                             hint="the file is truncated, or the header is another recording's")
        return result


def frames(header: MrawHeader, start: int = 0,
           stop: int | None = None) -> Iterator[tuple[int, NDArray]]:
    """``(index, frame)`` for ``start <= index < stop``: uint8 (8 bit) or uint16 values as
    stored (10, 12, 16 bit), read one frame at a time."""
    stop = header.n_frames if stop is None else min(stop, header.n_frames)
    start = max(start, 0)
    shape, size = (header.height, header.width), header.frame_bytes
    dtype = np.dtype("<u2") if header.bits == 16 else np.dtype(np.uint8)
    count = size // dtype.itemsize
    try:
        with header.path.open("rb") as f:
            f.seek(start * size)
            for index in range(start, stop):
                raw = np.fromfile(f, dtype=dtype, count=count)
                if raw.size < count:
                    raise InputError(f"the file ends inside frame {index}", path=header.path)
                if header.bits in PACKED_BITS:
                    raw = unpack(raw, header.bits)
                yield index, raw.astype(np.uint16 if header.bits > 8 else np.uint8,
                                        copy=False).reshape(shape)
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror or err}", path=header.path) from err
