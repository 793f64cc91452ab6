"""Tests of the whole-tag model fit (gaptrack.tags.tagfit)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gaptrack.tags.tagfit import fit_tag
from tests.test_detect import IDS, finish, render, square


@settings(max_examples=15, deadline=None)
@given(side=st.floats(30, 80), angle=st.floats(0.15, np.pi / 2 - 0.15), blur=st.floats(0.5, 1.0),
       seed=st.integers(0, 2**31))
def test_fit_recovers_corners_from_a_cell_off(side, angle, blur, seed):
    """A dim, defocused tag on a uniform surround: from corners up to 0.3 cell off, the
    fit lands within a few hundredths of a pixel of the truth and finds the blur. (The
    model's outermost cells extend outward, so a surround that changes within a cell of
    the tag, such as a white margin on dark ground, biases it: up to 0.1 px at 30 px
    and 1 px of blur.) Rotations keep 0.15 rad from the pixel axes, where the test's
    renderer places an edge only to within 1 / (2 SS) px; a square repeats every 90 deg."""
    rng = np.random.default_rng(seed)
    n = int(2 * side + 40)
    truth = square(rng, side, (n / 2, n / 2), angle, 0.06)
    image = finish(render(int(rng.choice(IDS)), truth, np.full((n, n), 110.0), black=20.0,
                          white=110.0), rng, noise=2.0, blur=blur)
    start = truth + rng.uniform(-0.3, 0.3, (4, 2)) * side / 9
    fit = fit_tag(image, start)
    assert fit is not None and fit.converged
    assert np.sqrt(np.mean(np.sum((fit.corners - truth) ** 2, axis=1))) < 0.08
    assert abs(fit.blur_px - blur) < 0.25
    assert abs(fit.black - 20.0) < 6 and abs(fit.white - 110.0) < 6
    assert fit.residual < 3.0  # the noise sigma is 2: the model explains the rest


def test_fit_needs_the_tag_in_the_image():
    image = np.full((100, 100), 90, np.uint8)
    quad = np.array([[90.0, 90.0], [130.0, 90.0], [130.0, 130.0], [90.0, 130.0]])
    assert fit_tag(image, quad) is None


def test_fit_refuses_a_region_without_a_ring():
    """Uniform grey has no white ring brighter than a black one."""
    image = np.random.default_rng(0).normal(90, 2, (120, 120)).clip(0, 255).astype(np.uint8)
    quad = np.array([[30.0, 30.0], [90.0, 30.0], [90.0, 90.0], [30.0, 90.0]])
    fit = fit_tag(image, quad)
    assert fit is None or fit.white - fit.black < 10
