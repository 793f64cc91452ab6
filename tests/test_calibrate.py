"""Calibration from studio Lego-grid images and from digitised points, via library and CLI."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from gaptrack.calibration import calibrate_images, load_object, read_calibration
from gaptrack.cli import app
from gaptrack.geometry import Camera
from gaptrack.io.tables import CALIBRATION, read_table
from gaptrack.synth.presets import ANIMAL
from gaptrack.synth.studio import RenderSettings, grid_placement, render_calibration

runner = CliRunner()
K1 = {"dorsal1": -0.15, "dorsal2": 0.12, "lateral": 0.15}


@pytest.fixture(scope="module")
def grid_session(tmp_path_factory):
    """The animal Lego grid seen by 3 cameras with strong distortion, noise sigma 2."""
    out = tmp_path_factory.mktemp("grid")
    cams = [Camera(c.name, c.K, [K1[c.name], 0.02, 0.0005, -0.0005, 0.0], c.R, c.t, c.width,
                   c.height) for c in ANIMAL.cameras()]
    obj = load_object(ANIMAL.grid)
    placement = grid_placement(obj, ANIMAL)
    corners = render_calibration(obj, placement, cams, out, RenderSettings(supersample=3,
                                                                           noise_sigma=2.0))
    hidden = {c: set(corners.tag_id[(corners.camera == c) & ~corners.visible].tolist())
              for c in K1}
    # the true cameras in the grid's frame: X_track = X_grid + p
    truth = {c.name: Camera(c.name, c.K, c.dist, c.R, c.t + c.R @ placement.p, c.width,
                            c.height) for c in cams}
    return out, obj, truth, hidden


def test_grid_calibration_meets_accuracy(grid_session):
    out, obj, truth, hidden = grid_session
    cals = calibrate_images(obj, {n: out / f"{n}.png" for n in truth})
    lo, hi = obj.points.min(axis=0), obj.points.max(axis=0)
    inside = np.random.default_rng(0).uniform(lo, hi, (500, 3))
    for cal in cals:
        true = truth[cal.camera.name]
        assert cal.rmse_px <= 0.15
        assert np.linalg.norm(cal.camera.centre - true.centre) < 1e-3
        assert abs(cal.camera.K[0, 0] / true.K[0, 0] - 1) < 0.002
        # the only points flagged are corners of tags partly hidden behind a brick
        flagged = {int(cal.labels[i].split(":")[0]) for i in cal.outliers}
        assert flagged <= hidden[cal.camera.name]
        # the whole model (distortion included) predicts where points of the volume land
        shift = np.linalg.norm(cal.camera.project(inside) - true.project(inside), axis=1)
        assert np.nanmax(shift) < 0.25


def test_cli_images_writes_table_and_json(grid_session, tmp_path):
    out, _, truth, _ = grid_session
    target = tmp_path / "calibration.parquet"
    args = ["calibrate", *[str(out / f"{n}.png") for n in truth], "--object",
            "lego-grid-animal", "-o", str(target), "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert [c["camera"] for c in report["cameras"]] == list(truth)
    assert all({"rmse_px", "n_points"} <= set(c) for c in report["cameras"])
    table = read_table(target, CALIBRATION)
    assert list(table.camera) == list(truth)
    assert runner.invoke(app, args).exit_code == 1  # no overwrite without --force
    # export to DLTdv and back: identical projections
    coefs, profile, back = tmp_path / "x_dltCoefs.csv", tmp_path / "x.txt", tmp_path / "b.pq"
    assert runner.invoke(app, ["dlt", "export", str(target), "-o", str(coefs), "--profiles",
                               str(profile)]).exit_code == 0
    result = runner.invoke(app, ["dlt", "import", str(coefs), "--image-size", "1280x1024",
                                 "--names", "dorsal1,dorsal2,lateral", "--profiles",
                                 str(profile), "-o", str(back)])
    assert result.exit_code == 0, result.output
    pts = np.random.default_rng(0).uniform(0.0, 0.15, (40, 3))
    for a, b in zip(read_calibration(target), read_calibration(back), strict=True):
        np.testing.assert_allclose(a.project(pts), b.project(pts), atol=1e-9)


def test_image_without_the_grid_is_a_clear_error(tmp_path):
    import cv2

    blank = tmp_path / "dorsal1.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    target = tmp_path / "c.parquet"
    result = runner.invoke(app, ["calibrate", str(blank), "-o", str(target)])
    assert result.exit_code == 1
    assert "found 0 of the object's" in result.output and "Traceback" not in result.output
    assert not target.exists()


def test_cli_points_mode_on_easywand(real_data, tmp_path):
    folder = real_data / "easywand-windtunnel"
    reported = json.loads((folder / "reported.json").read_text())["dlt_rmse_px"]
    target = tmp_path / "c.parquet"
    result = runner.invoke(app, [
        "calibrate", "--object", str(folder / "object_points.csv"), "--points",
        str(folder / "image_points.csv"), "--profiles", str(folder / "camera_profiles.txt"),
        "-o", str(target), "--json"])
    assert result.exit_code == 0, result.output
    cams = json.loads(result.stdout)["cameras"]
    image = pd.read_csv(folder / "image_points.csv")
    xyz_ok = pd.read_csv(folder / "object_points.csv").notna().all(axis=1)
    for k, cam in enumerate(cams):
        seen = image[[f"cam{k + 1}_X", f"cam{k + 1}_Y"]].notna().all(axis=1) & xyz_ok
        assert cam["n_points"] == seen.sum()  # every finite point used
        assert cam["rmse_px"] <= reported[k] + 0.02


def test_points_mode_needs_sizes_without_profiles(real_data, tmp_path):
    folder = real_data / "easywand-windtunnel"
    result = runner.invoke(app, [
        "calibrate", "--object", str(folder / "object_points.csv"), "--points",
        str(folder / "image_points.csv"), "-o", str(tmp_path / "c.parquet")])
    assert result.exit_code == 1 and "image sizes" in result.output


def test_calibration_from_a_short_video(grid_session, tmp_path):
    """A video is reduced to its per-pixel median; noise averages out."""
    import cv2

    from gaptrack.io.media import VideoWriter

    out, obj, truth, _ = grid_session
    image = cv2.imread(str(out / "dorsal1.png"), cv2.IMREAD_GRAYSCALE)
    rng = np.random.default_rng(0)
    video = tmp_path / "dorsal1.mp4"
    with VideoWriter(video, 500.0, (image.shape[1], image.shape[0])) as writer:
        for _ in range(9):
            noisy = np.clip(image + rng.normal(0, 3, image.shape), 0, 255).astype(np.uint8)
            writer.write(noisy)
    (cal,) = calibrate_images(obj, {"dorsal1": video})
    assert cal.rmse_px <= 0.15
    assert np.linalg.norm(cal.camera.centre - truth["dorsal1"].centre) < 1e-3
