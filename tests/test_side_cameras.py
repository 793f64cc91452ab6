"""Side cameras (issue 19): tags on tower sides, cameras the grid cannot calibrate left
out of the 3-D, and studio sessions with a side camera 12 degrees above the surface."""

from __future__ import annotations

import dataclasses
import re
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from gaptrack.calibration import load_object, read_calibration
from gaptrack.calibration.calibrate import calibrate_each, object_correspondences
from gaptrack.calibration.objects import FACES, OBJECT_DIR, PRINTED_CELLS, face_rotation
from gaptrack.config import load_config
from gaptrack.errors import ConfigError, GeometryError
from gaptrack.io.images import read_image
from gaptrack.io.tables import SESSION, read_table
from gaptrack.session import reconstruct_session
from gaptrack.synth.hazards import Hazards
from gaptrack.synth.presets import ANIMAL
from gaptrack.synth.studio import RenderSettings, simulate_session
from gaptrack.synth.trial import TrialSpec
from gaptrack.tags.codebook import Codebook
from gaptrack.tags.detect import detect

SIDE_DEG = 12.0
SETTINGS = RenderSettings(supersample=2, max_shutter_samples=1, hazards=Hazards.none())


def _grid(tmp_path: Path, towers: str) -> Path:
    path = tmp_path / "grid.toml"
    path.write_text(textwrap.dedent("""\
        [lego]
        stud_pitch_mm = 8.0
        brick_height_mm = 9.6
        plate_height_mm = 3.2
        [baseplate]
        studs = [12, 12]
        plates = 1
        """) + textwrap.dedent(towers))
    return path


def test_side_faces_carry_upright_tags_at_the_top_edge(tmp_path):
    obj = load_object(_grid(tmp_path, """\
        [[tower]]
        at = [2, 3]
        footprint = [4, 2]
        bricks = 3
        plates = 1
        tag_id = 7
        tag_size_mm = 12
        [[tower.tag]]
        id = 35
        size_mm = 12
        face = "-y"
        [[tower.tag]]
        id = 36
        size_mm = 12
        face = "+x"
        [[tower.tag]]
        id = 61
        size_mm = 12
        face = "-y"
        level = 1
        """))
    lo, hi = np.array([16.0, 24.0, 0.0]) / 1e3, np.array([48.0, 40.0, 32.0]) / 1e3
    top, minus_y, plus_x, lower = obj.tags
    assert np.allclose(top.centre, [0.032, 0.032, 0.032]) and np.allclose(top.R, np.eye(3))
    s, half_printed = 0.012, 0.012 * PRINTED_CELLS / 2
    # -y face: corners 0..3 rear-left, front-left, front-right, rear-right of the tag
    # frame = top-left, top-right, bottom-right, bottom-left seen from outside (-y)
    z = hi[2] - half_printed
    expected = np.array([[0.032 - s / 2, lo[1], z + s / 2], [0.032 + s / 2, lo[1], z + s / 2],
                         [0.032 + s / 2, lo[1], z - s / 2], [0.032 - s / 2, lo[1], z - s / 2]])
    assert np.allclose(minus_y.corners(), expected, atol=1e-12)
    # level 1: one printed square lower
    assert np.allclose(lower.corners() - minus_y.corners(), [0, 0, -2 * half_printed])
    # +x face: seen from +x, the viewer's right is +y
    c = plus_x.corners()
    assert np.allclose(c[:, 0], hi[0]) and c[1, 1] > c[0, 1] and c[0, 2] > c[3, 2]
    for face, normal in FACES.items():
        R = face_rotation(face)
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(R[:, 2], normal)
        if face != "top":
            assert np.allclose(R[:, 1], [0, 0, 1])
    labels = [lab for lab in obj.labels if lab.startswith("35:")]
    assert labels == ["35:0", "35:1", "35:2", "35:3", "35:c"]


@pytest.mark.parametrize(("towers", "message"), [
    ('tag_id = 7\ntag_size_mm = 12\nface = "side"\n', "face is 'side'; faces: top, +x"),
    ('[[tower.tag]]\nid = 7\nsize_mm = 40\nface = "-x"\n', "larger than the tower's -x face"),
    ('[[tower.tag]]\nid = 7\nsize_mm = 30\nface = "+y"\n', "22.4 mm high"),
    ('tag_id = 7\ntag_size_mm = 12\n[[tower.tag]]\nid = 7\nsize_mm = 12\nface = "+y"\n',
     "a tag ID appears twice"),
    ('[[tower.tag]]\nsize_mm = 12\n', "missing key tower[0].tag[0].'id'"),
    ('[[tower.tag]]\nid = 7\nsize_mm = 12\nface = "-x"\nlevel = 1\n', "at level 1"),
    ('[[tower.tag]]\nid = 7\nsize_mm = 12\nface = "-x"\nlevel = -1\n', "whole number"),
    ('[[tower.tag]]\nid = 7\nsize_mm = 12\nlevel = 1\n', "for side faces only"),
])
def test_bad_side_tags_are_config_errors(tmp_path, towers, message):
    path = _grid(tmp_path, "[[tower]]\nat = [0, 0]\nfootprint = [4, 4]\nbricks = 2\n"
                 "plates = 1\n" + towers)
    with pytest.raises(ConfigError) as err:
        load_object(path)
    assert message in str(err.value)


@pytest.mark.parametrize("name", ["lego-grid-animal", "lego-grid-robot"])
def test_shipped_grids_carry_side_tags_on_every_side(name):
    obj = load_object(name)
    faces = {}
    for tag in obj.tags:
        face = next(f for f in FACES if np.allclose(tag.R[:, 2], FACES[f]))
        faces.setdefault(face, []).append(tag)
    assert len(faces["top"]) in (25, 36)
    for face in ("+x", "-x", "+y", "-y"):
        assert len(faces[face]) == 10, face
    assert len({t.tag_id for t in obj.tags}) == len(obj.tags)
    accuracy = {t.tag_id for t in load_object("accuracy-object").tags}
    assert not {t.tag_id for t in obj.tags} & accuracy


def _session(tmp_path: Path, name: str, grid: str | Path, n_frames: int = 10,
             side_deg: float = SIDE_DEG) -> Path:
    preset = dataclasses.replace(ANIMAL, lateral_elevation_deg=side_deg, grid=str(grid))
    spec = TrialSpec(0.04, 0.6, np.radians(12), n_frames=n_frames, encounter_fraction=0.5)
    return simulate_session(preset, [("t0", spec)], tmp_path / name, settings=SETTINGS)


@pytest.fixture(scope="module")
def top_only(tmp_path_factory) -> Path:
    """A 12-degree side-camera session whose grid carries top tags only."""
    tmp = tmp_path_factory.mktemp("top-only")
    text = (OBJECT_DIR / "lego-grid-animal.toml").read_text()
    grid = tmp / "top-only.toml"
    grid.write_text(re.sub(r"^\[\[tower\.tag\]\][^[]*", "", text, flags=re.M))
    assert len(load_object(grid).tags) == 25
    return _session(tmp, "studio", grid)


@pytest.fixture(scope="module")
def side_tags(tmp_path_factory) -> Path:
    """The same session with the shipped grid (side tags)."""
    return _session(tmp_path_factory.mktemp("side-tags"), "studio", "lego-grid-animal")


@pytest.fixture(scope="module")
def side_tags_15(tmp_path_factory) -> Path:
    """The shipped grid, the side camera 15 degrees up: it sees the body's tag too."""
    return _session(tmp_path_factory.mktemp("side-tags-15"), "studio", "lego-grid-animal",
                    side_deg=15.0)


def _com_error_mm(studio: Path, out: Path) -> np.ndarray:
    truth = pd.read_parquet(studio / "trials" / "t0" / "truth" / "body.parquet")
    body = pd.read_parquet(out / "t0" / "body.parquet").merge(truth, on="frame",
                                                               suffixes=("", "_true"))
    xyz = [f"com_{a}_m" for a in "xyz"]
    return 1e3 * np.linalg.norm(body[xyz].to_numpy() - body[[f"{c}_true" for c in xyz]]
                                .to_numpy(), axis=1)


def _dorsal_only(studio: Path) -> Path:
    config = studio / "dorsal.toml"
    config.write_text((studio / "session.toml").read_text().replace(
        'cameras = ["dorsal1", "dorsal2", "lateral"]', 'cameras = ["dorsal1", "dorsal2"]'))
    return config


def test_side_tag_corners_follow_the_corner_order(side_tags):
    """The side camera finds the -y side tags, corners in docs/conventions.md order, at
    the studio's exact truth."""
    obj = load_object(side_tags / "calibration" / "object.toml")
    truth = pd.read_parquet(side_tags / "truth" / "calibration_corners.parquet")
    truth = truth[truth.camera == "lateral"].set_index("tag_id")
    image = read_image(side_tags / "calibration" / "lateral.png")
    book = Codebook([t.tag_id for t in obj.tags], name=obj.name)
    side = {t.tag_id for t in obj.tags if np.allclose(t.R[:, 2], FACES["-y"])}
    found = {d.tag_id: d for d in detect(image, codebook=book)}
    assert side <= set(found)
    for tag_id in side:
        row = truth.loc[tag_id]
        corners = np.array([[row[f"u{i}"], row[f"v{i}"]] for i in range(4)])
        # the side tags' edges run nearly along the pixel rows and columns: at supersample
        # 2 the studio places them to within 1 / (2 * 2) px (docs/studio.md); a wrong
        # corner order would be a tag side (about 70 px) off
        assert np.abs(found[tag_id].corners - corners).max() < 0.35
    # the top tags are edge-on: the side tags are what calibrates it
    _, _, labels = object_correspondences(obj, image)
    assert {int(lab.split(":")[0]) for lab in labels} == side


def test_a_side_camera_the_grid_cannot_calibrate_is_left_out(top_only, tmp_path):
    out = tmp_path / "out"
    reports = reconstruct_session(load_config(top_only / "session.toml"), out, jobs=1)
    (report,) = reports
    assert report.status != "error" and "recording" in report.stages_run
    assert [c.name for c in read_calibration(out / "calibration.parquet")] == [
        "dorsal1", "dorsal2"]
    left_out = ("camera lateral left out of the 3-D (not calibrated: found 0 of the "
                "object's 25 tags, too few to calibrate); its video is in the recording")
    assert left_out in report.warnings
    session = read_table(out / "session.parquet", SESSION)
    assert left_out in session.warnings.iloc[0]
    log = (out / "run.log").read_text()
    assert "calibration: camera lateral left out of the 3-D" in log
    # the same accuracy as the two dorsal cameras alone: the very same poses
    dorsal = tmp_path / "dorsal"
    reconstruct_session(load_config(_dorsal_only(top_only)), dorsal, jobs=1, recording=False)
    error, dorsal_error = _com_error_mm(top_only, out), _com_error_mm(top_only, dorsal)
    assert error.max() < 0.05
    np.testing.assert_allclose(error, dorsal_error, atol=1e-9)
    # a cached run reports it again
    (again,) = reconstruct_session(load_config(top_only / "session.toml"), out, jobs=1)
    assert again.stages_run == () and left_out in again.warnings


def test_fewer_than_two_calibrated_cameras_stop_the_session(top_only, tmp_path):
    config = top_only / "two.toml"
    config.write_text((top_only / "session.toml").read_text().replace(
        'cameras = ["dorsal1", "dorsal2", "lateral"]', 'cameras = ["dorsal1", "lateral"]'))
    with pytest.raises(GeometryError, match=r"1 of 2 cameras calibrated, 2 are needed for "
                       r"3-D: lateral: found 0 of the object's 25 tags"):
        reconstruct_session(load_config(config), tmp_path / "out", jobs=1, recording=False)


@pytest.mark.parametrize(("session", "n_points", "n_cameras"),
                         [("side_tags", 40, 2), ("side_tags_15", 44, 3)])
def test_side_tags_calibrate_the_side_camera(session, n_points, n_cameras, request, tmp_path):
    studio = request.getfixturevalue(session)
    out = tmp_path / "out"
    (report,) = reconstruct_session(load_config(studio / "session.toml"), out, jobs=1,
                                    recording=False)
    assert report.status != "error"
    assert not any("left out" in w for w in report.warnings)
    cal = pd.read_parquet(out / "calibration.parquet").set_index("camera")
    assert cal.loc["lateral", "n_points"] == n_points and cal.loc["lateral", "rmse_px"] < 0.2
    body = pd.read_parquet(out / "t0" / "body.parquet")
    assert set(body.n_cameras) == {n_cameras}  # at 12 degrees the body's tag is edge-on
    dorsal = tmp_path / "dorsal"
    reconstruct_session(load_config(_dorsal_only(studio)), dorsal, jobs=1, recording=False)
    error, dorsal_error = _com_error_mm(studio, out), _com_error_mm(studio, dorsal)
    # measured: 0.028 / 0.021 mm (max / mean) with the 15-degree camera, 0.026 / 0.018
    # with the dorsal cameras alone
    assert error.max() < 0.05 and error.mean() <= dorsal_error.mean() + 0.005


def test_calibrate_each_names_the_cameras_it_leaves_out(top_only):
    obj = load_object(top_only / "calibration" / "object.toml")
    cals, failed = calibrate_each(obj, {c: top_only / "calibration" / f"{c}.png"
                                        for c in ("dorsal1", "lateral")})
    assert [c.camera.name for c in cals] == ["dorsal1"] and list(failed) == ["lateral"]
    assert "found 0 of the object's 25 tags" in failed["lateral"].message


def test_a_side_camera_takes_its_calibration_from_digitised_points(top_only, tmp_path):
    """The DLTdv route: the side camera's points (the grid's tag corners, "clicked" at
    0.2 px) calibrate it into the same calibration.parquet as the grid images."""
    from gaptrack.calibration.formats import write_image_points, write_object_points
    from gaptrack.io.cameras import read_cameras
    from gaptrack.synth.studio import grid_placement

    preset = dataclasses.replace(ANIMAL, lateral_elevation_deg=SIDE_DEG)
    obj = load_object(top_only / "calibration" / "object.toml")
    placement = grid_placement(obj, preset)
    true = {c.name: c for c in read_cameras(top_only / "truth" / "cameras.parquet")}["lateral"]
    uv = true.project(placement.apply(obj.points))
    uv += np.random.default_rng(3).normal(0.0, 0.2, uv.shape)
    dltdv = np.column_stack([uv[:, 0] + 1, true.height - uv[:, 1]])[:, None]
    write_object_points(top_only / "calibration" / "lateral_xyz.csv", obj.points)
    write_image_points(top_only / "calibration" / "lateral_uv.csv", dltdv)
    config = top_only / "points.toml"
    config.write_text((top_only / "session.toml").read_text().replace("[track]", textwrap.dedent(
        f"""\
        [calibration.points.lateral]
        object = "calibration/lateral_xyz.csv"
        image = "calibration/lateral_uv.csv"
        image_size = [{true.width}, {true.height}]

        [track]""")))
    out = tmp_path / "out"
    (report,) = reconstruct_session(load_config(config), out, jobs=1, recording=False)
    assert report.status != "error" and not any("left out" in w for w in report.warnings)
    cal = pd.read_parquet(out / "calibration.parquet").set_index("camera")
    assert list(cal.index) == ["dorsal1", "dorsal2", "lateral"]
    assert list(cal.source) == ["images", "images", "points"]
    assert cal.loc["lateral", "n_points"] == len(obj.points) and cal.loc["lateral", "rmse_px"] < 0.3
    lateral = next(c for c in read_calibration(out / "calibration.parquet")
                   if c.name == "lateral")
    assert np.abs(lateral.project(obj.points) - true.project(placement.apply(obj.points))
                  ).max() < 0.2
    bad = top_only / "bad.toml"
    bad.write_text(config.read_text().replace("image_size = [", "image_size = [0, "))
    with pytest.raises(ConfigError, match="needs object and image"):
        reconstruct_session(load_config(bad), tmp_path / "bad", jobs=1, recording=False)


def test_a_given_calibration_without_a_camera_leaves_it_out(top_only, tmp_path):
    from gaptrack.calibration.calibrate import write_calibration
    from gaptrack.geometry.camera import Camera

    obj = load_object(top_only / "calibration" / "object.toml")
    cals, _ = calibrate_each(obj, {c: top_only / "calibration" / f"{c}.png"
                                   for c in ("dorsal1", "dorsal2")})
    write_calibration(cals, tmp_path / "two.parquet")
    (report,) = reconstruct_session(load_config(top_only / "session.toml"), tmp_path / "out",
                                    calibration=tmp_path / "two.parquet", jobs=1,
                                    recording=False)
    assert report.status != "error"
    assert ("camera lateral left out of the 3-D (not calibrated: not in the calibration); "
            "its video is in the recording") in report.warnings
    renamed = [dataclasses.replace(c, camera=Camera(f"cam{k}", c.camera.K, c.camera.dist,
                                                    c.camera.R, c.camera.t, c.camera.width,
                                                    c.camera.height))
               for k, c in enumerate(cals)]
    write_calibration(renamed, tmp_path / "other.parquet")
    (report,) = reconstruct_session(load_config(top_only / "session.toml"), tmp_path / "other",
                                    calibration=tmp_path / "other.parquet", jobs=1,
                                    recording=False)
    assert report.status == "error"
    assert "none of the cameras dorsal1, dorsal2, lateral is in the calibration" in report.reason
