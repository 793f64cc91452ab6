"""Mirrored (left-handed) object frames: calibration, reconstruction and DLT exchange."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from gaptrack.calibration.calibrate import (
    calibrate_camera,
    calibrate_points,
    export_dlt,
    import_dlt,
    read_calibration,
    read_mirrored,
    write_calibration,
)
from gaptrack.calibration.dlt import (
    MIRROR,
    dlt_from_camera,
    fit_dlt,
    is_mirrored,
    reflect_coefs,
    triangulate_dlt,
)
from gaptrack.calibration.formats import (
    CameraProfile,
    from_gaptrack_pixels,
    read_calibration_points,
    read_profiles,
    to_gaptrack_pixels,
)
from gaptrack.cli import app
from gaptrack.errors import GeometryError
from gaptrack.geometry import Camera
from gaptrack.reconstruct.triangulate import triangulate

runner = CliRunner()
W, H = 1280, 1024
AXES = {"x": np.diag([-1.0, 1.0, 1.0]), "y": np.diag([1.0, -1.0, 1.0]),
        "z": np.diag([1.0, 1.0, -1.0])}


def _rig(seed: int, n_cams: int = 3, n_points: int = 60):
    """Right-handed cameras around a 0.3 m box, the box's points and their DLTdv pixels."""
    rng = np.random.default_rng(seed)
    cams = []
    for k in range(n_cams):
        az = 2 * np.pi * k / n_cams + rng.uniform(-0.3, 0.3)
        el = rng.uniform(0.2, 0.8)
        pos = 1.2 * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        cams.append(Camera.look_at(f"c{k + 1}", pos, rng.normal(0, 0.02, 3), width=W,
                                   height=H, focal_px=rng.uniform(1200, 1800)))
    xyz = rng.uniform(-0.15, 0.15, (n_points, 3))
    uv = np.stack([from_gaptrack_pixels(c.project(xyz), H, "dltdv") for c in cams], axis=1)
    return cams, xyz, uv


def _dltdv_reconstruct(coefs: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """DLTdv's dlt_reconstruct, written independently: per point, least squares on the
    two rows ``(u L9 - L1, u L10 - L2, u L11 - L3) X = L4 - u`` (and v) of every camera."""
    out = np.full((len(uv), 3), np.nan)
    for i in range(len(uv)):
        A, b = [], []
        for k in range(coefs.shape[1]):
            if np.isfinite(uv[i, k]).all():
                L, (u, v) = coefs[:, k], uv[i, k]
                A += [u * L[8:11] - L[0:3], v * L[8:11] - L[4:7]]
                b += [L[3] - u, L[7] - v]
        if len(A) >= 4:
            out[i] = np.linalg.lstsq(np.array(A), np.array(b), rcond=None)[0]
    return out


# ------------------------------------------------------------ reflection geometry


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), axis=st.sampled_from("xyz"),
       noise=st.floats(0.0, 2.0))
def test_reflect_calibrate_triangulate_unreflect_is_direct_dlt(seed, axis, noise):
    """A left-handed copy of a rig's object frame calibrates (mirrored), and its working
    frame's linear reconstruction, reflected back, is the direct DLT reconstruction in
    the user's frame."""
    cams, xyz, uv = _rig(seed % 1000)
    uv = uv + np.random.default_rng(seed).normal(0, noise, uv.shape)
    left = xyz @ AXES[axis]
    profiles = [CameraProfile(k + 1, 1500.0, W, H, W / 2, H / 2) for k in range(len(cams))]
    cals = calibrate_points(left, uv, profiles=profiles)
    assert all(c.mirrored for c in cals)
    gaptrack_uv = [to_gaptrack_pixels(uv[:, k], H) for k in range(len(cams))]
    working = triangulate_dlt([dlt_from_camera(c.camera) for c in cals], gaptrack_uv)
    direct = triangulate_dlt([fit_dlt(left, p).coefs for p in gaptrack_uv], gaptrack_uv)
    np.testing.assert_allclose(working @ MIRROR, direct, atol=1e-9)
    # the cameras are proper and in front of the reflected points
    for c in cals:
        assert np.linalg.det(c.camera.R) == pytest.approx(1.0)
        assert (c.camera.to_camera(left @ MIRROR)[:, 2] > 0).all()
    if noise == 0.0:
        np.testing.assert_allclose(working @ MIRROR, left, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 999), axis=st.sampled_from("xyz"))
def test_is_mirrored_sees_the_frame_not_the_pixels(seed, axis):
    cams, xyz, _ = _rig(seed)
    for cam in cams:
        coefs = dlt_from_camera(cam)
        assert not is_mirrored(coefs, xyz)
        left = fit_dlt(xyz @ AXES[axis], cam.project(xyz)).coefs
        assert is_mirrored(left, xyz @ AXES[axis])
        np.testing.assert_allclose(reflect_coefs(reflect_coefs(coefs)), coefs)
        # a lower-left pixel origin mirrors the image alike: judged in gaptrack pixels only
        flipped = fit_dlt(xyz, from_gaptrack_pixels(cam.project(xyz), H, "dltdv")).coefs
        assert is_mirrored(flipped, xyz)


def test_gaptrack_triangulation_in_the_working_frame_is_exact():
    _, xyz, uv = _rig(3)
    left = xyz @ AXES["x"]
    cals = calibrate_points(left, uv, image_sizes=[(W, H)] * 3, estimate_distortion=False)
    pixels = np.stack([to_gaptrack_pixels(uv[:, k], H) for k in range(3)])
    np.testing.assert_allclose(triangulate([c.camera for c in cals], pixels) @ MIRROR, left,
                               atol=1e-9)


# ------------------------------------------------------------------ the table, DLT files


def test_table_records_the_reflection_and_export_import_round_trip(tmp_path):
    cams, xyz, uv = _rig(5)
    left = xyz @ AXES["z"]
    profiles = [CameraProfile(k + 1, 1500.0, W, H, W / 2, H / 2, 1.0, -0.1, 0.05)
                for k in range(3)]
    uv = np.stack([from_gaptrack_pixels(Camera(c.name, c.K, [-0.1, 0.05, 0, 0, 0], c.R, c.t,
                                                W, H).project(xyz), H, "dltdv")
                   for c in cams], axis=1)
    cals = calibrate_points(left, uv, profiles=profiles)
    path = write_calibration(cals, tmp_path / "c.parquet")
    assert read_mirrored(path)
    table = pd.read_parquet(path)
    np.testing.assert_allclose(table[["centre_x_m", "centre_y_m", "centre_z_m"]],
                               [c.centre @ AXES["z"] for c in cams], atol=1e-3)
    coefs_file = tmp_path / "t_dltCoefs.csv"
    export_dlt(read_calibration(path), coefs_file, mirrored=True)
    exported = np.loadtxt(coefs_file, delimiter=",")
    # DLTdv's reconstruction with the exported file gives the user's points
    und = np.stack([p.undistort(uv[:, k]) for k, p in enumerate(profiles)], axis=1)
    dltdv = _dltdv_reconstruct(exported, und)
    working = triangulate_dlt([dlt_from_camera(c.camera) for c in cals],
                              [to_gaptrack_pixels(und[:, k], H) for k in range(3)])
    np.testing.assert_allclose(working @ MIRROR, dltdv, atol=1e-9)
    np.testing.assert_allclose(dltdv, left, atol=1e-3)  # DLTdv's 3-step undistortion
    back = import_dlt(coefs_file, image_sizes=[(W, H)] * 3)
    assert all(c.mirrored for c in back)
    again = tmp_path / "again_dltCoefs.csv"
    export_dlt([c.camera for c in back], again, mirrored=True)
    np.testing.assert_allclose(np.loadtxt(again, delimiter=","), exported, rtol=1e-9)
    for a, b in zip(cals, back, strict=True):
        np.testing.assert_allclose(b.camera.R, a.camera.R, atol=1e-9)
        np.testing.assert_allclose(b.centre, a.centre, atol=1e-9)


def test_right_handed_import_is_unchanged(tmp_path):
    cams, _, _ = _rig(7)
    path = tmp_path / "r_dltCoefs.csv"
    export_dlt(cams, path)
    back = import_dlt(path, image_sizes=[(W, H)] * 3)
    assert not any(c.mirrored for c in back)
    for a, b in zip(cams, back, strict=True):
        np.testing.assert_allclose(b.camera.R, a.R, atol=1e-9)
        np.testing.assert_allclose(b.camera.t, a.t, atol=1e-9)


def test_single_camera_import_judges_at_the_origin(tmp_path):
    cams, _, _ = _rig(9)
    path = tmp_path / "one_dltCoefs.csv"
    np.savetxt(path, reflect_coefs(dlt_from_camera(cams[0]))[:, None], delimiter=",")
    (back,) = import_dlt(path, image_sizes=[(W, H)], convention="dltdv8")
    assert back.mirrored
    np.testing.assert_allclose(back.centre, cams[0].centre @ MIRROR, atol=1e-9)


def test_singular_imported_coefficients_are_a_clear_error(tmp_path):
    path = tmp_path / "bad_dltCoefs.csv"
    coefs = np.zeros((11, 2))
    coefs[[0, 4]] = 1.0
    np.savetxt(path, coefs, delimiter=",")
    with pytest.raises(GeometryError, match="singular"):
        import_dlt(path, image_sizes=[(W, H)] * 2)


def test_cameras_disagreeing_on_handedness_are_named():
    _, xyz, uv = _rig(11)
    uv[:, 1, 1] = H + 1 - uv[:, 1, 1]  # camera 2 in a top-left convention
    with pytest.raises(GeometryError, match=r"mirrored \(left-handed\) for c2, right-handed "
                                            r"for c1, c3") as err:
        calibrate_points(xyz, uv, names=["c1", "c2", "c3"], image_sizes=[(W, H)] * 3)
    assert "lower-left" in err.value.hint


def test_imported_coefficients_disagreeing_on_handedness(tmp_path):
    cams, _, _ = _rig(13)
    coefs = np.column_stack([dlt_from_camera(c) for c in cams])
    coefs[:, 0] = reflect_coefs(coefs[:, 0])
    path = tmp_path / "mixed_dltCoefs.csv"
    np.savetxt(path, coefs, delimiter=",")
    with pytest.raises(GeometryError, match=r"mirrored .* for cam1, right-handed for cam2, "
                                            r"cam3"):
        import_dlt(path, image_sizes=[(W, H)] * 3, convention="dltdv8")


# ------------------------------------------------------------ the real easyWand set


@pytest.fixture
def wand(real_data, tmp_path):
    """The shared set as given (right-handed in gaptrack's pixels) and copies with one
    object axis negated (left-handed)."""
    folder = real_data / "easywand-windtunnel"
    if not folder.is_dir():
        pytest.skip(f"{folder} not found")
    objects = {"given": folder / "object_points.csv"}
    xyz = pd.read_csv(folder / "object_points.csv")
    for axis in "xz":
        copy = xyz.copy()
        copy[axis] = -copy[axis]
        objects[axis] = tmp_path / f"object_points_{axis}.csv"
        copy.to_csv(objects[axis], index=False, na_rep="nan")
    return folder, objects


def _calibrate(folder, obj, target, *extra):
    """``gaptrack calibrate`` of the wand points with its profiles (unless ``extra`` gives
    --image-size), its JSON report."""
    profiles = [] if "--image-size" in extra else [
        "--profiles", str(folder / "camera_profiles.txt")]
    result = runner.invoke(app, [
        "calibrate", "--object", str(obj), "--points", str(folder / "image_points.csv"),
        *profiles, "-o", str(target), "--json", "--force", *extra])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


@pytest.mark.parametrize("frame", ["given", "x", "z"])
@pytest.mark.parametrize("extra", [(), ("--estimate-distortion",),
                                   ("--image-size", "2560x1600")])
def test_real_wand_both_handednesses_reach_easywand(wand, tmp_path, frame, extra):
    folder, objects = wand
    reported = json.loads((folder / "reported.json").read_text())["dlt_rmse_px"]
    report = _calibrate(folder, objects[frame], tmp_path / "c.parquet", *extra)
    assert report["mirrored"] is (frame != "given")
    xyz, uv = read_calibration_points(objects[frame], folder / "image_points.csv")
    seen = (np.isfinite(xyz).all(axis=1)[:, None] & np.isfinite(uv).all(axis=2)).sum(axis=0)
    original = report if frame == "given" else _calibrate(
        folder, objects["given"], tmp_path / "given.parquet", *extra)
    for k, cam in enumerate(report["cameras"]):
        assert cam["n_points"] == seen[k]  # every finite point used
        assert cam["rmse_px"] <= reported[k] + 0.02
        if not extra:  # with the profiles, as easyWand: its MDLT vs the DLT, test_dlt.py
            assert abs(cam["rmse_px"] - reported[k]) <= 0.025
        assert cam["rmse_px"] == pytest.approx(original["cameras"][k]["rmse_px"], abs=1e-9)


def test_real_wand_mirrored_reconstruction_in_the_users_frame(wand, tmp_path):
    """The left-handed copy: gaptrack's linear reconstruction in its working frame,
    reflected back, equals DLTdv's with the exported coefficients, and the original set's
    reconstruction with the axis negated, to 1e-9 m."""
    folder, objects = wand
    profiles = read_profiles(folder / "camera_profiles.txt")
    points = {}
    for frame in ("given", "x"):
        target = tmp_path / f"{frame}.parquet"
        _calibrate(folder, objects[frame], target)
        coefs_file = tmp_path / f"{frame}_dltCoefs.csv"
        result = runner.invoke(app, ["dlt", "export", str(target), "-o", str(coefs_file)])
        assert result.exit_code == 0, result.output
        back = runner.invoke(app, ["dlt", "import", str(coefs_file), "--image-size",
                                   "2560x1600", "-o", str(tmp_path / f"{frame}-back.parquet")])
        assert back.exit_code == 0, back.output
        assert ("left-handed" in back.output) is (frame != "given")
        xyz, uv = read_calibration_points(objects[frame], folder / "image_points.csv")
        und = np.stack([p.undistort(uv[:, k]) for k, p in enumerate(profiles)], axis=1)
        dltdv = _dltdv_reconstruct(np.loadtxt(coefs_file, delimiter=","), und)
        reflect = MIRROR if read_mirrored(target) else np.eye(3)
        working = triangulate_dlt(
            [dlt_from_camera(c) for c in read_calibration(target)],
            [to_gaptrack_pixels(und[:, k], p.height) for k, p in enumerate(profiles)])
        ok = np.isfinite(dltdv).all(axis=1)
        assert ok.sum() > 400
        np.testing.assert_array_equal(np.isfinite(working).all(axis=1), ok)
        np.testing.assert_allclose(working[ok] @ reflect, dltdv[ok], atol=1e-9)
        assert np.nanmedian(np.linalg.norm(dltdv - xyz, axis=1)) < 5e-3
        points[frame] = dltdv
    np.testing.assert_allclose(points["x"] @ AXES["x"], points["given"], atol=1e-9,
                               equal_nan=True)


def test_real_wand_one_camera_in_another_pixel_convention(wand, tmp_path):
    folder, _ = wand
    image = pd.read_csv(folder / "image_points.csv")
    image["cam3_Y"] = 1601 - image["cam3_Y"]
    points = tmp_path / "image_points.csv"
    image.to_csv(points, index=False, na_rep="nan")
    result = runner.invoke(app, [
        "calibrate", "--object", str(folder / "object_points.csv"), "--points", str(points),
        "--profiles", str(folder / "camera_profiles.txt"), "-o", str(tmp_path / "c.parquet")])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 2 and "Traceback" not in result.output
    assert "mirrored (left-handed) for cam3, right-handed for cam1, cam2, cam4" in lines[0]
    assert lines[1].startswith("hint:") and "lower-left" in lines[1]
    assert not (tmp_path / "c.parquet").exists()


# ------------------------------------------------------------ poses: the track frame


@settings(max_examples=40, deadline=None)
@given(origin=st.lists(st.floats(-1, 1), min_size=3, max_size=3),
       yaw_deg=st.floats(-180, 180), s=st.floats(-1, 1), h=st.floats(-1, 1))
def test_track_placed_in_a_mirrored_frame_keeps_origin_direction_and_up(origin, yaw_deg,
                                                                          s, h):
    """[track] given in the user's (left-handed) frame: in the working frame the track has
    the same origin, +x direction and z, and is right-handed."""
    from gaptrack.config import TrackPlacement

    user = TrackPlacement(np.array(origin), np.radians(yaw_deg))
    working = user.reflected()
    a = np.radians(yaw_deg)
    point_user = np.array(origin) + s * np.array([np.cos(a), np.sin(a), 0.0]) + [0, 0, h]
    np.testing.assert_allclose(working.to_track(point_user @ MIRROR), [s, 0.0, h],
                               atol=1e-12)
    assert np.linalg.det(working.R) == pytest.approx(1.0)
    np.testing.assert_allclose(working.reflected().origin, user.origin)


def test_reconstruct_with_a_mirrored_calibration_gives_the_same_track_frame_poses(tmp_path):
    """The animal sample calibrated as usual, and the same calibration in a left-handed
    user frame (y negated) with its [track] placed in that frame: `reconstruct` gives the
    same poses in the track frame."""
    from pathlib import Path

    from gaptrack.calibration import calibrate_images, load_object
    from gaptrack.io.media import VideoWriter, iter_frames
    from gaptrack.io.tables import BODY, read_table

    folder = Path(__file__).resolve().parents[1] / "sample_videos" / "animal"
    text = (folder / "session.toml").read_text().split("[[trial]]")[0]
    text = text.replace('object = "calibration/object.toml"\nimages = "calibration/{camera}'
                        '.png"\n', "").replace("[calibration]\n", "")
    assert "origin_m = [0.066000, 0.096000, 0.000000]" in text
    configs = {"right": text, "left": text.replace("0.096000", "-0.096000")}
    cals = calibrate_images(load_object(folder / "calibration" / "object.toml"),
                            {c: folder / "calibration" / f"{c}.png"
                             for c in ("dorsal1", "dorsal2")})
    calibrations = {
        "right": cals,
        "left": [dataclasses.replace(c, coefs=reflect_coefs(c.coefs), mirrored=True)
                 for c in cals]}
    videos = []
    for cam in ("dorsal1", "dorsal2"):
        frames = [f for i, (_, f) in enumerate(iter_frames(
            folder / "trials" / "animal-gap0.8bl" / f"{cam}.mp4")) if 60 <= i < 66]
        videos.append(tmp_path / f"{cam}.mp4")
        with VideoWriter(videos[-1], 500.0, (frames[0].shape[1], frames[0].shape[0])) as w:
            for f in frames:
                w.write(f)
    body = {}
    for side in ("right", "left"):
        config = tmp_path / f"{side}.toml"
        config.write_text(configs[side])
        cal = write_calibration(calibrations[side], tmp_path / f"{side}.parquet")
        assert read_mirrored(cal) is (side == "left")
        result = runner.invoke(app, ["reconstruct", *map(str, videos), "--config",
                                     str(config), "--calibration", str(cal), "-o",
                                     str(tmp_path / side), "--no-recording", "--jobs", "1"])
        assert result.exit_code == 0, result.output
        body[side] = read_table(tmp_path / side / "body.parquet", BODY)
    assert (body["right"].n_cameras == 2).all()
    cols = ["com_x_m", "com_y_m", "com_z_m", "yaw_deg", "pitch_deg", "roll_deg"]
    np.testing.assert_allclose(body["left"][cols], body["right"][cols], atol=1e-9)


def test_a_calibration_table_from_before_mirrored_frames_reads_as_right_handed(tmp_path):
    """Tables written before the ``mirrored`` column came from a gaptrack that refused
    mirrored frames: they are read as right-handed, not refused."""
    import pyarrow.parquet as pq

    from gaptrack.io.tables import CALIBRATION, read_table
    from gaptrack.synth.presets import ANIMAL

    cams = ANIMAL.cameras()
    xyz = np.random.default_rng(0).uniform([-0.05, -0.05, -0.03], [0.05, 0.05, 0.07], (60, 3))
    cals = [calibrate_camera(c.name, xyz, c.project(xyz), width=c.width, height=c.height,
                             estimate_distortion=False) for c in cams]
    new, old = tmp_path / "new.parquet", tmp_path / "old.parquet"
    write_calibration(cals, new)
    pq.write_table(pq.read_table(new).drop(["mirrored"]), old)
    assert read_table(old, CALIBRATION).mirrored.tolist() == [False] * len(cams)
    for a, b in zip(read_calibration(new), read_calibration(old), strict=True):
        np.testing.assert_allclose(b.project(xyz), a.project(xyz), atol=1e-9)
