"""The command line: thin, one-line errors, machine-readable output."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from gaptrack import __version__
from gaptrack.cli import app
from gaptrack.geometry import Camera
from gaptrack.synth.render import Renderer, finish, tag_quad
from gaptrack.tags import code_list

runner = CliRunner()


def test_version_and_help():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and __version__ in result.output
    for cmd in (["detect"], ["simulate"], ["tags", "list"], ["tags", "print"]):
        assert runner.invoke(app, [*cmd, "--help"]).exit_code == 0


def test_tags_list():
    result = runner.invoke(app, ["tags", "list", "--list", "robust"])
    assert result.exit_code == 0
    assert [int(x) for x in result.output.split()] == list(code_list("robust"))


def test_unknown_list_is_one_line_error():
    result = runner.invoke(app, ["tags", "list", "--list", "nope"])
    assert result.exit_code == 1
    assert "unknown code list" in result.output
    assert "Traceback" not in result.output


@pytest.fixture
def tag_image_file(tmp_path):
    cam = Camera.look_at("cam", [0.02, -0.05, 0.3], [0, 0, 0], width=640, height=480,
                         focal_px=1500.0)
    quads = [tag_quad(2615, 0.02, np.eye(3), [0.0, 0.0, 0.0]),
             tag_quad(1039, 0.02, np.eye(3), [0.04, 0.02, 0.0])]
    image = finish(Renderer(cam, quads, supersample=3, ambient_background=0.7).static_image,
                   rng=np.random.default_rng(0), noise_sigma=1.0)
    path = tmp_path / "cam.png"
    cv2.imwrite(str(path), image)
    return path


def test_detect_writes_parquet_and_json(tag_image_file, tmp_path):
    out = tmp_path / "det.parquet"
    result = runner.invoke(app, ["detect", str(tag_image_file), "-o", str(out), "--json",
                                 "--jobs", "1"])
    assert result.exit_code == 0, result.output
    table = pd.read_parquet(out)
    assert sorted(table.tag_id) == [1039, 2615]
    assert set(table.camera) == {"cam"}
    records = json.loads(result.stdout.strip().splitlines()[-1])
    assert {r["tag_id"] for r in records} == {1039, 2615}
    assert all(len(r["corners"]) == 4 and r["hamming"] == 0 for r in records)
    again = runner.invoke(app, ["detect", str(tag_image_file), "-o", str(out)])
    assert again.exit_code == 1 and "--force" in again.output


def test_detect_bad_inputs_name_the_file(tmp_path):
    missing = tmp_path / "nope.mp4"
    result = runner.invoke(app, ["detect", str(missing), "--json"])
    assert result.exit_code == 1 and str(missing) in result.output
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image")
    result = runner.invoke(app, ["detect", str(junk), "--json"])
    assert result.exit_code == 1 and "not a readable image" in result.output
    assert "Traceback" not in result.output
    truncated = tmp_path / "cut.mp4"
    truncated.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 100)
    result = runner.invoke(app, ["detect", str(truncated), "--json"])
    assert result.exit_code == 1 and str(truncated) in result.output


def test_tags_print_writes_sheet(tmp_path):
    out = tmp_path / "sheet.svg"
    result = runner.invoke(app, ["tags", "print", "1,4,9", "--size-mm", "16", "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert out.exists() and "3 tags" in result.output
    bad = runner.invoke(app, ["tags", "print", "2", "--size-mm", "16", "-o",
                              str(tmp_path / "b.svg")])
    assert bad.exit_code == 1 and "Traceback" not in bad.output


def test_debug_shows_traceback():
    result = runner.invoke(app, ["--debug", "tags", "list", "--list", "nope"])
    assert result.exit_code != 0 and result.exception is not None


@pytest.mark.parametrize(("command", "text"), [
    (["track", "locate"], "[[track.markers]]"),
    (["track", "locate"], "[track] table"),
    (["reconstruct"], "gaptrack[cluster]"),
])
def test_help_keeps_config_table_names(command, text):
    """Rich markup would swallow ``[track]`` and the like in option help."""
    result = runner.invoke(app, [*command, "--help"], terminal_width=200)
    assert result.exit_code == 0
    assert text in " ".join(result.output.replace("│", " ").split())
