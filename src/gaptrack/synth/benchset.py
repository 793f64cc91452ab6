"""Detector benchmark scenes: random tag boards with exact truth, and tag-free frames.

Each image shows several tags of chosen pixel sizes at random in-plane rotations and
tilts (up to ``max_tilt``), moving during the shutter (motion blur), on a mottled
background with dark clutter (rectangles that make false candidates), under uneven light
and vignetting, with Gaussian noise: the conditions of issue 3's acceptance set.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import rotation_about
from gaptrack.synth.render import Quad, Renderer, finish, tag_quad
from gaptrack.synth.scenes import INK_BLACK, PAPER_WHITE
from gaptrack.tags.codebook import TAG_CORNERS, code_list


@dataclass(frozen=True)
class BenchImage:
    """One benchmark frame and its truth.

    Attributes
    ----------
    image : ndarray, shape (H, W), uint8
    tag_ids : ndarray, shape (K,)
    corners : ndarray, shape (K, 4, 2)
        True corners at mid-exposure, docs/conventions.md order (px).
    side_px : ndarray, shape (K,)
        Nominal side length of each tag (px).
    tilt_deg : ndarray, shape (K,)
        Angle between each tag's normal and its viewing ray.
    """

    image: NDArray[np.uint8]
    tag_ids: NDArray[np.int64]
    corners: NDArray[np.float64]
    side_px: NDArray[np.float64]
    tilt_deg: NDArray[np.float64]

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
    quads = [Quad([-0.4, 0.4, 0.0], [0.8, 0.0, 0.0], [0.0, -0.8, 0.0], albedo, 1.0, False)]
    for _ in range(clutter):
        w, h = rng.uniform(0.005, 0.06, 2)
        R = rotation_about("z", rng.uniform(0, np.pi))
        c = np.array([*rng.uniform(-0.25, 0.25, 2), 1e-4])
        origin = c - R @ np.array([w / 2, -h / 2, 0.0])
        quads.append(Quad(origin, w * R[:, 0], -h * R[:, 1],
                          np.full((1, 1), rng.uniform(0.03, 0.3)), 1.0, False))
    return quads


def _tag_pose(rng: np.random.Generator, camera: Camera, side_px: float, max_tilt: float,
              taken: list[tuple[NDArray, float]]):
    """Random pose of a tag above the ground, facing the camera within ``max_tilt``.

    Returns (R, centre, side_m, tilt_deg); the side is chosen so that the tag, seen
    face-on at its distance, would measure ``side_px``. The tag (with its white margin)
    stays above the ground and its image clear of the discs in ``taken`` (centre px,
    radius px), which grows.
    """
    for _ in range(200):
        uv = rng.uniform([0.08 * camera.width, 0.08 * camera.height],
                         [0.92 * camera.width, 0.92 * camera.height])
        ray = camera.R.T @ np.append(camera.pixels_to_rays(uv), 1.0)
        ray /= np.linalg.norm(ray)
        height = rng.uniform(0.01, 0.05)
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
        # keep the whole printed square (with its white margin) above the ground plane
        margin = side_m * 11 / 9 * TAG_CORNERS @ R.T
        if (centre + margin)[:, 2].min() < 0.001:
            continue
        corners = camera.project(centre + side_m * TAG_CORNERS @ R.T)
        radius = 0.8 * side_px * 11 / 9
        clear = all(np.linalg.norm(uv - c) > radius + r for c, r in taken)
        if clear and np.all((corners > 8) & (corners < [camera.width - 9, camera.height - 9])):
            taken.append((uv, radius))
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
) -> Iterator[BenchImage]:
    """Yield benchmark frames; tag sizes cycle through ``side_px``.

    ``blur_px`` is the largest image-space motion of a tag during the exposure (each tag
    moves in a random direction by a uniform fraction of it); BEEtag IDs are drawn from
    ``list_name`` without repetition within an image. With the same ``seed``, frames of
    another ``family`` (see ``FAMILIES``) have the same poses, sizes and background.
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
                       lighting_gradient=gradient)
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
