"""Scenes of the synthetic studio, as planar quads for :mod:`gaptrack.synth.render`.

All scenes are built in the track frame (docs/conventions.md): origin on the near edge of
the gap on the track centreline at surface height, x toward the far side, z up.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gaptrack.calibration.objects import CalibrationObject
from gaptrack.config import TrackMarker
from gaptrack.geometry.rotations import euler_to_matrix
from gaptrack.synth.hazards import Hazards
from gaptrack.synth.presets import BodySpec, StudioPreset, TagSpec
from gaptrack.synth.render import Gloss, Quad, box_quads, tag_quad
from gaptrack.tags.placement import TagPlacement

LIGHT = (0.3, 0.2, 1.0)
"""Direction toward the (dorsal) lamps, track frame."""

_TABLE_ALBEDO = 0.3
PAPER_WHITE, INK_BLACK = 0.92, 0.06
"""Albedo of printed tags: office paper and laser-printer toner."""

ANTENNA_ALBEDO = 0.08
"""Albedo of the hazard antenna (dark brown cuticle)."""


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


FLAT_WHITE = PAPER_WHITE * _shade((0.0, 0.0, 1.0))
"""Radiance of paper white lying flat under the lamps: what ``Hazards.white_level`` sets."""


def lamp_position(preset: StudioPreset) -> NDArray[np.float64]:
    """The dorsal lamp as a point (for highlights): along ``LIGHT`` from the track origin,
    as far as the cameras are."""
    return preset.camera_distance_m * np.asarray(LIGHT) / np.linalg.norm(LIGHT)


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


MARKER_IDS = (30991, 31432, 32030, 32330, 32410, 32560)
"""Tags of the studio's track markers: the last six of the ``robust`` list (the grids and
the accuracy object use the first 70)."""


def track_markers(preset: StudioPreset) -> tuple[TrackMarker, ...]:
    """The BEEtags the studio sticks on the track surfaces, for ``gaptrack track locate``.

    Four on the near surface (7 % and 30 % of the view scale before the edge, 23 % either
    side of the centreline, clear of the body's path) and two on the far surface (5 %
    beyond its edge), each 4 % of the view scale wide; yawed by a few degrees, as stuck by
    hand.
    """
    s = preset.view_scale_m
    spots = [("near", -0.07, 0.23), ("near", -0.07, -0.23), ("near", -0.30, 0.23),
             ("near", -0.30, -0.23), ("far", 0.05, 0.23), ("far", 0.05, -0.23)]
    return tuple(TrackMarker(tag_id, 0.04 * s, surface, np.array([x * s, y * s]),
                             np.radians(3.0 * (k - 2)))
                 for k, (tag_id, (surface, x, y)) in enumerate(zip(MARKER_IDS, spots,
                                                                   strict=True)))


def marker_quads(markers: Sequence[TrackMarker], gap_length_m: float) -> list[Quad]:
    """The markers lying on the track surfaces (far ones only beside a finite gap)."""
    quads = []
    for marker in markers:
        if marker.surface == "far" and not np.isfinite(gap_length_m):
            continue
        x = marker.offset[0] + (gap_length_m if marker.surface == "far" else 0.0)
        R = euler_to_matrix(marker.yaw, 0.0, 0.0)
        centre = np.array([x, marker.offset[1], 2e-5])  # just above the surface
        quads.append(_printed(tag_quad(marker.tag_id, marker.side_m, R, centre,
                                       shade=_shade((0.0, 0.0, 1.0)))))
    return quads


def _backdrop(reach: float, depth: float) -> Quad:
    """A grey wall behind the track (+y side), facing the lateral camera."""
    y = reach / 3
    return Quad(np.array([-reach, y, reach - depth]), np.array([2 * reach, 0.0, 0.0]),
                np.array([0.0, 0.0, -reach]), np.full((1, 1), 0.4), _shade((0.0, -1.0, 0.0)),
                False)


TAG_STANDOFF_M = 5e-4
"""How far the tail's box faces lie inside the planes of the tags stuck on them."""


def tag_poses(body: BodySpec, R: NDArray, com: NDArray, tail_angle: ArrayLike | None = None
              ) -> list[tuple[TagSpec, NDArray, NDArray]]:
    """World pose of every tag of a body: body tags first, then the tail's.

    Parameters
    ----------
    R, com : ndarray, shapes (..., 3, 3) and (..., 3)
        Body-to-track pose.
    tail_angle : array_like, shape (...), optional
        Tail angle (rad) of a body with a tail; default: its rest angle.

    Returns
    -------
    list of (TagSpec, ndarray (..., 3, 3), ndarray (..., 3))
        Each tag with its tag-to-track rotation and centre: for a tail tag
        ``R_tag = R R_rel R_tag_in_segment`` and ``centre = com + R (hinge + R_rel p)``.
    """
    R, com = np.asarray(R, dtype=float), np.asarray(com, dtype=float)
    poses = [(tag, R @ tag.R, com + R @ np.asarray(tag.position_m)) for tag in body.tags]
    if body.tail is not None:
        R_rel = body.tail.rotation(body.tail.rest if tail_angle is None else tail_angle)
        hinge = np.asarray(body.tail.hinge_m)
        for tag in body.tail.tags:
            in_body = hinge + R_rel @ np.asarray(tag.position_m)
            poses.append((tag, R @ R_rel @ tag.R, com + (R @ in_body[..., None])[..., 0]))
    return poses


def body_quads(preset: StudioPreset, R: NDArray, com: NDArray, *,
               hazards: Hazards | None = None, stride_phase: float = 0.0,
               tail_angle: float | None = None) -> list[Quad]:
    """The body box, its tags, any tail and any hazard antenna at pose ``(R, com)``.

    ``(R, com)`` is the body-to-track pose; ``hazards`` default to the preset's. The
    quads are the box's six faces, the dorsal tag (index 6), the further body tags, for a
    body with a tail (at ``tail_angle``, rad; default: at rest) its box and tags, and last
    the antenna (``hazards.antenna``), whose angle follows ``stride_phase`` (radians,
    :func:`antenna_quad`).
    """
    body = preset.body
    hz = preset.hazards if hazards is None else hazards
    albedo = body.albedo if hz.body_albedo is None else hz.body_albedo
    quads = box_quads(com, [body.length_m, body.width_m, body.thickness_m], R=R,
                      albedo=albedo, light_dir=LIGHT)
    gloss = (Gloss(hz.specular * PAPER_WHITE, hz.shininess, lamp_position(preset),
                   np.radians(hz.bend_deg)) if hz.specular > 0.0 else None)
    tags = [_printed(tag_quad(tag.tag_id, tag.size_m, R_tag, centre,
                              margin_cells=hz.tag_margin_cells, shade=_shade(R_tag[:, 2])))
            for tag, R_tag, centre in tag_poses(body, R, com, tail_angle)]
    tags = [replace(tag, gloss=gloss) for tag in tags] if gloss is not None else tags
    n_body = len(body.tags)
    quads.extend(tags[:n_body])
    if body.tail is not None:
        tail = body.tail
        R_tail = R @ tail.rotation(tail.rest if tail_angle is None else tail_angle)
        length = tail.length_m - TAG_STANDOFF_M
        centre = com + R @ np.asarray(tail.hinge_m) + R_tail @ np.array([-length / 2, 0, 0])
        quads.extend(box_quads(centre, [length, tail.width_m,
                                        tail.thickness_m - 2 * TAG_STANDOFF_M],
                               R=R_tail, albedo=albedo, light_dir=LIGHT))
        quads.extend(tags[n_body:])
    if hz.antenna:
        quads.append(antenna_quad(preset, R, com, stride_phase))
    return quads


def antenna_quad(preset: StudioPreset, R: NDArray, com: NDArray, stride_phase: float) -> Quad:
    """A thin dark bar hinged at the head, swinging over the front of the tag.

    In the body frame it starts at the head ``(length / 2, 0)``, 3 % of a tag side above
    the tag plane, runs back at ``135 + 40 sin(stride_phase)`` degrees from +x for 0.8
    body lengths and is 5 % of a tag side wide: it crosses the tag's front-left corner
    for about a third of the stride (the animal; a fifth for the robot's larger body).
    """
    body = preset.body
    psi = np.radians(135.0 + 40.0 * np.sin(stride_phase))
    along = np.array([np.cos(psi), np.sin(psi), 0.0])
    across = np.array([-np.sin(psi), np.cos(psi), 0.0])
    width = 0.05 * body.tag_size_m
    hinge = np.array([body.length_m / 2, 0.0, body.tag_offset_m[2] + 0.03 * body.tag_size_m])
    origin = com + R @ (hinge - width / 2 * across)
    return Quad(origin, 0.8 * body.length_m * R @ along, width * R @ across,
                np.full((1, 1), ANTENNA_ALBEDO), _shade(R[:, 2]), True)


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
    sink = 2e-5  # tower faces sit just inside their tags (tops and sides)
    for k, tower in enumerate(obj.towers):
        lo, hi = tower.lo + np.array([sink, sink, 0.0]), tower.hi - sink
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
