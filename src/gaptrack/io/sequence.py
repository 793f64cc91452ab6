"""Numbered image sequences: a folder ``<camera>/`` of frames, one image file each.

High-speed camera software (Photron PFV, Phantom PCC, ...) saves a recording as numbered
TIFF, PNG, BMP or JPEG files, e.g. ``dorsal1_000001.tif``. A frame's number is the last
run of digits in its file name; frames are ordered by that number (natural order, so
``f9`` comes before ``f10``) and the frame index is the number minus the first number.
A number missing between the first and the last is a dropped frame, as a jump in a
video's timestamps is: the frames after it keep their true index.

A folder holds one series: the same name around the number and the same suffix. Other
files (a ``.cih`` header, notes) are ignored; image files of a second series, or with no
number, are an error rather than a guess. Frames are read one at a time as stored (8 or
16 bit; colour converted to grey); the frame rate is not in the files, it is the
config's ``session.fps``.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from gaptrack.errors import InputError, OutputError
from gaptrack.io.atomic import atomic_folder
from gaptrack.io.images import IMAGE_SUFFIXES, read_image, to_grey

_NUMBERED = re.compile(r"^(?P<head>.*?)(?P<number>\d+)(?P<tail>\D*)$")


@dataclass(frozen=True)
class ImageSequence:
    """The frames of one numbered series in a folder.

    Attributes
    ----------
    folder : the folder.
    files : frame files in frame order.
    indices : frame index of each file (its number minus the first number).
    pattern : the series' name pattern, e.g. ``dorsal1_#.png`` (for messages).
    """

    folder: Path
    files: tuple[Path, ...]
    indices: NDArray[np.int64]
    pattern: str

    @property
    def n_frames(self) -> int:
        """Frame indices from the first file to the last, dropped ones included."""
        return int(self.indices[-1]) + 1

    @property
    def dropped(self) -> NDArray[np.int64]:
        return np.setdiff1d(np.arange(self.n_frames), self.indices)


def scan(folder: str | Path) -> ImageSequence:
    """The numbered series of image files in ``folder``.

    Raises
    ------
    InputError
        If the folder cannot be listed, holds no image files, image files of more than
        one series or without a number, or two files with the same number.
    """
    folder = Path(folder)
    try:
        names = sorted(p.name for p in folder.iterdir()
                       if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")
                       and p.is_file())
    except OSError as err:
        raise InputError(f"cannot list the frame folder: {err.strerror or err}",
                         path=folder) from err
    if not names:
        raise InputError("no image files in the frame folder", path=folder,
                         hint="put the camera's numbered frames there (png, tif, bmp, jpg)")
    series: dict[tuple[str, str, str], list[tuple[int, str]]] = {}
    for name in names:
        stem, suffix = name[:-len(Path(name).suffix)], Path(name).suffix.lower()
        match = _NUMBERED.match(stem)
        if match is None:
            raise InputError(f"image {name!r} has no frame number in its name", path=folder,
                             hint="keep only the numbered frames of one camera in the folder")
        key = (match["head"], match["tail"], suffix)
        series.setdefault(key, []).append((int(match["number"]), name))
    if len(series) > 1:
        listed = "; ".join(f"{_pattern(k)} ({len(v)} files)" for k, v in series.items())
        raise InputError(f"the frame folder mixes {len(series)} numbered series: {listed}",
                         path=folder, hint="keep one camera's frames, of one name and "
                         "suffix, per folder")
    key, frames = next(iter(series.items()))
    frames.sort()
    numbers = np.array([n for n, _ in frames], dtype=np.int64)
    same = np.flatnonzero(np.diff(numbers) == 0)
    if len(same):
        k = int(same[0])
        raise InputError(f"frames {frames[k][1]!r} and {frames[k + 1][1]!r} have the same "
                         f"number {numbers[k]}", path=folder,
                         hint="remove one of them")
    return ImageSequence(folder, tuple(folder / name for _, name in frames), numbers - numbers[0],
                    _pattern(key))


def _pattern(key: tuple[str, str, str]) -> str:
    head, tail, suffix = key
    return f"{head}#{tail}{suffix}"


def first_frame(seq: ImageSequence) -> NDArray:
    """The first frame, grey, as stored."""
    return to_grey(read_image(seq.files[0]), seq.files[0])


def frames(seq: ImageSequence, start: int = 0,
           stop: int | None = None) -> Iterator[tuple[int, NDArray]]:
    """``(index, grey frame)`` of the files with ``start <= index < stop``, in order.

    Raises
    ------
    InputError
        For an unreadable frame, or one whose size or bit depth differs from the first's.
    """
    lo = int(np.searchsorted(seq.indices, start))
    hi = len(seq.indices) if stop is None else int(np.searchsorted(seq.indices, stop))
    reference = first_frame(seq) if 0 < lo < hi else None
    for k in range(lo, hi):
        path = seq.files[k]
        frame = to_grey(read_image(path), path)
        if reference is None:
            reference = frame
        elif frame.shape != reference.shape or frame.dtype != reference.dtype:
            raise InputError(f"frame is {_describe(frame)} but the sequence's first frame "
                             f"{seq.files[0].name} is {_describe(reference)}", path=path,
                             hint="every frame of a camera needs the same size and bit depth")
        yield int(seq.indices[k]), frame


def _describe(frame: NDArray) -> str:
    return f"{frame.shape[1]}x{frame.shape[0]} {8 * frame.dtype.itemsize}-bit"


class SequenceWriter:
    """Write grey frames (uint8, or uint16 holding e.g. 12-bit values) as a folder of
    numbered lossless PNG files, ``<prefix><index:06d>.png``, atomically.

    Use as a context manager: the folder appears under its final name only after a clean
    close (an existing one is replaced only with ``force``). ``write(frame, index)``
    numbers a frame with its index; skipping indices leaves gaps in the numbers, as a
    camera that dropped frames does.
    """

    def __init__(self, folder: str | Path, prefix: str, *, force: bool = True):
        self.folder, self.prefix, self.force = Path(folder), prefix, force
        self._ctx = None
        self._tmp: Path | None = None
        self._next = 0

    def __enter__(self) -> SequenceWriter:
        self._ctx = atomic_folder(self.folder, force=self.force)
        self._tmp = self._ctx.__enter__()
        return self

    def write(self, frame: NDArray, index: int | None = None) -> None:
        """Write ``frame`` as frame ``index`` (default: the one after the last)."""
        index = self._next if index is None else index
        if index < self._next:
            raise OutputError(f"frame index {index} does not follow the last one "
                              f"({self._next - 1})", path=self.folder)
        if frame.ndim != 2 or frame.dtype not in (np.uint8, np.uint16):
            raise OutputError("frames must be grey uint8 or uint16", path=self.folder)
        path = self._tmp / f"{self.prefix}{index:06d}.png"
        if not cv2.imwrite(str(path), frame):
            raise OutputError("OpenCV could not write the frame", path=path)
        self._next = index + 1

    def __exit__(self, exc_type, exc, tb) -> bool:
        return bool(self._ctx.__exit__(exc_type, exc, tb))
