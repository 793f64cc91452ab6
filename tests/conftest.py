"""Shared test fixtures: where the optional real third-party data lives."""

from __future__ import annotations

from pathlib import Path

import pytest

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "real"


@pytest.fixture
def real_data() -> Path:
    """Folder of real third-party fixtures; skips the test when it is absent."""
    if not REAL.is_dir():
        pytest.skip(f"real fixtures not found at {REAL}")
    return REAL
