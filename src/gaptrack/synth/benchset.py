"""Detector benchmark scenes: random tag boards with exact truth, and tag-free frames.

Each :func:`bench_images` frame shows several tags of chosen pixel sizes at random
in-plane rotations and tilts (up to ``max_tilt``), moving during the shutter (motion
blur), on a mottled background with dark clutter (rectangles that make false candidates),
under uneven light and vignetting, with Gaussian noise: the conditions of issue 3's
acceptance set.

:func:`hazard_images` adds the hazards of real footage (issue 18, docs/studio.md): tags
cut at their black border on dark insect-like bodies with legs and antennae, on textured
ground with debris, dim, defocused, some glinting, some crossed by an antenna, some
H.264-compressed, optionally 10 or 12 bits deep. :func:`tag_free_hazard_images` are
their tag-free counterparts for the false-positive count, and :func:`trial_frames` the
frames of a studio gap trial, for speed.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from gaptrack.errors import InputError
from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import rotation_about
from gaptrack.synth.hazards import Hazards, h264_roundtrip
from gaptrack.synth.presets import StudioPreset
from gaptrack.synth.render import Gloss, Quad, Renderer, box_quads, finish, tag_quad
from gaptrack.synth.scenes import INK_BLACK, PAPER_WHITE
from gaptrack.synth.studio import RenderSettings, TrialRender
from gaptrack.synth.trial import TrialSpec
from gaptrack.tags.codebook import TAG_CORNERS, code_list


@dataclass(frozen=True)
class BenchImage:
    """One benchmark frame and its truth.

    Attributes
    ----------
    image : ndarray, shape (H, W), uint8 (uint16 above 8 bits)
    tag_ids : ndarray, shape (K,)
    corners : ndarray, shape (K, 4, 2)
        True corners at mid-exposure, docs/conventions.md order (px).
    side_px : ndarray, shape (K,)
        Nominal side length of each tag (px).
    tilt_deg : ndarray, shape (K,)
        Angle between each tag's normal and its viewing ray.
    occluded : ndarray of bool, shape (K,)
        Tags with something over them (a crossing antenna), to report their recall
        apart from the clear tags'; all False when not given.
    """

    image: NDArray[np.unsignedinteger]
    tag_ids: NDArray[np.int64]
    corners: NDArray[np.float64]
    side_px: NDArray[np.float64]
    tilt_deg: NDArray[np.float64]
    occluded: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        if self.occluded is None:
            object.__setattr__(self, "occluded", np.zeros(len(self.tag_ids), bool))

    @property
    def min_side_px(self) -> NDArray[np.float64]:
        """Shortest projected side of each tag (px), shape (K,): the size that limits reading."""
        return np.linalg.norm(self.corners - np.roll(self.corners, -1, axis=1), axis=2).min(1)


def bench_camera(width: int = 1280, height: int = 1024) -> Camera:
    """The benchmark camera: looking straight down from 0.5 m, mild barrel distortion."""
    return Camera.look_at("bench", [0.0, 0.0, 0.5], [0.0, 0.0, 0.0], width=width,
                          height=height, focal_px=1.6 * width, up=(0.0, 1.0, 0.0),
                          dist=(-0.05, 0.01, 0.0, 0.0, 0.0))


def _background(rng: np.random.Generator, clutter: int) -> list[Quad]:
    """A mottled ground plane at z = 0 with dark clutter rectangles on it."""
    size = 256
    noise = rng.normal(0.0, 1.0, (size, size))
    for axis in (0, 1):
        noise = (noise + np.roll(noise, 1, axis) + np.roll(noise, -1, axis)) / 3
    albedo = np.clip(rng.uniform(0.45, 0.8) * (1 + 0.15 * noise / noise.std()), 0, 1)
    ground = Quad([-0.4, 0.4, 0.0], [0.8, 0.0, 0.0], [0.0, -0.8, 0.0], albedo, 1.0, False)
    return [ground, *_clutter(rng, clutter)]


def _clutter(rng: np.random.Generator, n: int) -> list[Quad]:
    """``n`` dark rectangles (scraps, shadows) lying on the ground plane z = 0."""
    quads = []
    for _ in range(n):
        w, h = rng.uniform(0.005, 0.06, 2)
        R = rotation_about("z", rng.uniform(0, np.pi))
        c = np.array([*rng.uniform(-0.25, 0.25, 2), 1e-4])
        origin = c - R @ np.array([w / 2, -h / 2, 0.0])
        quads.append(Quad(origin, w * R[:, 0], -h * R[:, 1],
                          np.full((1, 1), rng.uniform(0.03, 0.3)), 1.0, False))
    return quads


_MARGIN_SQUARE = TAG_CORNERS * 11 / 9
"""A tag with its one-cell white margin, in tag sides (tag frame)."""


def _tag_pose(rng: np.random.Generator, camera: Camera, side_px: float, max_tilt: float,
              taken: list[tuple[NDArray, float, float]], *,
              extent: NDArray = _MARGIN_SQUARE, reach_px: float | None = None,
              heights: tuple[float, float] = (0.01, 0.05)):
    """Random pose of a tag above the ground, facing the camera within ``max_tilt``.

    Returns (R, centre, side_m, tilt_deg); the side is chosen so that the tag, seen
    face-on at its distance, would measure ``side_px``. The points ``extent`` (tag frame,
    in tag sides; default the tag with its white margin) stay above the ground. Each
    entry of ``taken`` (which grows) is a placed tag's image centre, the radius of its
    disc and the radius of everything around it (``reach_px``, default the disc's): a
    new tag's disc stays clear of the others' reach and its reach of their discs.
    """
    radius = 0.8 * side_px * 11 / 9
    reach = radius if reach_px is None else reach_px
    for _ in range(200):
        uv = rng.uniform([0.08 * camera.width, 0.08 * camera.height],
                         [0.92 * camera.width, 0.92 * camera.height])
        ray = camera.R.T @ np.append(camera.pixels_to_rays(uv), 1.0)
        ray /= np.linalg.norm(ray)
        height = rng.uniform(*heights)
        centre = camera.centre + ray * (camera.centre[2] - height) / -ray[2]
        side_m = side_px * np.linalg.norm(centre - camera.centre) / camera.K[0, 0]
        tilt = np.arccos(rng.uniform(np.cos(max_tilt), 1.0))
        toward = -ray
        helper = np.array([1.0, 0.0, 0.0]) if abs(toward[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(toward, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(toward, e1)
        phi = rng.uniform(0, 2 * np.pi)
        normal = _rodrigues(np.cos(phi) * e1 + np.sin(phi) * e2, tilt) @ toward
        x = np.cross(e2, normal)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(normal, x), normal], axis=1) @ rotation_about(
            "z", rng.uniform(0, 2 * np.pi))
        if (centre + side_m * extent @ R.T)[:, 2].min() < 0.001:
            continue
        corners = camera.project(centre + side_m * TAG_CORNERS @ R.T)
        clear = all(np.linalg.norm(uv - c) > max(radius + r_all, reach + r)
                    for c, r, r_all in taken)
        if clear and np.all((corners > 8) & (corners < [camera.width - 9, camera.height - 9])):
            taken.append((uv, radius, reach))
            return R, centre, side_m, float(np.degrees(tilt))
    raise RuntimeError("could not place a tag inside the image")


def _rodrigues(axis: NDArray, angle: float) -> NDArray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


FAMILIES = ("beetag", "aruco-5x5", "apriltag-36h11")
"""Marker families the benchmark frames can carry (the others for speed comparisons)."""


def _marker_quad(family: str, tag_id: int, side_m: float, R: NDArray, centre: NDArray) -> Quad:
    """A printed marker whose outer black square has side ``side_m``, one white cell around.

    ArUco and AprilTag bit patterns come from OpenCV's dictionaries (they are only used
    to compare detectors at equal marker size).
    """
    if family == "beetag":
        quad = tag_quad(int(tag_id), side_m, R, centre, margin_cells=1)
        cells = quad.texture
    else:
        import cv2

        name = {"aruco-5x5": cv2.aruco.DICT_5X5_1000,
                "apriltag-36h11": cv2.aruco.DICT_APRILTAG_36h11}[family]
        dictionary = cv2.aruco.getPredefinedDictionary(name)
        n = dictionary.markerSize + 2
        marker = cv2.aruco.generateImageMarker(dictionary, int(tag_id), n) / 255.0
        cells = np.pad(marker, 1, constant_values=1.0).astype(np.float32)
        full = side_m * (n + 2) / n
        origin = centre + R @ np.array([-full / 2, full / 2, 0.0])
        quad = Quad(origin, full * R[:, 0], -full * R[:, 1], cells, 1.0, False)
    texture = INK_BLACK + (PAPER_WHITE - INK_BLACK) * cells
    return Quad(quad.origin, quad.axis_u, quad.axis_v, texture, quad.shade, quad.two_sided)


def bench_images(
    n_images: int,
    side_px: Sequence[float],
    *,
    tags_per_image: int = 6,
    max_tilt_deg: float = 60.0,
    noise_sigma: float = 3.0,
    blur_px: float = 1.5,
    vignetting: float = 0.3,
    clutter: int = 15,
    supersample: int = 3,
    width: int = 1280,
    height: int = 1024,
    list_name: str = "master",
    family: str = "beetag",
    seed: int = 0,
    bit_depth: int = 8,
) -> Iterator[BenchImage]:
    """Yield benchmark frames; tag sizes cycle through ``side_px``.

    ``blur_px`` is the largest image-space motion of a tag during the exposure (each tag
    moves in a random direction by a uniform fraction of it); BEEtag IDs are drawn from
    ``list_name`` without repetition within an image. With the same ``seed``, frames of
    another ``family`` (see ``FAMILIES``) have the same poses, sizes and background.
    ``bit_depth`` above 8 gives uint16 frames (noise stays in 8-bit grey levels).
    """
    rng = np.random.default_rng(seed)
    camera = bench_camera(width, height)
    ids_pool = code_list(list_name) if family == "beetag" else np.arange(1, 500)
    k = 0
    for _ in range(n_images):
        renderer = Renderer(camera, _background(rng, clutter), supersample=supersample)
        ids = rng.choice(ids_pool, tags_per_image, replace=False)
        samples: list[list[Quad]] = [[] for _ in range(4)]
        truth, sides, tilts, taken = [], [], [], []
        for tag_id in ids:
            px = float(side_px[k % len(side_px)])
            k += 1
            R, centre, side_m, tilt = _tag_pose(rng, camera, px, np.radians(max_tilt_deg), taken)
            direction = rng.normal(size=2)
            direction = np.append(direction / np.linalg.norm(direction), 0.0)
            motion_m = rng.uniform(0, blur_px) * side_m / px * direction
            for j, f in enumerate(np.linspace(-0.5, 0.5, 4)):
                samples[j].append(_marker_quad(family, int(tag_id), side_m, R,
                                               centre + f * motion_m))
            truth.append(camera.project(centre + side_m * TAG_CORNERS @ R.T))
            sides.append(px)
            tilts.append(tilt)
        radiance = renderer.render(samples)
        gradient = uneven_light(rng, width, height)
        image = finish(radiance, rng=rng, noise_sigma=noise_sigma, vignetting=vignetting,
                       lighting_gradient=gradient, bit_depth=bit_depth)
        yield BenchImage(image, ids.astype(np.int64), np.array(truth), np.array(sides),
                         np.array(tilts))


def uneven_light(rng: np.random.Generator, width: int, height: int) -> NDArray:
    """A smooth multiplicative light field between about 0.6 and 1.1 (lamp falloff)."""
    v, u = np.mgrid[0:height, 0:width].astype(float)
    cu, cv = rng.uniform(0, width), rng.uniform(0, height)
    r2 = ((u - cu) ** 2 + (v - cv) ** 2) / (width**2 + height**2)
    return 1.1 - 0.5 * np.clip(r2 / rng.uniform(0.3, 0.8), 0, 1)


def tag_free_images(n_images: int, *, width: int = 1280, height: int = 1024,
                    noise_sigma: float = 3.0, seed: int = 1) -> Iterator[NDArray[np.uint8]]:
    """Frames with clutter, texture and light but no tag (for the false-positive count).

    A few backgrounds are rendered and reused with fresh noise, shifts and light, so ten
    thousand frames stay cheap.
    """
    rng = np.random.default_rng(seed)
    camera = bench_camera(width, height)
    bases = [Renderer(camera, _background(rng, 40), supersample=1).static_image
             for _ in range(5)]
    for i in range(n_images):
        base = np.roll(bases[i % len(bases)], tuple(rng.integers(-200, 200, 2)), axis=(0, 1))
        yield finish(base, rng=rng, noise_sigma=noise_sigma, vignetting=0.3,
                     lighting_gradient=uneven_light(rng, width, height))


def _dim_light(rng: np.random.Generator, width: int, height: int) -> NDArray:
    """A milder light field than :func:`uneven_light`, 0.85 to 1: the white level holds."""
    return 1.0 - 0.3 * (1.1 - uneven_light(rng, width, height))


def _textured_ground(rng: np.random.Generator, size: int = 1024,
                     extent_m: float = 0.4) -> Quad:
    """Card or sandpaper at z = 0: grain, mottling and blotches, with dark debris specks.

    ``size`` texels over ``extent_m``: 0.4 mm texels, about 1.6 px from the bench camera.
    """
    import cv2

    base = rng.uniform(0.35, 0.7)
    grain = rng.normal(0.0, 1.0, (size, size))
    mottle, blotch = (cv2.resize(rng.normal(0.0, 1.0, (size // f, size // f)), (size, size),
                                 interpolation=cv2.INTER_CUBIC) for f in (8, 64))
    albedo = base * (1.0 + 0.10 * grain + 0.12 * mottle / mottle.std()
                     + 0.15 * blotch / blotch.std())
    rows, cols = np.mgrid[-12:13, -12:13]
    for _ in range(int(rng.integers(150, 400))):
        r = rng.uniform(0.7, 4.0)
        stretch, angle = rng.uniform(1.0, 3.0), rng.uniform(0.0, np.pi)
        a = cols * np.cos(angle) + rows * np.sin(angle)
        b = rows * np.cos(angle) - cols * np.sin(angle)
        speck = (a / (r * stretch)) ** 2 + (b / r) ** 2 <= 1.0
        i, j = rng.integers(12, size - 12, 2)
        patch = albedo[i - 12: i + 13, j - 12: j + 13]
        patch[speck] = rng.uniform(0.03, 0.25)
    half = extent_m / 2
    return Quad([-half, half, 0.0], [extent_m, 0.0, 0.0], [0.0, -extent_m, 0.0],
                np.clip(albedo, 0.0, 1.0), 1.0, False)


_UNIT_BOX = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
"""The corners of a unit cube centred on the origin."""


@dataclass(frozen=True)
class _Insect:
    """An insect-like body in its tag's frame, in tag sides (tag centre at the origin).

    The head is toward tag-frame +x; the back lies 0.01 sides under the tag plane.
    ``boxes`` are (centre, size) of the abdomen-thorax, the wide middle under the tag and
    the head; ``bars`` are (start, end, width) of the legs and the two antennae (the
    last two bars).
    """

    boxes: tuple[tuple[NDArray, NDArray], ...]
    bars: tuple[tuple[NDArray, NDArray, float], ...]

    @property
    def extent(self) -> NDArray[np.float64]:
        """Box corners and bar ends (k, 3): what must stay above the ground."""
        corners = [c + size * _UNIT_BOX for c, size in self.boxes]
        return np.vstack([*corners, *(np.stack([a, b]) for a, b, _ in self.bars)])

    @property
    def reach(self) -> float:
        """Largest distance (tag sides) of any part from the tag centre, in the tag plane."""
        return float(np.linalg.norm(self.extent[:, :2], axis=1).max())


def _insect(rng: np.random.Generator) -> _Insect:
    """Random insect proportions: 2.2-3 tag sides long, 1.3-1.6 wide (a cockroach ~3 x 1.4)."""
    L, W, T = rng.uniform(2.2, 3.0), rng.uniform(1.3, 1.6), rng.uniform(0.35, 0.5)
    top = -0.01
    boxes = (
        (np.array([-0.1 * L, 0.0, top - T / 2]), np.array([L, 0.7 * W, T])),
        (np.array([0.0, 0.0, top - T / 2]), np.array([0.55 * L, W, T])),
        (np.array([0.47 * L, 0.0, top - 0.35 * T]), np.array([0.14 * L, 0.45 * W, 0.7 * T])),
    )
    bars = []
    for side in (-1.0, 1.0):
        for x, angles in ((0.22 * L, (35, 60)), (0.0, (80, 100)), (-0.22 * L, (115, 145))):
            theta = np.radians(rng.uniform(*angles))
            start = np.array([x, side * 0.3 * W, top - 0.3 * T])
            along = np.array([np.cos(theta), side * np.sin(theta), 0.0])
            bars.append((start, start + rng.uniform(0.5, 0.9) * W * along,
                         rng.uniform(0.06, 0.1)))
    for side in (-1.0, 1.0):
        theta = np.radians(rng.uniform(15, 50))
        start = np.array([0.54 * L, side * 0.1 * W, top])
        along = np.array([np.cos(theta), side * np.sin(theta), 0.0])
        bars.append((start, start + rng.uniform(0.3, 0.5) * L * along, rng.uniform(0.03, 0.05)))
    return _Insect(boxes, tuple(bars))


def _crossing_antenna(rng: np.random.Generator, insect: _Insect) -> _Insect:
    """The insect with one antenna swept back across its tag, 0.03 sides above it.

    The antenna runs from its base on the head through a random point of the tag's
    central 70 % and ends 1.15-1.5 times that distance away, so it crosses part of the
    tag (it stays within the insect's reach).
    """
    k = len(insect.bars) - 2 + int(rng.integers(0, 2))
    start = insect.bars[k][0] + [0.0, 0.0, 0.04]
    target = np.array([*rng.uniform(-0.35, 0.35, 2), 0.03])
    end = start + rng.uniform(1.15, 1.5) * (target - start)
    bars = list(insect.bars)
    bars[k] = (start, end, rng.uniform(0.04, 0.09))
    return _Insect(insect.boxes, tuple(bars))


def _insect_quads(insect: _Insect, side_m: float, R: NDArray, centre: NDArray,
                  albedo: float) -> list[Quad]:
    """The insect's boxes (lit from above) and bars (two-sided), placed at ``(R, centre)``."""
    quads = []
    for c, size in insect.boxes:
        quads.extend(box_quads(centre + side_m * R @ c, side_m * size, R=R, albedo=albedo,
                               light_dir=(0.3, 0.2, 1.0)))
    for start, end, width in insect.bars:
        along = R @ (end - start) * side_m
        across = np.cross(R[:, 2], along)
        across *= width * side_m / np.linalg.norm(across)
        quads.append(Quad(centre + side_m * R @ start - across / 2, along, across,
                          np.full((1, 1), 0.8 * albedo), 1.0, True))
    return quads


def _glint(rng: np.random.Generator, camera: Camera, tag: Quad) -> Gloss | None:
    """A highlight on ``tag`` from a lamp where its domed face mirrors it into the camera.

    A point of the tag and a bend are drawn; the lamp sits 0.6 m from that point along
    the mirror image of the viewing ray about the bent normal there, so the spot peaks
    on it. None if that lamp would be below 12 degrees of elevation (no such lamp).
    """
    a, b = rng.uniform(0.15, 0.85, 2)
    bend = np.radians(rng.uniform(10.0, 25.0))
    strength = rng.uniform(0.3, 2.5) * PAPER_WHITE
    shininess = rng.uniform(60.0, 300.0)
    point = tag.origin + a * tag.axis_u + b * tag.axis_v
    unit_u = tag.axis_u / np.linalg.norm(tag.axis_u)
    unit_v = tag.axis_v / np.linalg.norm(tag.axis_v)
    normal = tag.front_normal + np.tan(bend) * ((2 * a - 1) * unit_u + (2 * b - 1) * unit_v)
    normal /= np.linalg.norm(normal)
    view = camera.centre - point
    view /= np.linalg.norm(view)
    mirror = 2.0 * (normal @ view) * normal - view
    if mirror[2] < np.sin(np.radians(12.0)):
        return None
    return Gloss(strength, shininess, point + 0.6 * mirror, bend)


def _printed_tag(tag_id: int, side_m: float, R: NDArray, centre: NDArray, margin_cells: int,
                 gloss: Gloss | None) -> Quad:
    """A BEEtag in paper-white and ink-black albedo, with ``margin_cells`` of white."""
    quad = tag_quad(tag_id, side_m, R, centre, margin_cells=margin_cells)
    texture = INK_BLACK + (PAPER_WHITE - INK_BLACK) * quad.texture
    return Quad(quad.origin, quad.axis_u, quad.axis_v, texture, 1.0, False, gloss)


def _check_ranges(white_level: tuple[float, float], blur_sigma_px: tuple[float, float],
                  body_albedo: tuple[float, float]) -> None:
    """Refuse hazard ranges that are not (low, high) within their bounds."""
    for name, bounds, hi in (("white_level", white_level, 255.0),
                             ("blur_sigma_px", blur_sigma_px, 10.0),
                             ("body_albedo", body_albedo, 1.0)):
        if not 0.0 <= bounds[0] <= bounds[1] <= hi:
            raise InputError(f"{name} must be a range (low, high) within [0, {hi}], "
                             f"got {bounds}")


def hazard_images(
    n_images: int,
    side_px: Sequence[float],
    *,
    seed: int = 0,
    bit_depth: int = 8,
    tags_per_image: int = 6,
    max_tilt_deg: float = 60.0,
    white_level: tuple[float, float] = (60.0, 110.0),
    blur_sigma_px: tuple[float, float] = (0.5, 1.5),
    body_albedo: tuple[float, float] = (0.05, 0.2),
    tag_margin_cells: int = 0,
    specular_fraction: float = 0.3,
    crossed_fraction: float = 0.25,
    h264_fraction: float | None = None,
    crf: int = 28,
    noise_sigma: float = 2.0,
    motion_px: float = 1.5,
    vignetting: float = 0.15,
    supersample: int = 3,
    width: int = 1280,
    height: int = 1024,
    list_name: str = "master",
) -> Iterator[BenchImage]:
    """Yield benchmark frames with the hazards of real footage; sizes cycle through ``side_px``.

    Each tag is glued, cut at its black border (``tag_margin_cells``), on the back of a
    dark insect-like body (box abdomen, wide middle and head, six legs, two antennae;
    albedo drawn from ``body_albedo``), at a random height, tilt (up to ``max_tilt_deg``)
    and in-plane rotation, moving up to ``motion_px`` during the shutter; the largest are
    placed first. The ground is textured card with dark debris and scraps. Per frame the
    exposure records paper white facing the camera at a level drawn from ``white_level``
    (8-bit scale, where the mild light field is brightest), the defocus blur sigma is
    drawn from ``blur_sigma_px``, and with probability ``h264_fraction`` (default 0.25 on
    8 bits, 0 deeper: H.264 is 8-bit here) the frame is the last of a three-frame H.264
    clip at ``crf`` (a predicted frame, as in a video; the earlier two differ only in
    noise). Per tag, with probability ``specular_fraction`` a lamp glints on it
    (:func:`_glint`; strength 0.3-2.5 times paper white, so some spots saturate) and
    with probability ``crossed_fraction`` an antenna crosses part of it (``occluded``).

    The poses, IDs, bodies and ground depend only on ``seed``, and each hazard choice
    draws from a stream of its own (:func:`_hazard_rng`), so two calls that differ only
    in the hazard arguments give the same truth (hazards never move it) and the same
    draws of the hazards they share. Glints need a lamp above the horizon: tags tilted
    far from the camera get none, so about half of the ``specular_fraction`` glint.
    """
    _check_ranges(white_level, blur_sigma_px, body_albedo)
    for name, value in (("specular_fraction", specular_fraction),
                        ("crossed_fraction", crossed_fraction),
                        ("h264_fraction", 0.0 if h264_fraction is None else h264_fraction)):
        if not 0.0 <= value <= 1.0:
            raise InputError(f"{name} must be in [0, 1], got {value}")
    if h264_fraction is None:
        h264_fraction = 0.25 if bit_depth <= 8 else 0.0
    elif h264_fraction > 0.0 and bit_depth > 8:
        raise InputError("H.264 frames are 8-bit: give h264_fraction=0 with bit_depth > 8")
    geo = np.random.default_rng(seed)
    camera = bench_camera(width, height)
    ids_pool = code_list(list_name)
    k = 0
    for n in range(n_images):
        renderer = Renderer(camera, [_textured_ground(geo), *_clutter(geo, 8)],
                            supersample=supersample)
        ids = geo.choice(ids_pool, tags_per_image, replace=False)
        sizes = sorted((float(side_px[(k + i) % len(side_px)]) for i in range(len(ids))),
                       reverse=True)
        k += len(ids)
        samples: list[list[Quad]] = [[] for _ in range(4)]
        truth, tilts, occluded, taken = [], [], [], []
        for t, (tag_id, px) in enumerate(zip(ids, sizes, strict=True)):
            insect = _insect(geo)
            R, centre, side_m, tilt = _tag_pose(
                geo, camera, px, np.radians(max_tilt_deg), taken, extent=insect.extent,
                reach_px=1.1 * px * insect.reach, heights=(0.01, 0.12))
            direction = geo.normal(size=2)
            direction = np.append(direction / np.linalg.norm(direction), 0.0)
            motion_m = geo.uniform(0, motion_px) * side_m / px * direction
            albedo = _hazard_rng(seed, n, "albedo", t).uniform(*body_albedo)
            tag = _printed_tag(int(tag_id), side_m, R, centre, tag_margin_cells, None)
            glint = _hazard_rng(seed, n, "glint", t)
            gloss = _glint(glint, camera, tag) if glint.uniform() < specular_fraction else None
            crossing = _hazard_rng(seed, n, "crossing", t)
            crossed = bool(crossing.uniform() < crossed_fraction)
            if crossed:
                insect = _crossing_antenna(crossing, insect)
            for j, f in enumerate(np.linspace(-0.5, 0.5, 4)):
                at = centre + f * motion_m
                samples[j].extend(_insect_quads(insect, side_m, R, at, albedo))
                samples[j].append(_printed_tag(int(tag_id), side_m, R, at, tag_margin_cells,
                                               gloss))
            truth.append(camera.project(centre + side_m * TAG_CORNERS @ R.T))
            tilts.append(tilt)
            occluded.append(crossed)
        radiance = renderer.render(samples)
        gain = _hazard_rng(seed, n, "white").uniform(*white_level) / (255.0 * PAPER_WHITE)
        sigma = _hazard_rng(seed, n, "blur").uniform(*blur_sigma_px)
        light = _dim_light(_hazard_rng(seed, n, "light"), width, height)
        takes = 3 if _hazard_rng(seed, n, "h264").uniform() < h264_fraction else 1
        noise = _hazard_rng(seed, n, "noise")
        frames = [finish(radiance, rng=noise, noise_sigma=noise_sigma, vignetting=vignetting,
                         gain=gain, lighting_gradient=light, bit_depth=bit_depth,
                         blur_sigma=sigma) for _ in range(takes)]
        image = h264_roundtrip(frames, crf=crf)[-1] if takes > 1 else frames[0]
        yield BenchImage(image, ids.astype(np.int64), np.array(truth), np.array(sizes),
                         np.array(tilts), np.array(occluded))


_HAZARD_DRAWS = ("albedo", "glint", "crossing", "white", "blur", "light", "h264", "noise")


def _hazard_rng(seed: int, image: int, draw: str, tag: int = 0) -> np.random.Generator:
    """The stream of one hazard choice (``_HAZARD_DRAWS``) for one image (and tag).

    Every choice has its own stream, apart from the geometry's, so switching one hazard
    or changing its range leaves the truth and the other hazards as they were.
    """
    return np.random.default_rng([seed, 18, image, tag, _HAZARD_DRAWS.index(draw)])


def _insect_on_ground(rng: np.random.Generator, side_px: float, focal_px: float,
                      albedo: float) -> list[Quad]:
    """A tag-free insect resting on the ground, scaled to a tag of ``side_px`` at 0.5 m."""
    side_m = side_px * 0.5 / focal_px
    R = (rotation_about("z", rng.uniform(0, 2 * np.pi))
         @ rotation_about("y", np.radians(rng.uniform(-15, 15)))
         @ rotation_about("x", np.radians(rng.uniform(-10, 10))))
    insect = _insect(rng)
    centre = np.array([rng.uniform(-0.17, 0.17), rng.uniform(-0.14, 0.14), 0.0])
    centre[2] = 1e-4 - (side_m * insect.extent @ R.T)[:, 2].min()
    return _insect_quads(insect, side_m, R, centre, albedo)


def tag_free_hazard_images(
    n_images: int,
    *,
    width: int = 1280,
    height: int = 1024,
    insects: int = 10,
    white_level: tuple[float, float] = (60.0, 110.0),
    blur_sigma_px: tuple[float, float] = (0.5, 1.5),
    body_albedo: tuple[float, float] = (0.05, 0.2),
    noise_sigma: float = 2.0,
    vignetting: float = 0.15,
    bit_depth: int = 8,
    seed: int = 1,
) -> Iterator[NDArray[np.unsignedinteger]]:
    """Tag-free frames with the hazard scenes' clutter, for the false-positive count.

    Textured ground with debris and scraps, and ``insects`` dark insect-like bodies with
    legs and antennae (the size of 14-80 px tags), but no tag; dim and defocused as
    :func:`hazard_images` (no H.264). Five backgrounds are rendered, each blurred with
    its own sigma, and reused with shifts, a fresh exposure, light and noise, so ten
    thousand frames stay cheap.
    """
    _check_ranges(white_level, blur_sigma_px, body_albedo)
    rng = np.random.default_rng(seed)
    camera = bench_camera(width, height)
    bases = []
    for _ in range(5):
        quads = [_textured_ground(rng), *_clutter(rng, 8)]
        for _ in range(insects):
            quads.extend(_insect_on_ground(rng, rng.uniform(14, 80), camera.K[0, 0],
                                           rng.uniform(*body_albedo)))
        radiance = Renderer(camera, quads, supersample=1).static_image
        bases.append(ndimage.gaussian_filter(radiance, rng.uniform(*blur_sigma_px),
                                             mode="nearest"))
    for i in range(n_images):
        base = np.roll(bases[i % len(bases)], tuple(rng.integers(-200, 200, 2)), axis=(0, 1))
        gain = rng.uniform(*white_level) / (255.0 * PAPER_WHITE)
        yield finish(base, rng=rng, noise_sigma=noise_sigma, vignetting=vignetting, gain=gain,
                     lighting_gradient=_dim_light(rng, width, height), bit_depth=bit_depth)


def trial_frames(
    preset: StudioPreset,
    n_frames: int = 50,
    *,
    hazards: Hazards | None = None,
    spec: TrialSpec | None = None,
    supersample: int = 2,
    seed: int = 0,
) -> Iterator[dict[str, NDArray[np.uint8]]]:
    """Frames of a studio gap trial rendered in memory, for speed benchmarks.

    Each item maps the preset's three camera names to that frame's uint8 image:
    textured track and table (no track markers), the moving body with its tag, as the
    studio's videos show them before H.264 (``hazards.crf`` does not apply; hazards
    default to the preset's). The default trial runs at the preset's speed and 10 degrees
    of pitch over a gap of 0.8 body lengths, reaching the edge half-way through.
    """
    if spec is None:
        spec = TrialSpec(0.8 * preset.body.length_m, preset.speed_m_s, np.radians(10.0),
                         n_frames=n_frames, encounter_fraction=0.5)
    elif spec.n_frames != n_frames:
        raise InputError(f"spec has {spec.n_frames} frames, not n_frames = {n_frames}")
    cameras = preset.cameras()
    # no track markers: the frames the benchmarks of docs/benchmarks.md were measured on
    settings = RenderSettings(supersample=supersample, seed=seed, hazards=hazards,
                              track_markers=False)
    for images, _ in TrialRender(preset, spec, cameras, settings).frames():
        yield {c.name: image for c, image in zip(cameras, images, strict=True)}
