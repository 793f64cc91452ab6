"""The hazards of real footage change the studio's images as documented, never the truth."""

from __future__ import annotations

import tomllib
from dataclasses import fields, replace

import av
import cv2
import numpy as np
import pandas as pd
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from gaptrack.cli import app
from gaptrack.errors import ConfigError, InputError
from gaptrack.geometry import Camera
from gaptrack.io.cameras import read_cameras
from gaptrack.synth.benchset import (
    bench_images,
    hazard_images,
    tag_free_hazard_images,
    trial_frames,
)
from gaptrack.synth.hazards import Hazards, h264_roundtrip
from gaptrack.synth.presets import ANIMAL, ROBOT
from gaptrack.synth.render import Gloss, Quad, Renderer, finish
from gaptrack.synth.scenes import FLAT_WHITE, PAPER_WHITE, antenna_quad, body_quads
from gaptrack.synth.studio import RenderSettings, project_tag
from gaptrack.tags.codebook import TAG_CORNERS, tag_image

SMALL = dict(width=480, height=384, tags_per_image=2, supersample=2, max_tilt_deg=30.0)
"""Small, mildly tilted hazard frames: every code cell stays a few pixels wide."""


def _down_camera(width: int = 200, height: int = 160, focal: float = 800.0) -> Camera:
    return Camera.look_at("down", [0.0, 0.0, 0.3], [0.0, 0.0, 0.0], width=width,
                          height=height, focal_px=focal, up=(0.0, 1.0, 0.0))


def _sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear grey values of ``image`` at pixel positions ``uv`` (N, 2)."""
    return ndimage.map_coordinates(np.asarray(image, float), [uv[:, 1], uv[:, 0]], order=1)


def _beside_edges(corners: np.ndarray, offset_px: float) -> np.ndarray:
    """Points ``offset_px`` outside (negative: inside) the midpoints of a tag's four edges."""
    mid = (corners + np.roll(corners, -1, axis=0)) / 2
    out = mid - corners.mean(axis=0)
    return mid + offset_px * out / np.linalg.norm(out, axis=1, keepdims=True)


def _cells(image: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Grey values at the centres of a tag's 9 x 9 cells, through the corners' homography."""
    square = np.float32([[0, 0], [9, 0], [9, 9], [0, 9]])
    H = cv2.getPerspectiveTransform(square, corners.astype(np.float32))
    rows, cols = np.mgrid[0:9, 0:9] + 0.5
    uv = cv2.perspectiveTransform(np.float32([np.c_[cols.ravel(), rows.ravel()]]), H)[0]
    return _sample(image, uv).reshape(9, 9)


def _body_render(hazards: Hazards):
    """Radiance of the animal body lying flat under a camera, and its tag's true corners."""
    camera = _down_camera()
    R, com = np.eye(3), np.zeros(3)
    quads = body_quads(ANIMAL, R, com, hazards=hazards)
    radiance = Renderer(camera, [], supersample=4).render([quads])
    centre = com + np.asarray(ANIMAL.body.tag_offset_m)
    return radiance, project_tag(camera, R, centre, ANIMAL.body.tag_size_m)[:4]


def test_none_is_todays_clean_studio_and_realistic_the_papers_case():
    # the animal preset is the paper's case (a cut tag on a dark insect); the robot's
    # tag has its white margin on a light chassis
    assert Hazards.none() == Hazards() == ROBOT.hazards
    assert ANIMAL.hazards == RenderSettings().resolved(ANIMAL).hazards == Hazards.realistic()
    assert RenderSettings().effective_gain == 1.0
    clean = Hazards.none()
    assert (clean.tag_margin_cells, clean.body_albedo, clean.white_level) == (1, None, None)
    assert (clean.blur_sigma_px, clean.specular, clean.antenna, clean.crf) == (0, 0, False, 18)
    real = Hazards.realistic()
    assert real.tag_margin_cells == 0 and 0.05 <= real.body_albedo <= 0.2
    assert 60 <= real.white_level <= 110 and 0.5 <= real.blur_sigma_px <= 1.5
    assert real.specular > 0 and real.antenna and real.crf >= 28
    assert Hazards.named("realistic") == real
    assert real.override(crf=30, body_albedo=None).crf == 30
    assert real.override(body_albedo=None).body_albedo == real.body_albedo


@pytest.mark.parametrize("bad", [
    {"tag_margin_cells": -1}, {"tag_margin_cells": 0.5}, {"body_albedo": 1.5},
    {"white_level": 0.0}, {"white_level": 300.0}, {"blur_sigma_px": -1.0},
    {"specular": -0.1}, {"shininess": 0.0}, {"bend_deg": 85.0}, {"crf": 52},
    {"blur_sigma_px": float("nan")},
])
def test_bad_hazards_are_config_errors(bad):
    with pytest.raises(ConfigError):
        Hazards(**bad)


def test_unknown_hazards_are_config_errors():
    with pytest.raises(ConfigError, match="unknown hazards"):
        Hazards.named("foggy")
    with pytest.raises(ConfigError, match="unknown field"):
        Hazards().override(fog=1.0)


def test_a_cut_tag_touches_the_dark_body():
    """Cut at the border on a dark body: just outside the true corners it is dark."""
    clean, corners = _body_render(Hazards.none())
    cut, corners_cut = _body_render(Hazards(tag_margin_cells=0, body_albedo=0.1))
    np.testing.assert_array_equal(corners, corners_cut)
    outside, inside = _beside_edges(corners, 2.0), _beside_edges(corners, -2.0)
    assert np.all(_sample(clean, outside) > 0.8)  # the white quiet zone
    assert np.all(_sample(cut, outside) < 0.11)  # the body: albedo 0.1, lit from above
    assert np.all(_sample(cut, inside) < 0.07) and np.all(_sample(clean, inside) < 0.07)


def test_white_level_sets_the_exposure_of_paper_white():
    radiance, corners = _body_render(Hazards.none())
    settings = RenderSettings(hazards=Hazards(white_level=85.0))
    assert settings.effective_gain == pytest.approx(85.0 / (255 * FLAT_WHITE))
    image = finish(radiance, rng=np.random.default_rng(0), gain=settings.effective_gain)
    cell = np.linalg.norm(corners[1] - corners[0]) / 9
    white_ring = _sample(image, _beside_edges(corners, -1.5 * cell))
    np.testing.assert_allclose(white_ring, 85.0, atol=1.0)


@pytest.mark.parametrize("sigma", [0.8, 1.0, 1.5])
def test_blur_sigma_measured_from_an_edge_profile(sigma):
    step = np.zeros((8, 60))
    step[:, 30:] = 1.0
    image = finish(step, rng=np.random.default_rng(0), bit_depth=16, blur_sigma=sigma)
    profile = np.diff(image[4].astype(float))
    x = np.arange(len(profile))
    mean = np.sum(profile * x) / profile.sum()
    measured = np.sqrt(np.sum(profile * (x - mean) ** 2) / profile.sum())
    assert measured == pytest.approx(sigma, rel=0.02)
    sharp = finish(step, rng=np.random.default_rng(0), bit_depth=16)
    assert np.count_nonzero(np.diff(sharp[4].astype(float))) == 1
    with pytest.raises(InputError):
        finish(step, rng=np.random.default_rng(0), blur_sigma=-1.0)


def _plane(gloss: Gloss | None) -> Quad:
    return Quad([-0.05, 0.05, 0.0], [0.1, 0.0, 0.0], [0.0, -0.1, 0.0], np.full((1, 1), 0.5),
                1.0, False, gloss)


def _mirror_lamp(camera: Camera, point: np.ndarray, distance: float) -> np.ndarray:
    """Where a lamp must be for a level mirror at ``point`` to reflect it into the camera."""
    view = camera.centre - point
    view /= np.linalg.norm(view)
    normal = np.array([0.0, 0.0, 1.0])
    return point + distance * (2 * (normal @ view) * normal - view)


def test_highlight_sits_where_the_geometry_mirrors_the_lamp():
    camera = _down_camera()
    point = np.array([0.01, 0.005, 0.0])
    lamp = _mirror_lamp(camera, point, 0.5)
    renderer = Renderer(camera, [], supersample=2)
    matte = renderer.render([[_plane(None)]])
    glossy = renderer.render([[_plane(Gloss(3.0, 2000.0, lamp))]])
    np.testing.assert_allclose(matte, 0.5, atol=1e-6)
    assert np.all(glossy >= matte - 1e-6)
    peak = np.array(np.unravel_index(np.argmax(glossy), glossy.shape))[::-1]
    assert np.linalg.norm(peak - camera.project(point[None])[0]) <= 1.0
    image = finish(glossy, rng=np.random.default_rng(0))
    assert image[peak[1], peak[0]] == 255  # a saturating spot
    assert np.mean(glossy - matte > 1.5) < 0.1  # over part of the surface only
    # a bent (domed) surface moves the spot; a lamp below the surface lights nothing
    bent = renderer.render([[_plane(Gloss(3.0, 2000.0, lamp, bend=np.radians(10)))]])
    assert np.argmax(bent) != np.argmax(glossy)
    below = renderer.render([[_plane(Gloss(3.0, 2000.0, lamp * [1, 1, -1]))]])
    np.testing.assert_allclose(below, matte, atol=1e-6)


def test_specular_hazard_makes_the_body_tag_glossy():
    tag = body_quads(ANIMAL, np.eye(3), np.zeros(3), hazards=Hazards(specular=0.5))[6]
    assert tag.gloss is not None and tag.gloss.strength == pytest.approx(0.5 * PAPER_WHITE)
    assert body_quads(ANIMAL, np.eye(3), np.zeros(3), hazards=Hazards.none())[6].gloss is None


def test_antenna_crosses_the_tag_for_part_of_the_stride():
    body = ANIMAL.body
    R, com = np.eye(3), np.zeros(3)
    quads = body_quads(ANIMAL, R, com, hazards=Hazards(antenna=True))
    assert len(quads) == 8 and len(body_quads(ANIMAL, R, com, hazards=Hazards.none())) == 7
    renderer = Renderer(_down_camera(64, 48), [])
    grid = (np.mgrid[0:9, 0:9].reshape(2, -1).T + 0.5) / 9 - 0.5
    tag_points = np.c_[grid * body.tag_size_m, np.full(81, body.tag_offset_m[2])]
    crossed = []
    for phase in np.linspace(0, 2 * np.pi, 36, endpoint=False):
        antenna = antenna_quad(ANIMAL, R, com, phase)
        assert np.all(antenna.corners[:, 2] > body.tag_offset_m[2])  # above the tag
        crossed.append(renderer.occluded(tag_points, extra=[antenna]).any())
    assert 0.15 < np.mean(crossed) < 0.6


def test_h264_roundtrip_adds_artefacts_only():
    rng = np.random.default_rng(0)
    scene = ndimage.zoom(rng.uniform(20, 200, (12, 16)), 8, order=1)
    frames = [np.clip(scene + rng.normal(0, 3, scene.shape), 0, 255).astype(np.uint8)
              for _ in range(3)]
    out = h264_roundtrip(frames, crf=28)
    assert len(out) == 3
    for before, after in zip(frames, out, strict=True):
        assert after.shape == before.shape and after.dtype == np.uint8
        diff = np.abs(after.astype(float) - before)
        assert diff.max() > 0 and diff.mean() < 8
    with pytest.raises(InputError, match="even"):
        h264_roundtrip([np.zeros((9, 16), np.uint8)])
    with pytest.raises(InputError, match="uint8"):
        h264_roundtrip([np.zeros((8, 16), np.uint16)])


@pytest.fixture(scope="module")
def hazard_pair():
    """The same hazard frames (no glint, antenna or H.264) and their clean counterparts."""
    plain = dict(seed=4, specular_fraction=0.0, crossed_fraction=0.0, h264_fraction=0.0, **SMALL)
    frames = list(hazard_images(2, [30, 40], **plain))
    clean = list(hazard_images(2, [30, 40], **{
        **plain, "tag_margin_cells": 1, "white_level": (230.0, 230.0),
        "blur_sigma_px": (0.0, 0.0), "noise_sigma": 0.0, "motion_px": 0.0}))
    return frames, clean


def test_hazards_do_not_move_the_truth(hazard_pair):
    frames, clean = hazard_pair
    for hazard, reference in zip(frames, clean, strict=True):
        np.testing.assert_array_equal(hazard.tag_ids, reference.tag_ids)
        np.testing.assert_array_equal(hazard.corners, reference.corners)
        for tag_id, corners in zip(reference.tag_ids, reference.corners, strict=True):
            code = tag_image(int(tag_id)).astype(bool)
            for image in (reference.image, hazard.image):
                cells = _cells(image, corners)
                mid = (np.median(cells[code]) + np.median(cells[~code])) / 2
                assert np.mean((cells > mid) == code) >= 0.97
            # the clean tag has its white margin; the hazard tag is cut on a dark body
            assert np.all(_sample(reference.image, _beside_edges(corners, 1.5)) > 150)
            white = np.percentile(_cells(hazard.image, corners)[code], 90)
            assert 40 < white < 115  # dim: 60-110, less the mild light field and vignetting
            assert np.all(_sample(hazard.image, _beside_edges(corners, 1.5)) < 0.5 * white)


def test_hazard_options(hazard_pair):
    frames, _ = hazard_pair
    base = dict(seed=4, specular_fraction=0.0, crossed_fraction=0.0, h264_fraction=0.0, **SMALL)
    crossed = list(hazard_images(2, [30, 40], **{**base, "crossed_fraction": 1.0}))
    glints = list(hazard_images(2, [30, 40], **{**base, "specular_fraction": 1.0}))
    coded = list(hazard_images(2, [30, 40], **{**base, "h264_fraction": 1.0}))
    for plain, cross, h264 in zip(frames, crossed, coded, strict=True):
        assert not plain.occluded.any() and cross.occluded.all()
        for corners in plain.corners:  # the antenna shows over each tag
            changed = np.abs(_cells(cross.image, corners) - _cells(plain.image, corners))
            assert changed.max() > 20
        assert h264.image.dtype == np.uint8 and h264.image.shape == plain.image.shape
        assert 0 < np.mean(np.abs(h264.image.astype(float) - plain.image)) < 5
    assert max(g.image.max() for g in glints) > max(p.image.max() for p in frames) + 40
    with pytest.raises(InputError, match="8-bit"):
        next(hazard_images(1, [30], bit_depth=12, h264_fraction=0.5, **SMALL))
    with pytest.raises(InputError, match="range"):
        next(hazard_images(1, [30], white_level=(110.0, 60.0), **SMALL))


@pytest.mark.parametrize("bits", [10, 12])
def test_deep_frames(bits):
    image = next(hazard_images(1, [40], bit_depth=bits, **SMALL)).image
    assert image.dtype == np.uint16 and 255 < image.max() <= 2**bits - 1
    bench = next(bench_images(1, [40], bit_depth=bits, tags_per_image=1, width=320,
                              height=256, supersample=1)).image
    assert bench.dtype == np.uint16 and 255 < bench.max() <= 2**bits - 1


def test_tag_free_hazard_frames_are_dim_and_cluttered():
    frames = list(tag_free_hazard_images(4, width=320, height=256, insects=6, seed=2))
    assert len(frames) == 4
    for frame in frames:
        assert frame.shape == (256, 320) and frame.dtype == np.uint8
        assert np.percentile(frame, 99.9) < 120  # dim
        assert np.percentile(frame, 0.5) < 25  # dark bodies, legs and debris
    assert np.any(frames[0] != frames[1])


def test_trial_frames_render_every_camera_in_memory():
    small = replace(ANIMAL, width=320, height=256)
    clean = list(trial_frames(small, 8, hazards=Hazards.none(), supersample=1))
    dim = list(trial_frames(small, 8, hazards=Hazards.realistic(), supersample=1))
    assert len(clean) == len(dim) == 8
    for frames in (clean[0], dim[0]):
        assert list(frames) == ["dorsal1", "dorsal2", "lateral"]
        assert all(f.shape == (256, 320) and f.dtype == np.uint8 for f in frames.values())
    assert np.percentile(dim[0]["dorsal1"], 99) < 0.6 * np.percentile(clean[0]["dorsal1"], 99)


def test_simulate_realistic_session_is_consistent(tmp_path):
    out = tmp_path / "real"
    result = CliRunner().invoke(app, ["simulate", "-o", str(out), "--hazards", "realistic",
                                      "--crf", "30", "--frames", "8", "--supersample", "1"])
    assert result.exit_code == 0, result.output
    render = tomllib.loads((out / "truth" / "render.toml").read_text())
    expected = Hazards.realistic().override(crf=30)
    assert render["hazards"] == {f.name: getattr(expected, f.name) for f in fields(expected)}
    assert render["render"]["gain"] == pytest.approx(85.0 / (255 * FLAT_WHITE))
    config = tomllib.loads((out / "session.toml").read_text())
    cameras = {c.name: c for c in read_cameras(out / "truth" / "cameras.parquet")}
    assert config["session"]["cameras"] == list(cameras)
    trial = out / config["trial"][0]["folder"]
    corners = pd.read_parquet(trial / "truth" / "corners.parquet")
    tags = pd.read_parquet(trial / "truth" / "tags.parquet")
    assert len(corners) == 8 * len(cameras) and corners.visible.any()
    R = Rotation.from_quat(tags[["qx", "qy", "qz", "qw"]].to_numpy()).as_matrix()
    centre = tags[["x_m", "y_m", "z_m"]].to_numpy()
    size = tags["size_m"].to_numpy()
    with av.open(str(trial / "dorsal1.mp4")) as video:
        frames = [f.to_ndarray(format="gray") for f in video.decode(video=0)]
    for row in corners[corners.camera == "dorsal1"].itertuples(index=False):
        world = centre[row.frame] + (TAG_CORNERS * size[row.frame]) @ R[row.frame].T
        uv = np.array([[getattr(row, f"u{i}"), getattr(row, f"v{i}")] for i in range(4)])
        np.testing.assert_allclose(cameras["dorsal1"].project(world), uv, atol=1e-6)
        # the video shows the cut tag there: dark body outside, white ring inside
        cell = np.linalg.norm(uv[1] - uv[0]) / 9
        ring = _sample(frames[row.frame], _beside_edges(uv, -1.5 * cell))
        assert np.all(_sample(frames[row.frame], _beside_edges(uv, 2.0)) < 0.5 * ring.max())
        assert 50 < np.median(ring) < 110
