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


def unpack(data: NDArray[np.uint8], bits: int) -> NDArray[np.uint16]:
    """Pixels (flat uint16) of packed bytes: 12 bit (3 bytes -> 2 px) or 10 bit (5 -> 4).

    ``data`` must hold whole groups (a multiple of 3 or 5 bytes).
    """
    if bits == 12:
        b = data.reshape(-1, 3).astype(np.uint16)
        out = np.empty((len(b), 2), np.uint16)
        out[:, 0] = (b[:, 0] << 4) | (b[:, 1] >> 4)
        out[:, 1] = ((b[:, 1] & 0x0F) << 8) | b[:, 2]
        return out.reshape(-1)
    if bits == 10:
        b = data.reshape(-1, 5).astype(np.uint16)
        out = np.empty((len(b), 4), np.uint16)
        out[:, 0] = (b[:, 0] << 2) | (b[:, 1] >> 6)
        out[:, 1] = ((b[:, 1] & 0x3F) << 4) | (b[:, 2] >> 4)
        out[:, 2] = ((b[:, 2] & 0x0F) << 6) | (b[:, 3] >> 2)
        out[:, 3] = ((b[:, 3] & 0x03) << 8) | b[:, 4]
        return out.reshape(-1)
    raise ValueError(f"no packed layout of {bits} bits")
