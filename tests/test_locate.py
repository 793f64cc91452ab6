"""Locating the track: markers on its surfaces, digitised edge corners, the studio's truth."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from gaptrack.cli import app
from gaptrack.config import TrackMarker, TrackPlacement, load_config
from gaptrack.errors import ConfigError, GeometryError, InputError
from gaptrack.geometry.rotations import euler_to_matrix
from gaptrack.reconstruct.locate import (
    locate_from_markers,
    locate_from_points,
    locate_session,
    marker_model,
    read_edge_points,
)
from gaptrack.synth.presets import ANIMAL
from gaptrack.synth.scenes import track_markers
from gaptrack.synth.studio import RenderSettings, simulate_session
from gaptrack.synth.trial import TrialSpec

runner = CliRunner()
MARKERS = track_markers(ANIMAL)


def _placed(R, origin, gap=0.04, far_step=0.0, markers=MARKERS):
    """Exact marker corners of a track at (R, origin); the far surface raised by far_step."""
    out = {}
    for m in markers:
        model = marker_model(m, gap) + np.array([0.0, 0.0, far_step * (m.surface == "far")])
        out[m.tag_id] = (origin + model @ R.T, 2)
    return out


def test_markers_recover_a_yawed_tilted_track_and_warn():
    R = euler_to_matrix(math.radians(30.0), math.radians(1.0), 0.0)
    origin = np.array([0.12, -0.05, 0.02])
    loc = locate_from_markers(_placed(R, origin, far_step=0.003), MARKERS, gap_length_m=0.04)
    assert loc.origin == pytest.approx(origin, abs=1e-12)
    assert math.degrees(loc.yaw) == pytest.approx(30.0)
    assert math.degrees(loc.tilt) == pytest.approx(1.0)
    assert math.degrees(loc.slopes[0]) == pytest.approx(1.0)  # nose up: rises toward +x
    assert loc.plane_rms_m == pytest.approx(0.0, abs=1e-12)
    assert loc.height_difference_m == pytest.approx(0.003)
    assert loc.gap_length_m == pytest.approx(0.04)
    tilted, step = loc.warnings
    assert "tilted by 1.00 deg" in tilted and "3.00 mm above the near one" in step
    far = loc.residuals[loc.residuals.surface == "far"]
    assert far.dz_mm.to_numpy() == pytest.approx([3.0, 3.0])
    assert not far.used.any() and loc.residuals[loc.residuals.surface == "near"].used.all()


def test_markers_level_track_without_gap_length_and_too_few():
    loc = locate_from_markers(_placed(np.eye(3), np.zeros(3)), MARKERS)
    assert loc.warnings == () and loc.gap_length_m == pytest.approx(0.04)
    assert loc.residuals.dx_mm.isna().sum() == 2  # far x unchecked without the gap length
    some = {k: v for k, v in _placed(np.eye(3), np.zeros(3)).items()
            if k != MARKERS[0].tag_id and k != MARKERS[1].tag_id and k != MARKERS[2].tag_id}
    with pytest.raises(GeometryError, match="1 of the 4 near-surface markers"):
        locate_from_markers(some, MARKERS)


def test_reflected_location_is_the_reflected_placement():
    R = euler_to_matrix(math.radians(-20.0), 0.0, 0.0)
    loc = locate_from_markers(_placed(R, np.array([0.1, 0.2, 0.0])), MARKERS).reflected()
    working = TrackPlacement(loc.origin, loc.yaw).reflected()
    assert working.origin == pytest.approx([0.1, 0.2, 0.0])
    assert math.degrees(working.yaw) == pytest.approx(-20.0)


def _edge_csv(path, points):
    path.write_text("name,x,y,z\n" + "".join(f"{n},{x},{y},{z}\n"
                                             for n, (x, y, z) in points.items()))
    return path


def test_points_route(tmp_path):
    yaw = math.radians(15.0)
    R = euler_to_matrix(yaw, 0.0, 0.0)
    origin = np.array([0.3, 0.1, 0.01])
    corners = {"near_left": (0, 0.15, 0), "near_right": (0, -0.15, 0),
               "far_left": (0.05, 0.15, -0.002), "far_right": (0.05, -0.15, -0.002)}
    points = {n: origin + R @ np.array(p) for n, p in corners.items()}
    loc = locate_from_points(read_edge_points(_edge_csv(tmp_path / "e.csv", points)))
    assert loc.origin == pytest.approx(origin)
    assert math.degrees(loc.yaw) == pytest.approx(15.0, abs=1e-9)
    assert loc.height_difference_m == pytest.approx(-0.002)
    assert loc.gap_length_m == pytest.approx(math.hypot(0.05, 0.002))
    assert any("below the near one" in w for w in loc.warnings)
    two = locate_from_points({n: points[n] for n in ("near_left", "near_right")})
    assert math.degrees(two.yaw) == pytest.approx(15.0) and math.isnan(two.plane_rms_m)
    swapped = {**points, "near_left": points["near_right"], "near_right": points["near_left"]}
    with pytest.raises(GeometryError, match="behind the near edge"):
        locate_from_points(swapped)
    with pytest.raises(GeometryError, match="lack far_right"):
        locate_from_points({n: points[n] for n in ("near_left", "near_right", "far_left")})
    (tmp_path / "bad.csv").write_text("name,x,y,z\nnear_middle,0,0,0\n")
    with pytest.raises(InputError, match="unknown point name") as err:
        read_edge_points(tmp_path / "bad.csv")
    assert err.value.line == 2


def _config(tmp_path, track: str) -> str:
    path = tmp_path / "session.toml"
    path.write_text('[session]\nfps = 500.0\ncameras = ["a", "b"]\n\n[track]\n' + track
                    + '\n[body]\nname = "x"\nlength_m = 0.05\nmass_kg = 0.002\n'
                    'hip_height_m = 0.005\nbox_m = [0.05, 0.02, 0.01]\n\n[[body.tags]]\n'
                    'id = 1\nsize_m = 0.01\n'
                    'position_m = [0.0, 0.0, 0.0]\n')
    return path


def test_config_markers_and_located(tmp_path):
    path = _config(tmp_path, 'located = "track.toml"\n\n[[track.markers]]\ntag_id = 7\n'
                   'side_m = 0.01\nsurface = "far"\noffset_m = [0.02, -0.05]\nyaw_deg = 90\n')
    (tmp_path / "track.toml").write_text("[track]\norigin_m = [0.1, 0.2, 0.0]\nyaw_deg = 5\n")
    config = load_config(path)
    assert config.track.origin == pytest.approx([0.1, 0.2, 0.0])
    assert math.degrees(config.track.yaw) == pytest.approx(5.0)
    (marker,) = config.track_markers
    assert (marker.tag_id, marker.surface, math.degrees(marker.yaw)) == (7, "far", 90.0)
    bad = _config(tmp_path, 'origin_m = [0, 0, 0]\n\n[[track.markers]]\ntag_id = 7\n'
                  'side_m = 0.01\nsurface = "side"\noffset_m = [0.02, -0.05]\n')
    with pytest.raises(ConfigError, match=r'session.toml:\d+: track.markers\[0\].surface'):
        load_config(bad)
    both = _config(tmp_path, 'located = "track.toml"\nyaw_deg = 0.0\n')
    with pytest.raises(ConfigError, match=r"track\.located and track\.yaw_deg are both given"):
        load_config(both)
    missing = _config(tmp_path, 'located = "none.toml"\n')
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(missing)


def test_cli_points_writes_a_track_table_a_config_reads(tmp_path):
    points = {"near_left": (0.1, 0.35, 0.0), "near_right": (0.1, 0.05, 0.0),
              "far_left": (0.15, 0.35, 0.0), "far_right": (0.15, 0.05, 0.0)}
    csv_path = _edge_csv(tmp_path / "edges.csv", points)
    out = tmp_path / "track.toml"
    result = runner.invoke(app, ["track", "locate", "--points", str(csv_path), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "origin_m = [0.100000, 0.200000, 0.000000], yaw_deg = 0.0000" in result.output
    again = runner.invoke(app, ["track", "locate", "--points", str(csv_path), "-o", str(out)])
    assert again.exit_code == 1 and "output exists" in again.output
    config = load_config(_config(tmp_path, 'located = "track.toml"\n'))
    assert config.track.origin == pytest.approx([0.1, 0.2, 0.0])
    neither = runner.invoke(app, ["track", "locate"])
    assert neither.exit_code != 0


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    """An animal session with the studio's default hazards (realistic): a gap and a cliff."""
    out = tmp_path_factory.mktemp("locate") / "animal"
    trials = [("gap", TrialSpec(0.04, 0.6, 0.2, n_frames=8)),
              ("cliff", TrialSpec(np.inf, 0.6, 0.2, n_frames=8, phase=0.9))]
    simulate_session(ANIMAL, trials, out, settings=RenderSettings(supersample=2), jobs=2)
    return out


def test_studio_markers_meet_the_accuracy(studio):
    config = load_config(studio / "session.toml")
    assert all(a.tag_id == b.tag_id and a.offset == pytest.approx(b.offset)
               and a.yaw == pytest.approx(b.yaw)
               for a, b in zip(config.track_markers, MARKERS, strict=True))
    truth = config.track  # the studio's true placement (the grid frame)
    loc, _ = locate_session(config, trial="gap")
    assert np.linalg.norm(loc.origin - truth.origin) < 0.5e-3
    assert abs(math.degrees(loc.yaw - truth.yaw)) < 0.2
    assert math.degrees(loc.tilt) < 0.2 and loc.plane_rms_m < 0.3e-3
    assert abs(loc.height_difference_m) < 0.3e-3
    assert loc.gap_length_m == pytest.approx(0.04, abs=0.5e-3)
    assert loc.warnings == ()
    assert (loc.residuals.n_cameras >= 2).all()


def test_cli_studio_cliff_and_located_session(studio):
    out = studio / "track.toml"
    result = runner.invoke(app, ["track", "locate", "--config", str(studio / "session.toml"),
                                 "--trial", "cliff", "--json", "-o", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout.splitlines()[0])
    assert "no far-surface marker" in " ".join(report["warnings"])
    text = (studio / "session.toml").read_text()
    start, end = text.index("origin_m"), text.index("width_m")
    (studio / "located.toml").write_text(text[:start] + 'located = "track.toml"\n'
                                         + text[end:])
    located = load_config(studio / "located.toml").track
    truth = load_config(studio / "session.toml").track
    assert np.linalg.norm(located.origin - truth.origin) < 0.5e-3
    assert abs(math.degrees(located.yaw - truth.yaw)) < 0.2
    assert isinstance(load_config(studio / "located.toml").track_markers[0], TrackMarker)
