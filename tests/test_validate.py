"""The paper's accuracy check, run in the studio with gaptrack's own calibration."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from gaptrack.cli import app
from gaptrack.reconstruct.validate import studio_inputs, validate_object


@pytest.fixture(scope="module")
def inputs():
    return studio_inputs("animal", placements=2, noise_sigma=2.0, seed=3)


def test_beats_the_paper_by_more_than_two(inputs):
    """Paper: s.d. 1.2 mm and 1.1 deg; issue 5 asks for <= 0.6 mm and <= 0.5 deg."""
    result = validate_object(*inputs)
    assert len(result.errors) == 18 and not result.missing
    assert result.sd_position_mm <= 0.6
    assert result.sd_angle_deg <= 0.5
    assert (result.errors.n_cameras >= 2).all()


def test_a_misplaced_design_shows_up_as_its_error(inputs):
    """Shift one tag's designed position by 3 mm: the alignment cannot hide it."""
    obj, images, cameras = inputs
    tags = list(obj.tags)
    tags[4] = dataclasses.replace(tags[4], centre=tags[4].centre + np.array([0.003, 0.0, 0.0]))
    result = validate_object(dataclasses.replace(obj, tags=tuple(tags)), images, cameras)
    moved = result.errors[result.errors.tag_id == tags[4].tag_id]
    # the rigid alignment absorbs 1/9 of the shift (tag 4 is the grid's centre)
    assert moved.dx_mm.to_numpy() == pytest.approx(-3.0 * (1 - 1 / 9), abs=0.1)
    others = result.errors[result.errors.tag_id != tags[4].tag_id]
    assert others.dx_mm.abs().max() < 0.5


def test_cli_simulate_json():
    result = CliRunner().invoke(app, ["validate", "--simulate", "--placements", "1", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["n_tags"] == 9 and summary["sd_position_mm"] < 0.6
