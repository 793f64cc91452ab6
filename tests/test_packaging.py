"""The package metadata lists every subpackage (pyproject uses an explicit list)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "packages"])
    src = ROOT / "src"
    found = {".".join(p.parent.relative_to(src).parts) for p in src.rglob("__init__.py")}
    assert found | {"gaptrack.objects"} == listed


def test_shipped_calibration_objects_load():
    from gaptrack.calibration import load_object
    from gaptrack.calibration.objects import OBJECT_DIR

    names = sorted(p.stem for p in OBJECT_DIR.glob("*.toml"))
    assert names == sorted(p.stem for p in (ROOT / "calibration").glob("*.toml"))
    for name in names:
        assert len(load_object(name).tags) >= (9 if name == "accuracy-object" else 20)


def test_shipped_pipeline_configs_load(tmp_path):
    """Every ``pipelines/*.toml`` loads; the session template finds its trial folders and
    takes gap lengths and individuals from its CSV."""
    import math
    import shutil

    from gaptrack.config import load_config

    for path in sorted((ROOT / "pipelines").glob("*.toml")):
        if path.name != "animal-session.toml":
            assert load_config(path).body.tag_ids
    session = tmp_path / "session"
    (session / "trials" / "A1-001").mkdir(parents=True)
    (session / "trials" / "A2-001").mkdir()
    shutil.copy(ROOT / "pipelines" / "animal-session.toml", session)
    (session / "trials.csv").write_text("trial,gap_length_m,individual\n"
                                        "A1-001,0.04,A1\nA2-001,inf,A2\n")
    cfg = load_config(session / "animal-session.toml")
    assert [(t.name, t.gap_length_m, t.individual) for t in cfg.trials] == [
        ("A1-001", 0.04, "A1"), ("A2-001", math.inf, "A2")]
    assert cfg.calibration["images"] == "calibration/{camera}.png"


@pytest.mark.parametrize(("module", "heavy"), [
    ("gaptrack.tags.scan", "pandas"),  # detection workers
    ("gaptrack.session.stages", "matplotlib"),  # session workers
    ("gaptrack.cli", "matplotlib"),
])
def test_start_up_modules_do_not_import_what_they_do_not_use(module, heavy):
    """Every spawned worker and every command imports one of these modules; each heavy
    library would add a third of a second or more to each start-up."""
    import subprocess
    import sys

    code = f"import sys, {module}; print({heavy!r} in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
