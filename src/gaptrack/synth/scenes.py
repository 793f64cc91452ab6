"""Scenes of the synthetic studio, as planar quads for :mod:`gaptrack.synth.render`.

All scenes are built in the track frame (docs/conventions.md): origin on the near edge of
the gap on the track centreline at surface height, x toward the far side, z up.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gaptrack.calibration.objects import CalibrationObject
from gaptrack.geometry.rotations import euler_to_matrix
from gaptrack.synth.presets import BodySpec, StudioPreset
from gaptrack.synth.render import Quad, box_quads, tag_quad
from gaptrack.tags.placement import TagPlacement

LIGHT = (0.3, 0.2, 1.0)
"""Direction toward the (dorsal) lamps, track frame."""

_TABLE_ALBEDO = 0.3
PAPER_WHITE, INK_BLACK = 0.92, 0.06
"""Albedo of printed tags: office paper and laser-printer toner."""


def _paper(albedo: float, size: int, rng: np.random.Generator, contrast: float = 0.04):
    """A faintly mottled surface texture (card, sandpaper), shape (size, size)."""
    noise = rng.normal(0.0, 1.0, (size, size))
    kernel = np.ones(3) / 3.0
    for axis in (0, 1):
        noise = np.apply_along_axis(lambda r: np.convolve(r, kernel, mode="same"), axis, noise)
    return np.clip(albedo * (1.0 + contrast * noise / noise.std()), 0.0, 1.0)


def _top(x0: float, x1: float, y0: float, y1: float, z: float, texture) -> Quad:
    """Upward-facing horizontal rectangle with texture rows along -y (seen from above)."""
    return Quad(np.array([x0, y1, z]), np.array([x1 - x0, 0.0, 0.0]),
                np.array([0.0, y0 - y1, 0.0]), texture, _shade((0.0, 0.0, 1.0)), False)


def _printed(quad: Quad) -> Quad:
    """A tag quad with paper-white and ink-black albedo instead of 1 and 0."""
    texture = INK_BLACK + (PAPER_WHITE - INK_BLACK) * quad.texture
    return Quad(quad.origin, quad.axis_u, quad.axis_v, texture, quad.shade, quad.two_sided)


def _shade(normal, ambient: float = 0.35) -> float:
    light = np.asarray(LIGHT) / np.linalg.norm(LIGHT)
    return ambient + (1 - ambient) * max(0.0, float(np.dot(normal, light)))


def track_quads(preset: StudioPreset, gap_length_m: float, *, seed: int = 0) -> list[Quad]:
    """The track: near and far blocks (gap of length L, or a cliff), gap floor, table.

    The near block spans ``x`` in ``[-near_length, 0]``; a finite gap's far block spans
    ``[L, track_length - near_length]`` (at least 0.1 track lengths). The gap floor lies
    at ``z = -D`` and reaches past the far end for a cliff.
    """
    rng = np.random.default_rng(seed)
    half_w = preset.track_width_m / 2
    depth = preset.gap_depth_m
    near_albedo, far_albedo = preset.surface_albedo
    quads: list[Quad] = []
    x_near = -preset.near_length_m
    blocks = [(x_near, 0.0, near_albedo)]
    far_end = preset.track_length_m + x_near  # where the track (or the cliff floor) ends
    if np.isfinite(gap_length_m):
        far_end = max(far_end, gap_length_m + 0.1 * preset.track_length_m)
        blocks.append((gap_length_m, gap_length_m + far_end, far_albedo))
    for x0, x1, albedo in blocks:
        sides = box_quads([(x0 + x1) / 2, 0.0, -depth / 2], [x1 - x0, 2 * half_w, depth],
                          albedo=albedo * 0.8, light_dir=LIGHT)
        quads.extend(sides[:4])  # +-x and +-y walls; the top is textured below
        quads.append(_top(x0, x1, -half_w, half_w, 0.0, _paper(albedo, 256, rng)))
    reach = 3 * preset.track_length_m
    quads.append(_top(x_near - reach, far_end + reach, -reach, reach, -depth,
                      _paper(_TABLE_ALBEDO, 256, rng, contrast=0.06)))
    quads.append(_backdrop(reach, depth))
    return quads


def _backdrop(reach: float, depth: float) -> Quad:
    """A grey wall behind the track (+y side), facing the lateral camera."""
    y = reach / 3
    return Quad(np.array([-reach, y, reach - depth]), np.array([2 * reach, 0.0, 0.0]),
                np.array([0.0, 0.0, -reach]), np.full((1, 1), 0.4), _shade((0.0, -1.0, 0.0)),
                False)


def body_quads(body: BodySpec, R: NDArray, com: NDArray) -> list[Quad]:
    """The body box and its dorsal tag at pose ``(R, com)`` (body to track frame)."""
    quads = box_quads(com, [body.length_m, body.width_m, body.thickness_m], R=R,
                      albedo=body.albedo, light_dir=LIGHT)
    tag_centre = com + R @ np.asarray(body.tag_offset_m)
    quads.append(_printed(tag_quad(body.tag_id, body.tag_size_m, R, tag_centre,
                                   shade=_shade(R[:, 2]))))
    return quads


@dataclass(frozen=True)
class Placement:
    """Rigid placement of an object frame in the track frame: ``X = R @ X_obj + p``."""

    R: NDArray[np.float64]
    p: NDArray[np.float64]

    def apply(self, points: NDArray) -> NDArray:
        return np.asarray(points) @ self.R.T + self.p


def calibration_object_quads(obj: CalibrationObject, placement: Placement) -> list[Quad]:
    """A Lego grid (baseplate, towers, tags) placed in the track frame, on a table."""
    quads: list[Quad] = []
    sink = np.array([0.0, 0.0, 2e-5])  # tower tops sit just below their tags
    for k, tower in enumerate(obj.towers):
        lo, hi = tower.lo, tower.hi - sink
        centre = placement.apply((lo + hi) / 2)
        albedo = obj.albedo if k == 0 else 0.35 + 0.3 * ((k * 7) % 5) / 4
        quads.extend(box_quads(centre, hi - lo, R=placement.R, albedo=albedo, light_dir=LIGHT))
    for tag in obj.tags:
        quads.append(_placed_tag(tag, placement))
    base_z = placement.apply(obj.towers[0].lo)[2] if obj.towers else 0.0
    quads.append(_top(-3.0, 3.0, -3.0, 3.0, base_z - 1e-4, np.full((1, 1), _TABLE_ALBEDO)))
    quads.append(_backdrop(3.0, -base_z))
    return quads


def _placed_tag(tag: TagPlacement, placement: Placement) -> Quad:
    R = placement.R @ tag.R
    centre = placement.apply(tag.centre)
    return _printed(tag_quad(tag.tag_id, tag.size_m, R, centre, shade=_shade(R[:, 2])))


def accuracy_object(spacing_m: float = 0.07, tag_size_m: float = 0.016,
                    ids: Sequence[int] | None = None) -> CalibrationObject:
    """The paper's accuracy check: 9 tags 7 cm apart in a horizontal 3x3 grid.

    Tag (row i, column j) is yawed by ``30 j`` and pitched by ``30 i`` degrees
    (0, 30, 60), about its own centre; the grid is centred on the object origin.
    """
    from gaptrack.tags.codebook import code_list

    ids = list(code_list("robust")[61:70]) if ids is None else list(ids)
    tags = []
    for i in range(3):
        for j in range(3):
            R = euler_to_matrix(np.radians(30 * j), np.radians(30 * i), 0.0)
            centre = np.array([(j - 1) * spacing_m, (i - 1) * spacing_m, 0.0])
            tags.append(TagPlacement(int(ids[3 * i + j]), tag_size_m, R, centre))
    labels = [f"{t.tag_id}:c" for t in tags]
    return CalibrationObject("accuracy-object", labels, np.array([t.centre for t in tags]),
                             tuple(tags))


def tag_board_quads(tags: Sequence[TagPlacement], placement: Placement,
                    board_albedo: float = 0.5) -> list[Quad]:
    """Free-standing tags (any IDs, sizes, poses) above a plain table at z = -0.05 m."""
    quads = [_placed_tag(t, placement) for t in tags]
    quads.append(_top(-3.0, 3.0, -3.0, 3.0, -0.05, np.full((1, 1), board_albedo)))
    return quads
