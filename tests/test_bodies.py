"""Bodies per individual (issue 20, point 3): ``[individuals.<name>]`` bodies over the
``[body]`` defaults, each trial's individual from the tags seen, and a studio session of
several individuals reconstructed as accurately as a single-body one."""

from __future__ import annotations

import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from gaptrack.config import load_config
from gaptrack.errors import ConfigError, InputError
from gaptrack.reconstruct.run import detection_options, identify_individual
from gaptrack.session import reconstruct_session
from gaptrack.synth.hazards import Hazards
from gaptrack.synth.presets import ANIMAL
from gaptrack.synth.studio import RenderSettings, simulate_session
from gaptrack.synth.trial import TrialSpec

N_FRAMES = 16
BODY = ANIMAL.body
# the paper's seven animals differ in tag placement and length (4.6 +- 0.2 cm)
INDIVIDUALS = {
    "A1": replace(BODY, tag_id=33, tag_offset_m=(0.006, 0.002, 0.004), length_m=0.046,
                  template=replace(BODY.template, length_m=0.046)),
    "A2": replace(BODY, tag_id=77, tag_offset_m=(-0.005, -0.003, 0.004), length_m=0.048,
                  template=replace(BODY.template, length_m=0.048)),
    "A3": replace(BODY, tag_id=101, tag_offset_m=(0.002, 0.0, 0.004)),
}
RUN_BY = {"t0": "A2", "t1": "A3", "t2": "A1"}
GAPS = {"t0": 0.04, "t1": 0.03, "t2": 0.035}

DEFAULTS = """
[session]
fps = 500.0
cameras = ["a", "b"]
[track]
gap_depth_m = 0.035
[body]
name = "animal"
length_m = 0.05
mass_kg = 0.0025
hip_height_m = 0.005
head_m = [0.025, 0.0, 0.0]
width_m = 0.023
height_m = 0.007
"""


def _specs() -> list[tuple[str, TrialSpec]]:
    return [(name, TrialSpec(gap, 0.6, np.radians(12), n_frames=N_FRAMES,
                             encounter_fraction=0.5)) for name, gap in GAPS.items()]


def _settings() -> RenderSettings:
    return RenderSettings(supersample=1, max_shutter_samples=1, hazards=Hazards.none())


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> dict[str, tuple[Path, Path, list]]:
    """The same trials run by three individuals, and by the preset's one body."""
    root = tmp_path_factory.mktemp("bodies")
    made = {}
    for kind, extra in (("several", {"individuals": INDIVIDUALS, "individual_of": RUN_BY}),
                        ("single", {})):
        studio, out = root / kind / "studio", root / kind / "out"
        simulate_session(ANIMAL, _specs(), studio, jobs=2, settings=_settings(), **extra)
        reports = reconstruct_session(load_config(studio / "session.toml"), out, jobs=2,
                                      recording=False)
        made[kind] = studio, out, reports
    return made


def _com_errors_mm(studio: Path, out: Path, trial: str) -> np.ndarray:
    """Per frame, the distance of the reconstructed CoM from the truth (mm)."""
    cols = ["com_x_m", "com_y_m", "com_z_m"]
    got = pd.read_parquet(out / trial / "body.parquet").set_index("frame")[cols]
    truth = pd.read_parquet(studio / "trials" / trial / "truth" / "body.parquet")
    truth = truth.set_index("frame")[cols]
    return 1e3 * np.linalg.norm((got - truth.reindex(got.index)).to_numpy(), axis=1)


def test_several_individuals_as_accurate_as_one_body(sessions):
    studio, out, reports = sessions["several"]
    config = load_config(studio / "session.toml")
    assert set(config.individuals) == set(INDIVIDUALS)
    assert all(t.individual == "" for t in config.trials)  # nothing says who ran what
    single_studio, single_out, single_reports = sessions["single"]
    # 16 frames: rejected as too short an approach, in both sessions alike (not an error)
    assert [(r.status, r.reason) for r in reports] == [
        (r.status, r.reason) for r in single_reports]
    assert all(r.status != "error" for r in reports)
    single = np.concatenate([_com_errors_mm(single_studio, single_out, t) for t in GAPS])
    limit = single.max()
    trials = pd.read_parquet(out / "trials.parquet").set_index("trial")
    for trial, individual in RUN_BY.items():
        errors = _com_errors_mm(studio, out, trial)
        print(f"{trial} ({individual}): CoM error max {errors.max():.4f} mm, "
              f"mean {errors.mean():.4f} mm; single-body session max {limit:.4f} mm, "
              f"mean {single.mean():.4f} mm")
        assert np.isfinite(errors).all()
        # the accuracy of the single-body session: a tag further from the CoM turns a
        # rotation error into more CoM error (A1's: 6.6 mm off, 50 % margin)
        assert errors.max() <= 1.5 * limit, (trial, errors.max(), limit)
        assert errors.mean() <= 1.5 * single.mean(), (trial, errors.mean(), single.mean())
        row = trials.loc[trial]
        assert row.individual == individual
        # lengths in body lengths use the individual's length
        length = INDIVIDUALS[individual].length_m
        assert row.template_d_bl == pytest.approx(row.template_d_m / length)


def test_identify_individual_rejects_none_and_several(write):
    bodies = load_config(write(_two_individuals())).individuals
    seen = pd.DataFrame({"tag_id": [33, 33, 77]})
    with pytest.raises(InputError, match=r"ambiguous.*A1: 2 detections.*A2: 1 detections"):
        identify_individual(seen, bodies)
    with pytest.raises(InputError, match="no tag of any individual"):
        identify_individual(pd.DataFrame({"tag_id": [5]}), bodies)
    assert identify_individual(pd.DataFrame({"tag_id": [77, 5]}), bodies) == "A2"


def test_a_trial_showing_no_or_several_individuals_fails_with_the_reason(sessions, tmp_path):
    """Tags of two individuals in a trial, or of none, fail that trial alone, saying why."""
    studio, _, _ = sessions["several"]
    text = (studio / "session.toml").read_text()
    # a track marker (seen in every trial) taken for an individual's tag: t0 shows A2's
    # tag and the marker's, t1 (A3's tag, not in this config) shows only the marker's
    text = text.replace('[individuals."A3"]', '[individuals."M"]').replace(
        "[[individuals.\"A3\".tags]]\nid = 101", "[[individuals.\"M\".tags]]\nid = 30991")
    (studio / "marker.toml").write_text(text)
    config = load_config(studio / "marker.toml")
    assert set(config.individuals) == {"A1", "A2", "M"}
    reports = reconstruct_session(replace(config, trials=config.trials[:1]), tmp_path / "out",
                                  jobs=1, recording=False)
    assert reports[0].status == "error"
    assert "individual is ambiguous" in reports[0].reason
    assert "A2: " in reports[0].reason and "M: " in reports[0].reason
    without_m = {k: v for k, v in config.individuals.items() if k != "M"}
    reports = reconstruct_session(replace(config, individuals=without_m,
                                          trials=config.trials[1:2]),
                                  tmp_path / "out2", jobs=1, recording=False)
    assert reports[0].status == "error"
    assert "no tag of any individual was detected" in reports[0].reason


def _two_individuals(tag_b: int = 77, extra: str = "") -> str:
    return DEFAULTS + textwrap.dedent(f"""
        [individuals.A1]
        length_m = 0.046
        [[individuals.A1.tags]]
        id = 33
        size_m = 0.016
        position_m = [0.006, 0.002, 0.004]
        [individuals.A2]
        box_m = [0.048, 0.023, 0.007]
        {extra}
        [[individuals.A2.tags]]
        id = {tag_b}
        size_m = 0.016
        position_m = [-0.005, 0.0, 0.004]
        [[trial]]
        name = "t0"
        folder = "t0"
        gap_length_m = 0.04
        individual = "A7"
        """)


@pytest.fixture
def write(tmp_path):
    """Write a config text into the test's folder; returns its path."""
    def write(text: str) -> Path:
        path = tmp_path / "session.toml"
        path.write_text(text)
        return path
    return write


def test_individual_bodies_take_the_defaults_they_do_not_override(write):
    config = load_config(write(_two_individuals()))
    a1, a2 = config.individuals["A1"], config.individuals["A2"]
    assert (a1.name, a2.name) == ("A1", "A2")
    assert a1.template.length_m == 0.046 and a2.template.length_m == 0.05
    assert a1.template.mass_kg == a2.template.mass_kg == 0.0025
    np.testing.assert_allclose(a1.tags[0].centre, [0.006, 0.002, 0.004])
    np.testing.assert_allclose(a1.ellipsoid_m, [0.023, 0.0115, 0.0035])
    assert a2.ellipsoid_m is None and a2.shape is not None  # its box replaces the ellipsoid
    assert config.tag_ids == [33, 77]
    assert detection_options(config).ids == (33, 77)
    assert config.for_individual("A2").body is a2
    # a trial naming an individual without a body fails alone, when run
    assert "individual 'A7' is not one of [individuals] (A1, A2)" in config.trials[0].problem
    with pytest.raises(ConfigError, match="'A9' is not one of"):
        config.for_individual("A9")


def test_individual_errors_name_the_file_and_key(write):
    path = write(_two_individuals(tag_b=33))
    with pytest.raises(ConfigError, match=r"tag 33 is on individuals 'A1' and 'A2'") as err:
        load_config(path)
    assert str(path) in str(err.value)
    text = _two_individuals(extra='colour = "red"')
    with pytest.raises(ConfigError, match=r"unknown key individuals\.A2\.colour") as err:
        load_config(write(text))
    assert err.value.line == text.splitlines().index('colour = "red"') + 1
    with pytest.raises(ConfigError, match=r"unknown key body\.tags\[0\]\.ID"):
        load_config(write(DEFAULTS + "[[body.tags]]\nID = 3\n"))


def test_one_trial_outside_a_session_takes_its_individual_from_its_tags(sessions):
    """``gaptrack reconstruct videos --config`` of one trial: the body of the tags seen."""
    from gaptrack.calibration.calibrate import read_calibration
    from gaptrack.reconstruct.run import reconstruct_trial

    studio, out, _ = sessions["several"]
    config = load_config(studio / "session.toml")
    videos = sorted((studio / "trials" / "t2").glob("*.mp4"))
    result = reconstruct_trial(videos, read_calibration(out / "calibration.parquet"), config,
                               jobs=1, gap_length_m=GAPS["t2"], trial_name="t2")
    assert result.individual == RUN_BY["t2"]
    assert result.trial.individual.iloc[0] == RUN_BY["t2"]
    expected = pd.read_parquet(out / "t2" / "body.parquet")
    pd.testing.assert_frame_equal(result.body, expected, check_dtype=False)
