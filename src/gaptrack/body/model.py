"""Rigid body models: which tags a body carries, where, and where its CoM and head are.

The body frame (docs/conventions.md) has its origin at the centre of mass, x forward, y
left, z up. Each tag is placed by its centre and orientation in that frame. The head is
either an offset in the body frame or the anterior-most point (largest x) of a point
cloud of the body's shape (the paper takes the robot's from a CAD model of its shell).

Every body has a shape, since the trial's outcome and rejections test contact (the gap
floor, the side walls, the body sunk below the surface) with its lowest, highest and
outermost points: a point cloud (``shape_points``), a box centred on the CoM (``box_m``)
or an ellipsoid centred on the CoM with the body's length, ``width_m`` and ``height_m``
as axes. Without one, the CoM and head alone sit at mid-height and a body lying on the
gap floor would never touch it, so a config without a shape is an error.

In a pipeline TOML (``[body]`` table)::

    [body]
    length_m = 0.05
    hip_height_m = 0.005
    mass_kg = 0.0025
    head_m = [0.025, 0.0, 0.0]        # or: shape_points = "robot-shell.csv" (x,y,z, m)
    width_m = 0.023                   # shape: an ellipsoid length x width x height,
    height_m = 0.007                  # or box_m = [0.05, 0.023, 0.007], or shape_points
    [[body.tags]]
    id = 2615
    size_m = 0.016
    position_m = [0.0, 0.0, 0.004]    # tag centre in the body frame
    rotation_deg = [0.0, 0.0, 0.0]    # yaw, pitch, roll of the tag in the body frame

A body may carry hinged segments (a tail), each with its own tags (docs/conventions.md,
"Hinged segments")::

    [[body.segments]]
    name = "tail"                     # unique per body
    hinge_m = [-0.065, 0.0, 0.035]    # hinge point in the body frame
    rotation = "sagittal"             # 1 DOF about the body's y axis; "free": 3 DOF
    [[body.segments.tags]]            # keys as [[body.tags]]; placed in the segment frame
    id = 404
    size_m = 0.038
    position_m = [-0.06, 0.0, 0.006]  # origin at the hinge, the body's axes at angle 0

The segment frame turns relative to the body by ``R_rel = Rz(lateral) @ Ry(angle) @
Rx(twist)`` (:func:`segment_rotation`); a positive ``angle`` lifts a segment pointing
backwards. A segment's tags never enter the body's pose (they move with the segment), but
every tag ID of a body, on it or on a segment, is distinct (:attr:`RigidBody.all_tag_ids`).

Other keys are rejected (:data:`BODY_KEYS`, :data:`TAG_KEYS`, :data:`SEGMENT_KEYS`). A
session config may add one body per individual (``[individuals.<name>]``,
:mod:`gaptrack.config`): its table overrides these keys of ``[body]``, which then holds
the shared defaults; an individual's ``segments`` list replaces the default one, as its
``tags`` do.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from gaptrack.errors import ConfigError, InputError
from gaptrack.geometry.rotations import euler_to_matrix, rotation_about
from gaptrack.tags.placement import TagPlacement
from gaptrack.template.model import TemplateBody

BODY_KEYS = ("name", "length_m", "mass_kg", "hip_height_m", "inertia_kg_m2", "head_m",
             "width_m", "height_m", "box_m", "shape_points", "tags", "segments")
"""Keys of a ``[body]`` table."""
TAG_KEYS = ("id", "size_m", "position_m", "rotation_deg")
"""Keys of a ``[[body.tags]]`` entry (and of a ``[[body.segments.tags]]`` entry)."""
SEGMENT_KEYS = ("name", "hinge_m", "rotation", "tags")
"""Keys of a ``[[body.segments]]`` entry."""
ROTATIONS = ("sagittal", "free")
"""Hinge kinds: ``sagittal`` turns about the body's y axis only (``angle``); ``free`` turns
by ``lateral``, ``angle`` and ``twist``."""


def segment_rotation(lateral: ArrayLike, angle: ArrayLike, twist: ArrayLike
                     ) -> NDArray[np.float64]:
    """Segment-to-body rotation ``Rz(lateral) @ Ry(angle) @ Rx(twist)`` (radians).

    ``Ry`` is the right-handed rotation about +y, so a positive ``angle`` lifts a segment
    pointing backwards (``-x -> (-cos a, 0, sin a)``), the opposite sign of body pitch.

    Returns
    -------
    ndarray, shape (..., 3, 3), broadcast over the inputs.
    """
    return (rotation_about("z", lateral) @ rotation_about("y", angle)) @ rotation_about(
        "x", twist)


@dataclass(frozen=True)
class Segment:
    """A hinged body segment (a tail) and the tags it carries.

    Attributes
    ----------
    name : str
    hinge : ndarray, shape (3,)
        Hinge point in the body frame (m), the segment frame's origin.
    rotation : {"sagittal", "free"}
        ``sagittal``: 1 DOF about the body's y axis; ``free``: lateral, angle, twist.
    tags : tuple of TagPlacement
        Tags placed in the segment frame (axes the body's when the angles are 0).
    """

    name: str
    hinge: NDArray[np.float64]
    rotation: str
    tags: tuple[TagPlacement, ...]

    @property
    def tag_ids(self) -> list[int]:
        return [t.tag_id for t in self.tags]

    def corners(self) -> NDArray[np.float64]:
        """Outer corners of all its tags in the segment frame, shape (4 T, 3)."""
        return np.vstack([t.corners() for t in self.tags])


@dataclass(frozen=True)
class RigidBody:
    """A body: its tags, head point, shape and template parameters.

    The shape is a point cloud ``shape`` (P, 3) in the body frame, or, with ``shape``
    None, an ellipsoid centred on the CoM with semi-axes ``ellipsoid_m`` (3,).
    """

    name: str
    tags: tuple[TagPlacement, ...]
    head: NDArray[np.float64]
    template: TemplateBody
    shape: NDArray[np.float64] | None = None
    ellipsoid_m: NDArray[np.float64] | None = None
    segments: tuple[Segment, ...] = ()

    def __post_init__(self) -> None:
        if (self.shape is None) == (self.ellipsoid_m is None):
            raise ConfigError("a body needs exactly one shape: a point cloud or an ellipsoid")

    @property
    def tag_ids(self) -> list[int]:
        """IDs of the tags on the body itself (those its pose is fitted to)."""
        return [t.tag_id for t in self.tags]

    @property
    def all_tag_ids(self) -> list[int]:
        """IDs of every tag the body carries: its own, then each segment's."""
        return self.tag_ids + [i for s in self.segments for i in s.tag_ids]

    def tag(self, tag_id: int) -> TagPlacement:
        for t in self.tags:
            if t.tag_id == tag_id:
                return t
        raise ConfigError(f"body {self.name!r} carries no tag {tag_id}")

    def extent(self, R: NDArray, com: NDArray) -> tuple[NDArray, NDArray]:
        """Lowest and highest world coordinates of the body's shape in each frame.

        Parameters
        ----------
        R : ndarray, shape (F, 3, 3)
            Body-to-world rotations.
        com : ndarray, shape (F, 3)
            CoM positions; a NaN frame gives NaN.

        Returns
        -------
        low, high : ndarray, shape (F, 3)
            Per world axis, the smallest and largest coordinate of any point of the shape
            (exact for the ellipsoid: its support along each axis).
        """
        if self.shape is not None:
            points = com[:, None, :] + np.einsum("fij,pj->fpi", R, self.shape)
            return points.min(axis=1), points.max(axis=1)
        half = np.sqrt(np.einsum("fij,j->fi", R**2, self.ellipsoid_m**2))
        return com - half, com + half


def _vector(table: Mapping, key: str, where: str, path, default=None) -> NDArray[np.float64]:
    if key not in table:
        if default is None:
            raise ConfigError(f"missing key {where}{key}", path=path, key=where + key)
        return np.asarray(default, dtype=float)
    value = table[key]
    if not isinstance(value, list) or len(value) != 3 or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        raise ConfigError(f"{where}{key} must be a list of three numbers (got {value!r})",
                          path=path, key=where + key)
    return np.asarray(value, dtype=float)


def _number(table: Mapping, key: str, where: str, path) -> float:
    if key not in table:
        raise ConfigError(f"missing key {where}{key}", path=path, key=where + key)
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise ConfigError(f"{where}{key} must be a positive number (got {value!r})", path=path,
                          key=where + key)
    return float(value)


def _check_keys(table: Mapping, allowed: tuple[str, ...], where: str, path) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(f"unknown key {where}{unknown[0]} (keys: {', '.join(allowed)})",
                          path=path, key=where + unknown[0])


def load_body(table: Mapping, *, path: str | Path | None = None,
              base: Path | None = None, prefix: str = "body") -> RigidBody:
    """A :class:`RigidBody` from a config's ``[body]`` table (see the module docstring).

    ``base`` resolves a relative ``shape_points`` file (default: the config's folder);
    ``prefix`` is the table's key in errors (``individuals.A1`` for an individual's).

    Raises
    ------
    ConfigError
        For a missing, malformed or unknown key.
    """
    where = prefix + "."
    _check_keys(table, BODY_KEYS, where, path)
    base = base or (Path(path).parent if path is not None else Path.cwd())
    length = _number(table, "length_m", where, path)
    inertia = (None if table.get("inertia_kg_m2") is None
               else _number(table, "inertia_kg_m2", where, path))
    template = TemplateBody(length, _number(table, "mass_kg", where, path),
                            _number(table, "hip_height_m", where, path), inertia)
    taken: dict[int, str] = {}  # tag ID -> where on the body it is
    tags = _tags(table.get("tags"), where, path, taken)
    segments = _segments(table.get("segments", []), where, path, taken)
    shape = None
    if "shape_points" in table:
        shape_path = base / str(table["shape_points"])
        try:
            shape = pd.read_csv(shape_path)[["x", "y", "z"]].to_numpy(dtype=float)
        except (OSError, KeyError, ValueError) as err:
            raise InputError(f"cannot read the body shape point cloud ({err})",
                             path=shape_path) from err
        if len(shape) == 0:
            raise InputError("the body shape point cloud is empty", path=shape_path)
    if shape is None and "box_m" in table:
        half = _vector(table, "box_m", where, path) / 2
        shape = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                          for sz in (-1, 1)]) * half
    ellipsoid = None
    if shape is None:
        if "width_m" not in table or "height_m" not in table:
            raise ConfigError(
                "the body has no shape, which the trial's contact tests (gap floor, side "
                f"walls) need: give {where}width_m and {where}height_m (an ellipsoid around "
                f"the CoM), {where}box_m or {where}shape_points", path=path,
                key=where + "width_m")
        ellipsoid = np.array([length, _number(table, "width_m", where, path),
                              _number(table, "height_m", where, path)]) / 2
    if "head_m" in table:
        head = _vector(table, "head_m", where, path)
    elif shape is not None:
        head = shape[np.argmax(shape[:, 0])]
    else:
        raise ConfigError(f"give {where}head_m or {where}shape_points (for the head)",
                          path=path, key=where + "head_m")
    return RigidBody(str(table.get("name", "body")), tags, head, template, shape,
                     ellipsoid, segments)


def _tags(spec: object, where: str, path, taken: dict[int, str]) -> tuple[TagPlacement, ...]:
    """The tags of a ``[[<where>tags]]`` list (at least one); ``taken`` maps the tag IDs
    already on the body to where they are, and gains these."""
    if not isinstance(spec, list) or not spec:
        raise ConfigError(f"the {'segment' if 'segments[' in where else 'body'} needs at "
                          f"least one [[{where}tags]] entry",
                          path=path, key=where + "tags")
    tags = []
    for k, entry in enumerate(spec):
        w = f"{where}tags[{k}]."
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{where}tags[{k}] must be a table ([[{where}tags]])", path=path,
                              key=f"{where}tags[{k}]")
        _check_keys(entry, TAG_KEYS, w, path)
        if "id" not in entry:
            raise ConfigError(f"missing key {w}id", path=path, key=w + "id")
        tag_id = entry["id"]
        if not isinstance(tag_id, int) or isinstance(tag_id, bool):
            raise ConfigError(f"{w}id must be an integer tag ID (got {tag_id!r})", path=path,
                              key=w + "id")
        if tag_id in taken:
            raise ConfigError(f"{w}id: tag {tag_id} appears twice on the body (also in "
                              f"{taken[tag_id]})", path=path, key=w + "id",
                              hint="every tag of a body and its segments needs its own ID")
        taken[tag_id] = f"{where}tags"
        angles = np.radians(_vector(entry, "rotation_deg", w, path, (0.0, 0.0, 0.0)))
        tags.append(TagPlacement(int(tag_id), _number(entry, "size_m", w, path),
                                 euler_to_matrix(*angles), _vector(entry, "position_m", w, path)))
    return tuple(tags)


def _segments(spec: object, where: str, path, taken: dict[int, str]) -> tuple[Segment, ...]:
    """The hinged segments of a ``[[<where>segments]]`` list (see the module docstring)."""
    if not isinstance(spec, list):
        raise ConfigError(f"{where}segments must be a list of tables ([[{where}segments]])",
                          path=path, key=where + "segments")
    segments: list[Segment] = []
    for k, entry in enumerate(spec):
        w = f"{where}segments[{k}]."
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{where}segments[{k}] must be a table ([[{where}segments]])",
                              path=path, key=f"{where}segments[{k}]")
        _check_keys(entry, SEGMENT_KEYS, w, path)
        name = entry.get("name")
        if not isinstance(name, str) or not name:
            raise ConfigError(f"missing key {w}name (the segment's name, e.g. \"tail\")"
                              if name is None else f"{w}name must be a non-empty string "
                              f"(got {name!r})", path=path, key=w + "name")
        if name in {s.name for s in segments}:
            raise ConfigError(f"{w}name: segment {name!r} appears twice on the body",
                              path=path, key=w + "name")
        rotation = entry.get("rotation", "sagittal")
        if rotation not in ROTATIONS:
            raise ConfigError(f"{w}rotation must be one of {', '.join(ROTATIONS)} (got "
                              f"{rotation!r})", path=path, key=w + "rotation")
        hinge = _vector(entry, "hinge_m", w, path)
        segments.append(Segment(name, hinge, rotation,
                                _tags(entry.get("tags"), w, path, taken)))
    return tuple(segments)
