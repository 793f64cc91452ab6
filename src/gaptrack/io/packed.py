"""Bit-packed camera pixels unpacked to uint16, vectorised (no per-pixel Python loop).

Both layouts pack pixels most significant bit first, big-endian across bytes, as Photron
(MRAW) and Vision Research (CINE ``BI_PACKED`` and ``BI_PACKED_12L``) document them:

* 12 bit: two pixels in three bytes, ``AAAAAAAA AAAABBBB BBBBBBBB``;
* 10 bit: four pixels in five bytes, ``AAAAAAAA AABBBBBB BBBBCCCC CCCCCCDD DDDDDDDD``.

Values keep their stored range (0..4095, 0..1023): they are not scaled to 16 bits.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

PACKED_BITS = (10, 12)
"""Bit depths with a packed layout here."""


def packed_size(n_pixels: int, bits: int) -> int:
    """Bytes that ``n_pixels`` pixels take at ``bits`` per pixel (8, 10, 12 or 16)."""
    return n_pixels * bits // 8


# bits -> bytes per group, and per pixel of a group: (byte offset, right shift) of the
# big-endian 16-bit word holding it (its low ``bits`` bits are the pixel after the shift)
_LAYOUT = {12: (3, ((0, 4), (1, 0))), 10: (5, ((0, 6), (1, 4), (2, 2), (3, 0)))}


def unpack(data: NDArray[np.uint8], bits: int) -> NDArray[np.uint16]:
    """Pixels (flat uint16) of packed bytes: 12 bit (3 bytes -> 2 px) or 10 bit (5 -> 4).

    ``data`` must hold whole groups (a multiple of 3 or 5 bytes). Each pixel lies within
    two adjacent bytes, read as one big-endian word through a strided view of the bytes
    (no copy), shifted and masked.
    """
    if bits not in _LAYOUT:
        raise ValueError(f"no packed layout of {bits} bits")
    group, pixels = _LAYOUT[bits]
    data = np.ascontiguousarray(data, dtype=np.uint8)
    n = len(data) // group
    out = np.empty((n, len(pixels)), np.uint16)
    for k, (offset, shift) in enumerate(pixels):
        word = np.ndarray((n,), ">u2", buffer=data, offset=offset, strides=(group,))
        column = out[:, k]
        np.right_shift(word, shift, out=column)
        column &= (1 << bits) - 1
    return out.reshape(-1)
