"""A tag fixed on something (a calibration object, a body): ID, size and pose."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gaptrack.tags.codebook import TAG_CORNERS


@dataclass(frozen=True)
class TagPlacement:
    """A tag fixed on an object or body: ``X = R @ X_tag + centre`` (m)."""

    tag_id: int
    size_m: float
    R: NDArray[np.float64]
    centre: NDArray[np.float64]

    def corners(self) -> NDArray[np.float64]:
        """Outer corners in the carrier's frame, shape (4, 3), docs/conventions.md order."""
        return self.centre + (self.size_m * TAG_CORNERS) @ self.R.T
