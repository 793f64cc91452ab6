"""Single image files through OpenCV: grey, colour, 8 or 16 bit, read exactly as stored."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from gaptrack.errors import InputError

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp"}


def is_image(path: str | Path) -> bool:
    """The path names an image file (by its suffix), not a video or a frame folder."""
    return Path(path).suffix.lower() in IMAGE_SUFFIXES


def read_image(path: str | Path) -> NDArray:
    """Read one image unchanged (grey, colour, 8 or 16 bit); InputError if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", path=path)
    data = np.fromfile(path, dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise InputError("not a readable image", path=path,
                         hint="use PNG, TIFF, JPEG or another format OpenCV reads")
    return image


def to_grey(image: NDArray, path: str | Path | None = None) -> NDArray:
    """One-channel view of a grey, BGR or BGRA frame (dtype kept)."""
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise InputError(f"unsupported frame shape {image.shape}", path=path)
