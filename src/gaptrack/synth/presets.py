"""Studio presets: the paper's animal and robot, their track, tags and cameras.

Numbers follow the paper (sections 2.1-2.4): the discoid cockroach (body 5 cm, hip height
0.5 cm, 16 mm tag, Photron cameras at 1280x1024) and the RHex-class robot (25 cm, 2.5 cm,
50 mm tag, Fastec cameras at 1920x1080); gap depth 0.7 and 0.3 body lengths; two dorsal
cameras above the near edge and one lateral camera, 500 frames/s, 500 us shutter. The
tailed robot (sections 2.3, 2.4.3) is the robot with two body tags and a tail on a
sagittal hinge that swings back before the gap (:class:`TailSpec`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gaptrack.errors import ConfigError
from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import euler_to_matrix, rotation_about
from gaptrack.synth.hazards import Hazards
from gaptrack.template.model import PRESETS as TEMPLATE_PRESETS
from gaptrack.template.model import TemplateBody


@dataclass(frozen=True)
class TagSpec:
    """A tag fixed on a body or segment: ID, side, centre and orientation in its frame.

    ``rotation`` is (yaw, pitch, roll) in radians, composed like body angles
    (:func:`gaptrack.geometry.rotations.euler_to_matrix`); zero: printed face along +z,
    front arrow along +x.
    """

    tag_id: int
    size_m: float
    position_m: tuple[float, float, float]
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def R(self) -> np.ndarray:
        """Tag-to-frame rotation, shape (3, 3)."""
        return euler_to_matrix(*self.rotation)


@dataclass(frozen=True)
class TailSpec:
    """A tail: an opaque box on a sagittal hinge, its tags and its actuation (SI units).

    The segment frame has its origin at ``hinge_m`` (body frame) and the body's axes at
    angle 0, when the tail points straight back along -x; the box spans ``x`` in
    ``[-length, 0]``. A positive angle lifts it (docs/studio.md): ``R_rel = Ry(angle)``.

    Actuation (paper 2.4.3): ``lead_s`` before the head reaches the near edge the tail
    leaves ``rest`` and swings back (angle decreasing) with constant angular acceleration
    for ``accel_s`` up to ``peak_speed``, holds that speed and stops abruptly at
    ``stop``. Over the swing the approach pitch rises by ``pitch_gain`` (a C1 ramp).
    Trials may override ``lead_s`` and ``peak_speed`` (:class:`gaptrack.synth.trial.TrialSpec`).
    """

    hinge_m: tuple[float, float, float]
    tags: tuple[TagSpec, ...]
    name: str = "tail"
    length_m: float = 0.12
    width_m: float = 0.012
    thickness_m: float = 0.012
    rest: float = np.radians(100.0)
    stop: float = np.radians(55.0)
    lead_s: float = 0.140
    peak_speed: float = np.radians(315.0)
    accel_s: float = 0.030
    pitch_gain: float = np.radians(12.0)

    def rotation(self, angle: ArrayLike) -> NDArray[np.float64]:
        """Segment-to-body rotation ``Ry(angle)`` (right-handed about +y), shape (..., 3, 3)."""
        return rotation_about("y", np.asarray(angle, dtype=float))


@dataclass(frozen=True)
class BodySpec:
    """The simulated body: a box with a dorsal tag, maybe more tags and a tail (SI units).

    The body frame has its origin at the CoM, x forward, y left, z up; the head is the
    anterior end ``(length / 2, 0, 0)``. The tag lies flat on the dorsal surface,
    centred at ``tag_offset`` in the body frame, its front arrow along body x;
    ``extra_tags`` are further body tags and ``tail`` a hinged tail (None: none).
    """

    length_m: float
    width_m: float
    thickness_m: float
    template: TemplateBody
    tag_id: int
    tag_size_m: float
    tag_offset_m: tuple[float, float, float]
    albedo: float = 0.25
    extra_tags: tuple[TagSpec, ...] = ()
    tail: TailSpec | None = None

    @property
    def head_offset(self) -> np.ndarray:
        return np.array([self.length_m / 2.0, 0.0, 0.0])

    @property
    def tags(self) -> tuple[TagSpec, ...]:
        """The tags fixed on the body: the dorsal tag first, then ``extra_tags``."""
        return (TagSpec(self.tag_id, self.tag_size_m, self.tag_offset_m), *self.extra_tags)


@dataclass(frozen=True)
class StudioPreset:
    """Everything that fixes a preset's scenes apart from the per-trial choices.

    ``hazards`` are the footage conditions its sessions are rendered with by default
    (:class:`gaptrack.synth.hazards.Hazards`; the render settings may override them).
    ``grid`` names a calibration object of ``calibration/`` or is a ``.toml`` file's path.
    ``lateral_elevation_deg`` puts the lateral camera that many degrees above the surface
    (default: about 30), as a side camera (``10``-``15``) that sees the grid's tower tops
    edge-on.
    """

    name: str
    body: BodySpec
    width: int
    height: int
    gap_depth_bl: float
    track_length_m: float = 0.90
    track_width_m: float = 0.30
    near_length_m: float = 0.55
    fps: float = 500.0
    shutter_s: float = 500e-6
    speed_m_s: float = 0.6
    stride_hz: float = 12.0
    bounce_fraction: float = 0.05
    surface_albedo: tuple[float, float] = (0.85, 0.85)
    view_scale_m: float = 0.30
    camera_distance_m: float = 0.70
    distortion: tuple[float, float, float, float, float] = (-0.08, 0.02, 0.0, 0.0, 0.0)
    lateral_distortion: tuple[float, float, float, float, float] = (0.05, 0.0, 0.0, 0.0, 0.0)
    grid: str = "lego-grid-animal"
    lateral_elevation_deg: float | None = None
    hazards: Hazards = field(default_factory=Hazards.none)
    extra: dict = field(default_factory=dict)

    @property
    def gap_depth_m(self) -> float:
        return self.gap_depth_bl * self.body.length_m

    def cameras(self) -> list[Camera]:
        """Two dorsal cameras above the near edge and one lateral camera (track frame).

        The image rows run across the track and the columns along it (+x to the right).
        """
        s, h = self.view_scale_m, self.camera_distance_m
        focal = self.width * h / s
        target = np.array([0.10 * s, 0.0, 0.0])
        dorsal = [
            Camera.look_at("dorsal1", [-0.10 * s, 0.45 * s, h], target, width=self.width,
                           height=self.height, focal_px=focal, up=(0.0, 1.0, 0.0),
                           dist=self.distortion),
            Camera.look_at("dorsal2", [0.05 * s, -0.45 * s, 0.95 * h], target, width=self.width,
                           height=self.height, focal_px=focal * 1.02, up=(0.0, 1.0, 0.0),
                           dist=np.array(self.distortion) * 0.8),
        ]
        # the lateral camera looks across the track from 30 degrees above the surface,
        # so that it also sees the tags on the body and on the calibration grid (or from
        # ``lateral_elevation_deg``, at the same distance from its aim point)
        aim = np.array([0.15 * s, 0.0, -0.05 * s])
        position = np.array([0.15 * s, -1.15 * h, 0.66 * h])
        if self.lateral_elevation_deg is not None:
            e = np.radians(self.lateral_elevation_deg)
            position = aim + np.linalg.norm(position - aim) * np.array([0.0, -np.cos(e),
                                                                        np.sin(e)])
        lateral = Camera.look_at("lateral", position, aim, width=self.width,
                                 height=self.height, focal_px=focal * 1.25,
                                 dist=self.lateral_distortion)
        return [*dorsal, lateral]


ANIMAL = StudioPreset(
    name="animal",
    body=BodySpec(0.05, 0.023, 0.007, TEMPLATE_PRESETS["animal"], tag_id=2615,
                  tag_size_m=0.016, tag_offset_m=(0.0, 0.0, 0.004)),
    width=1280, height=1024, gap_depth_bl=0.7, speed_m_s=0.6, stride_hz=14.0,
    bounce_fraction=0.05, view_scale_m=0.30, camera_distance_m=0.70,
    hazards=Hazards.realistic(),
)

ROBOT = StudioPreset(
    name="robot",
    body=BodySpec(0.25, 0.16, 0.04, TEMPLATE_PRESETS["robot"], tag_id=1039,
                  tag_size_m=0.050, tag_offset_m=(0.0, 0.0, 0.023), albedo=0.35),
    width=1920, height=1080, gap_depth_bl=0.3, speed_m_s=1.5, stride_hz=6.0,
    bounce_fraction=0.20, surface_albedo=(0.55, 0.9), view_scale_m=1.1,
    camera_distance_m=1.9, grid="lego-grid-robot",
)

ROBOT_TAIL = TailSpec(
    hinge_m=(-0.065, 0.0, 0.035),
    tags=(TagSpec(404, 0.038, (-0.06, 0.0, 0.006)),                          # dorsal
          TagSpec(418, 0.038, (-0.06, 0.0, -0.006), (0.0, 0.0, np.pi)),      # ventral
          TagSpec(424, 0.038, (-0.12, 0.0, 0.0), (0.0, np.pi / 2, 0.0))),    # tip, facing -x
)
"""The tailed robot's tail (paper 2.3): 0.12 m, hinged 6 cm from the posterior end."""

TAILED_ROBOT = replace(
    ROBOT, name="tailed-robot",
    body=replace(ROBOT.body, tag_id=2615, tag_offset_m=(0.075, 0.0, 0.023),
                 extra_tags=(TagSpec(1039, 0.050, (-0.05, 0.045, 0.023)),), tail=ROBOT_TAIL),
    view_scale_m=1.5, camera_distance_m=2.6,
)
"""The robot's scene with the front-shell tag 2615, the servo-side tag 1039 and a tail; the
cameras see 1.36 times as far (same angles, set back): the tail's actuation 140 ms before
the edge, at 1.9 m/s, happens with the CoM 0.39 m before it, where the robot's views do not
reach yet (they pose the body from 0.33 m)."""

PRESETS: dict[str, StudioPreset] = {p.name: p for p in (ANIMAL, ROBOT, TAILED_ROBOT)}


def preset(name: str) -> StudioPreset:
    """Look up a studio preset by name (``animal``, ``robot`` or ``tailed-robot``)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown studio preset {name!r}",
                          hint=f"choose one of {', '.join(PRESETS)}") from None
