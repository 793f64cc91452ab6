"""The paper's experimental design at small scale (sections 2.1-2.4, 2.6), for the studio.

A study is a list of :class:`StudyPart`: one studio session each (its preset, trials and
individuals), simulated with :func:`gaptrack.synth.studio.simulate_session`.

* **Animal** (:func:`animal_design`): seven individuals, each with its own tag ID (drawn
  from the master codebook), tag-to-CoM offset of a few millimetres and body length
  (4.6 +- 0.2 cm, drawn once; width, thickness and hip height scale with the length, mass
  with its cube); gap lengths 0.2-1.0 nominal body lengths (``b = 5 cm``, so the same
  gaps in metres for every animal, as in the paper) and a cliff. Each trial draws its
  approach speed (61 +- 16 cm/s, kept to the reported 37-100 cm/s) and pitch (12 +- 4 deg,
  kept to 3-24 deg) from the paper's reported distributions (sections 3.1, 3.3), so that
  at the middle gaps some trials traverse and some fall. The paper gives no spread of the
  animals' angle of incidence; its 7 +- 8 deg between heading and body yaw (section 2.5)
  stands in for it (either side, at most 25 deg).
* **Robot** (:func:`robot_design`): one individual, the five running speeds of section
  2.6 (78 +- 15 ... 200 +- 12 cm/s) times gaps of 0.2-1.0 body lengths, perpendicular
  approach, pitch 1 +- 3 deg.
* **Tailed robot** (:func:`tailed_robot_design`): tail on vs off at four gaps of 0.8-1.4
  body lengths (section 2.4.3), 190 +- 16 cm/s.

Every trial is as short as the studio's truth allows (:func:`short_trial`):
``APPROACH_FRAMES`` frames before the head reaches the near edge (the classifier needs 20),
then until the simulated outcome shows, plus ``OUTCOME_MARGIN_FRAMES``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gaptrack.errors import ConfigError
from gaptrack.synth.presets import ANIMAL, ROBOT, TAILED_ROBOT, BodySpec, StudioPreset
from gaptrack.synth.scenes import MARKER_IDS
from gaptrack.synth.studio import RenderSettings, simulate_session
from gaptrack.synth.trial import TrialSpec, simulate_motion
from gaptrack.tags.codebook import code_list

APPROACH_FRAMES = 30
"""Frames before the head reaches the near edge: the classifier's 20 (``min_approach_frames``)
plus the lost-tag window's 10."""
OUTCOME_MARGIN_FRAMES = 10
"""Frames kept after the simulated outcome shows, so the reconstruction sees it too."""
MAX_FRAMES = 600
"""Longest trial the design renders (1.2 s at 500 frames/s)."""

ANIMAL_GAPS_BL = (0.2, 0.4, 0.6, 0.8, 1.0, np.inf)
"""Animal gap lengths in nominal body lengths (paper section 2.6; ``inf``: the cliff)."""
ANIMAL_NOMINAL_LENGTH_M = 0.05
"""The paper's ``b ~ 5 cm`` of the animal gap lengths (section 2.3)."""
ROBOT_GAPS_BL = (0.2, 0.4, 0.6, 0.8, 1.0)
"""Robot gap lengths in body lengths (section 2.6)."""
TAILED_GAPS_BL = (0.8, 1.0, 1.2, 1.4)
"""Tailed-robot gap lengths in body lengths (the finite gaps of section 2.4.3's tail-on set)."""
TAILED_APPROACH_FRAMES = 110
"""Frames before the encounter of a tailed-robot trial: 60 ms of rest, the tail's 140 ms
lead and 20 ms to spare."""
ROBOT_SPEEDS_M_S = ((0.78, 0.15), (1.20, 0.17), (1.70, 0.18), (1.90, 0.10), (2.00, 0.12))
"""The robot's five running speeds, mean and s.d. (m/s; section 2.6)."""


@dataclass(frozen=True)
class StudyPart:
    """One studio session of a study.

    Attributes
    ----------
    name : str
        The part's name (``animal``, ``robot``, ``tailed-robot``), also its folder.
    preset : StudioPreset
    trials : tuple of (str, TrialSpec)
        Trial names and their specs, in order.
    body_length_m : float
        The nominal body length the gaps are given in (``summarize``'s body length).
    individuals : Mapping[str, BodySpec]
        Name -> body of each individual; empty: the preset's one body.
    individual_of : Mapping[str, str]
        Trial name -> the individual that runs it (with ``individuals``).
    gaps_bl : dict of str to float
        Trial name -> its gap in nominal body lengths (``inf``: cliff).
    """

    name: str
    preset: StudioPreset
    trials: tuple[tuple[str, TrialSpec], ...]
    body_length_m: float
    individuals: Mapping[str, BodySpec] = field(default_factory=dict)
    individual_of: Mapping[str, str] = field(default_factory=dict)
    gaps_bl: Mapping[str, float] = field(default_factory=dict)

    def simulate(self, out: Path, *, settings: RenderSettings | None = None, jobs: int = 1,
                 force: bool = False) -> Path:
        """Render this part as a studio session in ``out`` (its ``session.toml`` there)."""
        return simulate_session(self.preset, self.trials, out, settings=settings,
                                force=force, jobs=jobs, individuals=self.individuals or None,
                                individual_of=self.individual_of or None)


def short_trial(spec: TrialSpec, preset: StudioPreset, *,
                approach_frames: int = APPROACH_FRAMES,
                margin_frames: int = OUTCOME_MARGIN_FRAMES,
                max_frames: int = MAX_FRAMES) -> TrialSpec:
    """``spec`` with the fewest frames that show its outcome (the studio's truth).

    The head reaches the near edge after ``approach_frames`` frames; the trial ends
    ``margin_frames`` after the first frame count at which the simulated outcome is decided
    (found by growing the count by half until decided, then bisecting: with the encounter
    time fixed, more frames only extend the same motion, so decided is monotone).

    Raises
    ------
    ConfigError
        If the outcome is still undecided after ``max_frames`` frames.
    """
    def at(n: int) -> TrialSpec:
        return replace(spec, n_frames=n, encounter_fraction=approach_frames / n)

    def decided(n: int) -> bool:
        return simulate_motion(at(n), preset).outcome != "undecided"

    lo, hi = approach_frames + 2, min(2 * approach_frames, max_frames)
    while not decided(hi):
        if hi == max_frames:
            raise ConfigError(f"trial outcome undecided after {max_frames} frames",
                              hint="a slower approach or a longer max_frames")
        lo, hi = hi + 1, min(int(1.5 * hi), max_frames)
    while lo < hi:
        mid = (lo + hi) // 2
        if decided(mid):
            hi = mid
        else:
            lo = mid + 1
    return at(min(hi + margin_frames, max_frames))


def animal_individuals(n: int = 7, *, seed: int = 0,
                       body: BodySpec = ANIMAL.body) -> dict[str, BodySpec]:
    """``n`` animals ``A1``..: their own tag, tag offset and size (paper section 2.1).

    Tag IDs are drawn from the master codebook (never a track marker's), tag-to-CoM
    offsets uniformly within +-3 mm fore-aft and +-2 mm sideways (the tag on the dorsal
    surface; rounded to the micrometre), body lengths from 4.6 +- 0.2 cm; width,
    thickness and hip height scale with the length, mass with its cube (isometric),
    relative to ``body``.
    """
    rng = np.random.default_rng(seed)
    ids = np.setdiff1d(code_list("master"), [*MARKER_IDS, ROBOT.body.tag_id])
    tag_ids = rng.permutation(ids)
    out = {}
    for k in range(n):  # one individual's draws at a time: the first k are any n's first k
        length = float(rng.normal(0.046, 0.002))
        scale = length / body.length_m
        thickness = body.thickness_m * scale
        offset = (rng.uniform(-0.003, 0.003), rng.uniform(-0.002, 0.002),
                  thickness / 2 + 0.0005)
        template = replace(body.template, length_m=length,
                           mass_kg=body.template.mass_kg * scale ** 3,
                           hip_height_m=body.template.hip_height_m * scale)
        out[f"A{k + 1}"] = replace(body, length_m=length, width_m=body.width_m * scale,
                                   thickness_m=thickness, template=template,
                                   tag_id=int(tag_ids[k]),
                                   tag_offset_m=tuple(round(float(v), 6) for v in offset))
    return out


def _animal_spec(rng: np.random.Generator, gap_m: float) -> TrialSpec:
    """One animal approach drawn from the paper's reported distributions (module notes)."""
    speed = float(np.clip(rng.normal(0.61, 0.16), 0.37, 1.00))
    pitch_deg = float(np.clip(rng.normal(12.0, 4.0), 3.0, 24.0))
    incidence_deg = float(np.clip(abs(rng.normal(7.0, 8.0)), 0.0, 25.0))
    return TrialSpec(gap_m, speed, np.radians(pitch_deg),
                     heading=np.radians(incidence_deg) * rng.choice([-1.0, 1.0]),
                     phase=rng.uniform(0, 2 * np.pi), lateral_offset_m=rng.uniform(-0.02, 0.02))


def animal_design(n_individuals: int = 7, gaps_bl: Sequence[float] = ANIMAL_GAPS_BL,
                  trials_per_cell: int = 1, *, seed: int = 0,
                  max_frames: int = MAX_FRAMES) -> StudyPart:
    """The animal experiment: every individual over every gap ``trials_per_cell`` times.

    Trials are named ``<individual>-g<gap index>-<repeat>`` (``A3-g5-0``: A3 on the sixth
    gap); the config says nowhere who ran which trial (the pipeline tells it from the tags).
    """
    individuals = animal_individuals(n_individuals, seed=seed)
    rng = np.random.default_rng(seed + 1)
    trials, individual_of, gaps = [], {}, {}
    for name, body in individuals.items():
        preset = replace(ANIMAL, body=body)
        for g, gap_bl in enumerate(gaps_bl):
            for r in range(trials_per_cell):
                trial = f"{name}-g{g}-{r}"
                spec = _animal_spec(rng, gap_bl * ANIMAL_NOMINAL_LENGTH_M)
                trials.append((trial, short_trial(spec, preset, max_frames=max_frames)))
                individual_of[trial], gaps[trial] = name, float(gap_bl)
    return StudyPart("animal", ANIMAL, tuple(trials), ANIMAL_NOMINAL_LENGTH_M,
                     individuals, individual_of, gaps)


def robot_design(speeds_m_s: Sequence[tuple[float, float]] = ROBOT_SPEEDS_M_S,
                 gaps_bl: Sequence[float] = ROBOT_GAPS_BL, trials_per_cell: int = 1, *,
                 seed: int = 1, max_frames: int = MAX_FRAMES) -> StudyPart:
    """The robot experiment: every speed (mean, s.d.) over every gap, one robot.

    Heading perpendicular to the gap, pitch 1 +- 3 deg (section 2.6). Trials are named
    ``robot-s<speed index>-g<gap index>-<repeat>``.
    """
    rng = np.random.default_rng(seed)
    b = ROBOT.body.length_m
    trials, gaps = [], {}
    for s, (mean, sd) in enumerate(speeds_m_s):
        for g, gap_bl in enumerate(gaps_bl):
            for r in range(trials_per_cell):
                spec = TrialSpec(gap_bl * b, float(max(rng.normal(mean, sd), 0.3)),
                                 np.radians(rng.normal(1.0, 3.0)),
                                 phase=rng.uniform(0, 2 * np.pi))
                trial = f"robot-s{s}-g{g}-{r}"
                trials.append((trial, short_trial(spec, ROBOT, max_frames=max_frames)))
                gaps[trial] = float(gap_bl)
    return StudyPart("robot", ROBOT, tuple(trials), b, gaps_bl=gaps)


def tailed_robot_design(gaps_bl: Sequence[float] = TAILED_GAPS_BL, trials_per_cell: int = 1,
                        *, seed: int = 2, max_frames: int = MAX_FRAMES) -> StudyPart:
    """The tailed-robot experiment (section 2.4.3): tail on vs off over the same gaps.

    The tailed robot runs perpendicular to the gap at 190 +- 16 cm/s, each gap
    ``trials_per_cell`` times with the tail actuated (condition ``tail on``; approach pitch
    -4 +- 3 deg before the swing, which lifts it by the tail's 12 deg) and as many at rest
    (``tail off``; pitch 1 +- 3 deg, the untailed robot's). The approach is
    ``TAILED_APPROACH_FRAMES`` long, so that the tail rests before its 140 ms lead. Trials
    are named ``tail-<on|off>-g<gap index>-<repeat>``.
    """
    rng = np.random.default_rng(seed)
    b = TAILED_ROBOT.body.length_m
    trials, gaps = [], {}
    for g, gap_bl in enumerate(gaps_bl):
        for actuated in (True, False):
            for r in range(trials_per_cell):
                pitch = rng.normal(-4.0, 3.0) if actuated else rng.normal(1.0, 3.0)
                spec = TrialSpec(gap_bl * b, float(rng.normal(1.90, 0.16)), np.radians(pitch),
                                 phase=rng.uniform(0, 2 * np.pi), tail_actuated=actuated)
                trial = f"tail-{'on' if actuated else 'off'}-g{g}-{r}"
                trials.append((trial, short_trial(spec, TAILED_ROBOT, max_frames=max_frames,
                                                  approach_frames=TAILED_APPROACH_FRAMES)))
                gaps[trial] = float(gap_bl)
    return StudyPart("tailed-robot", TAILED_ROBOT, tuple(trials), b, gaps_bl=gaps)


PARTS = ("animal", "robot", "tailed-robot")
"""The parts of the paper's study, in order."""


def study_design(parts: Sequence[str] = ("animal", "robot"), trials_per_cell: int = 1, *,
                 quick: bool = False) -> list[StudyPart]:
    """The study's parts; ``quick``: a fast check (2 animals and the robot at its fastest
    speed, each over 2 gaps whose outcomes show soon: 0.4 body lengths and the cliff for
    the animals, 0.2 and 1.0 for the robot)."""
    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        raise ConfigError(f"unknown study part(s) {', '.join(unknown)}",
                          hint=f"choose from {', '.join(PARTS)}")
    make = {
        "animal": lambda: animal_design(2, (0.4, np.inf), trials_per_cell) if quick
        else animal_design(trials_per_cell=trials_per_cell),
        "robot": lambda: robot_design(ROBOT_SPEEDS_M_S[-1:], (0.2, 1.0), trials_per_cell)
        if quick else robot_design(trials_per_cell=trials_per_cell),
        "tailed-robot": lambda: tailed_robot_design((1.0,), trials_per_cell) if quick
        else tailed_robot_design(trials_per_cell=trials_per_cell),
    }
    return [make[p]() for p in parts]


__all__ = [
    "ANIMAL_GAPS_BL",
    "PARTS",
    "ROBOT_GAPS_BL",
    "ROBOT_SPEEDS_M_S",
    "TAILED_GAPS_BL",
    "StudyPart",
    "animal_design",
    "animal_individuals",
    "robot_design",
    "short_trial",
    "study_design",
    "tailed_robot_design",
]
