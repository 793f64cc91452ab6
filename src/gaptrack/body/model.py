"""Rigid body models: which tags a body carries, where, and where its CoM and head are.

The body frame (docs/conventions.md) has its origin at the centre of mass, x forward, y
left, z up. Each tag is placed by its centre and orientation in that frame. The head is
either an offset in the body frame or the anterior-most point (largest x) of a point
cloud of the body's shape (the paper takes the robot's from a CAD model of its shell);
the same cloud, when given, tells what part of the body is lowest (for touching the gap
floor).

In a pipeline TOML (``[body]`` table)::

    [body]
    length_m = 0.05
    hip_height_m = 0.005
    mass_kg = 0.0025
    head_m = [0.025, 0.0, 0.0]        # or: shape_points = "robot-shell.csv" (x,y,z, m)
    box_m = [0.05, 0.023, 0.007]      # optional shape: a box centred on the CoM
    [[body.tags]]
    id = 2615
    size_m = 0.016
    position_m = [0.0, 0.0, 0.004]    # tag centre in the body frame
    rotation_deg = [0.0, 0.0, 0.0]    # yaw, pitch, roll of the tag in the body frame
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from gaptrack.errors import ConfigError, InputError
from gaptrack.geometry.rotations import euler_to_matrix
from gaptrack.tags.placement import TagPlacement
from gaptrack.template.model import TemplateBody


@dataclass(frozen=True)
class RigidBody:
    """A body: its tags, head point, optional shape cloud and template parameters."""

    name: str
    tags: tuple[TagPlacement, ...]
    head: NDArray[np.float64]
    template: TemplateBody
    shape: NDArray[np.float64] | None = None

    @property
    def tag_ids(self) -> list[int]:
        return [t.tag_id for t in self.tags]

    def tag(self, tag_id: int) -> TagPlacement:
        for t in self.tags:
            if t.tag_id == tag_id:
                return t
        raise ConfigError(f"body {self.name!r} carries no tag {tag_id}")

    def lowest_points(self) -> NDArray[np.float64]:
        """Points that can touch the ground: the shape cloud, else the CoM and head."""
        if self.shape is not None:
            return self.shape
        return np.vstack([np.zeros(3), self.head])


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


def load_body(table: Mapping, *, path: str | Path | None = None,
              base: Path | None = None) -> RigidBody:
    """A :class:`RigidBody` from a config's ``[body]`` table (see the module docstring).

    ``base`` resolves a relative ``shape_points`` file (default: the config's folder).
    """
    where = "body."
    base = base or (Path(path).parent if path is not None else Path.cwd())
    length = _number(table, "length_m", where, path)
    inertia = (None if table.get("inertia_kg_m2") is None
               else _number(table, "inertia_kg_m2", where, path))
    template = TemplateBody(length, _number(table, "mass_kg", where, path),
                            _number(table, "hip_height_m", where, path), inertia)
    tags_spec = table.get("tags")
    if not isinstance(tags_spec, list) or not tags_spec:
        raise ConfigError("the body needs at least one [[body.tags]] entry", path=path,
                          key="body.tags")
    tags = []
    for k, spec in enumerate(tags_spec):
        w = f"body.tags[{k}]."
        if not isinstance(spec, Mapping):
            raise ConfigError(f"body.tags[{k}] must be a table ([[body.tags]])", path=path,
                              key=f"body.tags[{k}]")
        if "id" not in spec:
            raise ConfigError(f"missing key {w}id", path=path, key=w + "id")
        if not isinstance(spec["id"], int) or isinstance(spec["id"], bool):
            raise ConfigError(f"{w}id must be an integer tag ID (got {spec['id']!r})", path=path,
                              key=w + "id")
        if spec["id"] in {t.tag_id for t in tags}:
            raise ConfigError(f"{w}id: tag {spec['id']} appears twice on the body", path=path,
                              key=w + "id")
        angles = np.radians(_vector(spec, "rotation_deg", w, path, (0.0, 0.0, 0.0)))
        tags.append(TagPlacement(int(spec["id"]), _number(spec, "size_m", w, path),
                            euler_to_matrix(*angles), _vector(spec, "position_m", w, path)))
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
    if "head_m" in table:
        head = _vector(table, "head_m", where, path)
    elif shape is not None:
        head = shape[np.argmax(shape[:, 0])]
    else:
        raise ConfigError("give body.head_m or body.shape_points (for the head)", path=path,
                          key="body.head_m")
    return RigidBody(str(table.get("name", "body")), tuple(tags), head, template, shape)
