"""The study builder (issue 20, point 6): the paper's design at small scale, each trial as
short as its simulated outcome allows. The rendered, reconstructed study is
benchmarks/bench_study.py's."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gaptrack.errors import ConfigError
from gaptrack.synth.presets import ANIMAL, ROBOT
from gaptrack.synth.scenes import MARKER_IDS
from gaptrack.synth.study import (
    APPROACH_FRAMES,
    OUTCOME_MARGIN_FRAMES,
    TAILED_GAPS_BL,
    animal_design,
    animal_individuals,
    robot_design,
    study_design,
)
from gaptrack.synth.trial import simulate_motion
from gaptrack.tags.codebook import code_list


def test_seven_animals_differ_as_the_papers_do():
    animals = animal_individuals()
    assert list(animals) == [f"A{k}" for k in range(1, 8)]
    ids = [b.tag_id for b in animals.values()]
    assert len(set(ids)) == 7 and set(ids) <= set(code_list("master").tolist())
    assert not set(ids) & {*MARKER_IDS, ROBOT.body.tag_id}
    lengths = np.array([b.length_m for b in animals.values()])
    assert np.all(np.abs(lengths - 0.046) < 0.008) and np.ptp(lengths) > 0.002
    for body in animals.values():
        scale = body.length_m / ANIMAL.body.length_m
        assert body.template.length_m == body.length_m
        assert body.template.mass_kg == pytest.approx(ANIMAL.body.template.mass_kg * scale ** 3)
        assert body.template.hip_height_m == pytest.approx(0.005 * scale)
        x, y, z = body.tag_offset_m
        # offsets are rounded to the micrometre (a tidy session.toml)
        assert abs(x) <= 0.003 and abs(y) <= 0.002
        assert z == pytest.approx(body.thickness_m / 2 + 0.0005, abs=5e-7)
    assert animal_individuals() == animals  # drawn once, with a fixed seed
    # a smaller study has the same first animals
    assert animal_individuals(2) == {k: animals[k] for k in ("A1", "A2")}


def test_two_animals_two_gaps_each_trial_just_long_enough():
    part = animal_design(2, (0.4, np.inf))
    assert [n for n, _ in part.trials] == ["A1-g0-0", "A1-g1-0", "A2-g0-0", "A2-g1-0"]
    assert part.individual_of == {"A1-g0-0": "A1", "A1-g1-0": "A1", "A2-g0-0": "A2",
                                  "A2-g1-0": "A2"}
    # the gaps are the same in metres for every animal (b = 5 cm), as in the paper
    gaps = {name: spec.gap_length_m for name, spec in part.trials}
    assert gaps["A1-g0-0"] == gaps["A2-g0-0"] == pytest.approx(0.02)
    assert np.isinf(gaps["A1-g1-0"]) and np.isinf(gaps["A2-g1-0"])
    outcomes = {}
    for name, spec in part.trials:
        preset = replace(ANIMAL, body=part.individuals[part.individual_of[name]])
        assert round(spec.encounter_fraction * spec.n_frames) == APPROACH_FRAMES
        outcomes[name] = simulate_motion(spec, preset).outcome
        # the outcome shows exactly OUTCOME_MARGIN_FRAMES before the end, not a frame sooner
        n = spec.n_frames - OUTCOME_MARGIN_FRAMES
        for frames, shown in ((n, True), (n - 1, False)):
            short = replace(spec, n_frames=frames, encounter_fraction=APPROACH_FRAMES / frames)
            assert (simulate_motion(short, preset).outcome != "undecided") is shown, name
    assert outcomes == {"A1-g0-0": "traversed", "A2-g0-0": "traversed", "A1-g1-0": "fell",
                        "A2-g1-0": "fell"}


def test_robot_cells_and_parts():
    part = robot_design(((2.0, 0.0),), (0.2, 1.0), trials_per_cell=2)
    assert [n for n, _ in part.trials] == ["robot-s0-g0-0", "robot-s0-g0-1", "robot-s0-g1-0",
                                           "robot-s0-g1-1"]
    assert all(spec.speed_m_s == 2.0 and spec.heading == 0 for _, spec in part.trials)
    assert part.individuals == {} and part.body_length_m == ROBOT.body.length_m
    tailed = study_design(["tailed-robot"])[0]
    names = [n for n, _ in tailed.trials]
    assert len(names) == 2 * len(TAILED_GAPS_BL) and names[:2] == ["tail-on-g0-0",
                                                                    "tail-off-g0-0"]
    for name, spec in tailed.trials:  # the tail rests before its lead, then the encounter
        assert spec.tail_actuated == name.startswith("tail-on")
        assert spec.encounter_fraction * spec.n_frames == pytest.approx(110)
    with pytest.raises(ConfigError, match="unknown study part"):
        study_design(["fish"])
