"""The package metadata lists every subpackage (pyproject uses an explicit list)."""

from __future__ import annotations

import tomllib
from pathlib import Path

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
