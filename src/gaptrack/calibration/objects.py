"""Calibration objects: Lego-brick grids described in Lego units, and plain point lists.

A Lego grid file (TOML, see ``calibration/*.toml``) gives the stud pitch and brick/plate
heights, the baseplate and a list of towers; a tower carries BEEtags whose four corners
and centre are known 3-D points. The object frame has its origin at the baseplate's
corner, x and y along the stud rows, z up from the baseplate's top surface.

A tag's ``face`` says where on its tower it sits (:data:`FACES`): ``top`` (the default)
lies flat on the tower, centred, its front (tag-frame x) along object +x; a side face
(``+x``, ``-x``, ``+y``, ``-y``) carries it upright, centred across the face and with its
printed square (one white cell around the black one) reaching the tower's top edge (or
``level`` printed squares below it, for a second or third tag on a tall face), its
tag-frame z along the face's outward normal and y up (object +z), so that seen from
outside the tag reads upright (:func:`face_rotation`).
"""

from __future__ import annotations

import importlib.util
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from gaptrack.errors import ConfigError, InputError
from gaptrack.tags.placement import TagPlacement


def _object_dir() -> Path:
    """The shipped object definitions: the repository's top-level ``calibration/`` folder,
    installed as the data package ``gaptrack.objects`` (editable installs: the folder)."""
    spec = importlib.util.find_spec("gaptrack.objects")
    if spec is not None and spec.submodule_search_locations:
        return Path(next(iter(spec.submodule_search_locations)))
    return Path(__file__).resolve().parents[3] / "calibration"


OBJECT_DIR = _object_dir()

FACES: dict[str, tuple[float, float, float]] = {
    "top": (0.0, 0.0, 1.0), "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0)}
"""The tower faces a tag may sit on, with their outward normals (object frame)."""

PRINTED_CELLS = 11 / 9
"""Printed side of a tag over its size: the black square's 9 cells and a white one round."""


def face_rotation(face: str) -> NDArray[np.float64]:
    """Tag-to-object rotation of a tag on ``face``: columns tag x, y, z in the object frame.

    ``top``: the identity. A side face: z the outward normal, y object +z (up),
    x = y cross z (to the right, seen from outside).
    """
    n = np.array(FACES[face])
    if face == "top":
        return np.eye(3)
    up = np.array([0.0, 0.0, 1.0])
    return np.column_stack([np.cross(up, n), up, n])


def _face_tag(tag_id: int, size: float, face: str, lo: NDArray, hi: NDArray,
              level: int = 0) -> TagPlacement | str:
    """The placement of a tag on a tower face (a side tag ``level`` printed squares below
    the top edge), or why it does not fit."""
    mid = (lo + hi) / 2
    if face == "top":
        if size > min(hi[0] - lo[0], hi[1] - lo[1]) + 1e-12:
            return "larger than the tower top"
        return TagPlacement(tag_id, size, np.eye(3), np.array([mid[0], mid[1], hi[2]]))
    axis = 0 if face[1] == "x" else 1
    width = hi[1 - axis] - lo[1 - axis]
    printed = size * PRINTED_CELLS
    if size > width + 1e-12 or (level + 1) * printed > hi[2] + 1e-12:
        return (f"larger than the tower's {face} face ({1e3 * width:g} mm wide, "
                f"{1e3 * hi[2]:g} mm high; the printed tag is {1e3 * printed:g} mm"
                + (f", at level {level}" if level else "") + ")")
    centre = mid.copy()
    centre[axis] = hi[axis] if face[0] == "+" else lo[axis]
    centre[2] = hi[2] - (level + 0.5) * printed
    return TagPlacement(tag_id, size, face_rotation(face), centre)


@dataclass(frozen=True)
class Tower:
    """An axis-aligned box of bricks in the object frame: min and max corners (m)."""

    lo: NDArray[np.float64]
    hi: NDArray[np.float64]


@dataclass(frozen=True)
class CalibrationObject:
    """Known 3-D points, optionally carried by tags (for calibration from images).

    Attributes
    ----------
    name : str
    labels : list of str
        One label per point: ``"<tag_id>:<corner 0-3 | c>"`` for tag points.
    points : ndarray, shape (N, 3)
        Object-frame coordinates (m).
    tags : tuple of TagPlacement
    towers : tuple of Tower
        Boxes to render (Lego grids only); the baseplate is ``towers[0]``.
    """

    name: str
    labels: list[str]
    points: NDArray[np.float64]
    tags: tuple[TagPlacement, ...] = ()
    towers: tuple[Tower, ...] = ()
    albedo: float = 0.5

    def tag_points(self, tag_id: int) -> NDArray[np.float64]:
        """Corners then centre of one tag, shape (5, 3)."""
        for tag in self.tags:
            if tag.tag_id == tag_id:
                return np.vstack([tag.corners(), tag.centre])
        raise ConfigError(f"object {self.name!r} has no tag {tag_id}")


def _get(table: dict, key: str, path: Path, kind: type | tuple[type, ...], where: str = ""):
    if key not in table:
        raise ConfigError(f"missing key {where}{key!r}", path=path)
    value = table[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        raise ConfigError(f"key {where}{key!r} has the wrong type ({type(value).__name__})",
                          path=path)
    return value


def _pair(table: dict, key: str, path: Path, where: str) -> tuple[float, float]:
    value = _get(table, key, path, list, where)
    if len(value) != 2 or not all(isinstance(v, int | float) for v in value):
        raise ConfigError(f"key {where}{key!r} must be a pair of numbers", path=path)
    return float(value[0]), float(value[1])


def object_file(source: str | Path) -> Path:
    """The file of a calibration object: ``source`` itself, or the shipped definition of
    that name in the repository's ``calibration/`` folder."""
    path = Path(source)
    if not path.exists() and not path.suffix and (OBJECT_DIR / f"{path.name}.toml").exists():
        return OBJECT_DIR / f"{path.name}.toml"
    return path


def load_object(source: str | Path) -> CalibrationObject:
    """Load a calibration object: a Lego grid ``.toml``, a point list ``.csv``, or the name
    of a definition in the repository's ``calibration/`` folder (e.g. ``lego-grid-animal``).
    """
    path = object_file(source)
    if not path.is_file():
        raise InputError("no such calibration object", path=path,
                         hint=f"give a .toml or .csv file, or a name from {OBJECT_DIR}")
    if path.suffix.lower() == ".csv":
        return _load_points_csv(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"malformed TOML: {err}", path=path) from err
    if "tag" in data and "lego" not in data:
        return _tag_board(data, path)
    return _lego_grid(data, path)


def _tag_board(data: dict, path: Path) -> CalibrationObject:
    """Tags at known poses (``[[tag]]``: id, size_mm, position_mm, rotation_deg)."""
    from gaptrack.geometry.rotations import euler_to_matrix

    tags = []
    for k, spec in enumerate(_get(data, "tag", path, list)):
        where = f"tag[{k}]."
        position = _get(spec, "position_mm", path, list, where)
        angles = spec.get("rotation_deg", [0.0, 0.0, 0.0])
        if len(position) != 3 or len(angles) != 3:
            raise ConfigError(f"{where}position_mm and rotation_deg need three numbers",
                              path=path)
        R = euler_to_matrix(*np.radians(np.asarray(angles, dtype=float)))
        tags.append(TagPlacement(int(_get(spec, "id", path, int, where)),
                                 float(_get(spec, "size_mm", path, (int, float), where)) / 1000,
                                 R, np.asarray(position, dtype=float) / 1000))
    if len({t.tag_id for t in tags}) != len(tags):
        raise ConfigError("a tag ID appears twice", path=path)
    labels = [f"{t.tag_id}:c" for t in tags]
    return CalibrationObject(str(data.get("name", path.stem)), labels,
                             np.array([t.centre for t in tags]), tuple(tags))


def _lego_grid(data: dict, path: Path) -> CalibrationObject:
    lego = _get(data, "lego", path, dict)
    pitch = float(_get(lego, "stud_pitch_mm", path, (int, float), "lego.")) / 1000
    brick = float(_get(lego, "brick_height_mm", path, (int, float), "lego.")) / 1000
    plate = float(_get(lego, "plate_height_mm", path, (int, float), "lego.")) / 1000
    base = _get(data, "baseplate", path, dict)
    studs = _pair(base, "studs", path, "baseplate.")
    base_plates = int(_get(base, "plates", path, int, "baseplate."))
    towers = [Tower(np.array([0.0, 0.0, -base_plates * plate]),
                    np.array([studs[0] * pitch, studs[1] * pitch, 0.0]))]
    tags: list[TagPlacement] = []
    for k, tower in enumerate(_get(data, "tower", path, list)):
        where = f"tower[{k}]."
        at = _pair(tower, "at", path, where)
        foot = _pair(tower, "footprint", path, where)
        height = (int(_get(tower, "bricks", path, int, where)) * brick
                  + int(tower.get("plates", 0)) * plate)
        lo = np.array([at[0] * pitch, at[1] * pitch, 0.0])
        hi = np.array([(at[0] + foot[0]) * pitch, (at[1] + foot[1]) * pitch, height])
        if hi[0] > studs[0] * pitch + 1e-12 or hi[1] > studs[1] * pitch + 1e-12 or min(at) < 0:
            raise ConfigError(f"{where[:-1]} does not fit on the baseplate", path=path)
        if height > 0:
            towers.append(Tower(lo, hi))
        specs = []  # (where, id, size, face, level)
        if "tag_id" in tower:
            specs.append((where, int(_get(tower, "tag_id", path, int, where)),
                          float(_get(tower, "tag_size_mm", path, (int, float), where)),
                          tower.get("face", "top"), 0))
        for j, spec in enumerate(_get(tower, "tag", path, list, where) if "tag" in tower
                                 else []):
            at_tag = f"{where}tag[{j}]."
            if not isinstance(spec, dict):
                raise ConfigError(f"{at_tag[:-1]} must be a table (id, size_mm, face)",
                                  path=path)
            level = spec.get("level", 0)
            if not isinstance(level, int) or isinstance(level, bool) or level < 0:
                raise ConfigError(f"{at_tag}level must be a whole number from 0 (printed "
                                  "squares below the tower's top edge)", path=path)
            specs.append((at_tag, int(_get(spec, "id", path, int, at_tag)),
                          float(_get(spec, "size_mm", path, (int, float), at_tag)),
                          spec.get("face", "top"), level))
        for at_tag, tag_id, size_mm, face, level in specs:
            if face not in FACES:
                raise ConfigError(f"{at_tag}face is {face!r}; faces: {', '.join(FACES)}",
                                  path=path)
            if level and face == "top":
                raise ConfigError(f"{at_tag}level is for side faces only", path=path)
            placed = _face_tag(tag_id, size_mm / 1000, face, lo, hi, level)
            if isinstance(placed, str):
                raise ConfigError(f"{at_tag}tag {tag_id} is {placed}", path=path)
            tags.append(placed)
    ids = [t.tag_id for t in tags]
    if len(set(ids)) != len(ids):
        raise ConfigError("a tag ID appears twice in the object", path=path)
    labels, points = [], []
    for tag in tags:
        for i, corner in enumerate(tag.corners()):
            labels.append(f"{tag.tag_id}:{i}")
            points.append(corner)
        labels.append(f"{tag.tag_id}:c")
        points.append(tag.centre)
    return CalibrationObject(str(data.get("name", path.stem)), labels, np.array(points),
                             tuple(tags), tuple(towers), float(base.get("albedo", 0.5)))


def _load_points_csv(path: Path) -> CalibrationObject:
    try:
        df = pd.read_csv(path)
    except (pd.errors.ParserError, UnicodeDecodeError, pd.errors.EmptyDataError) as err:
        raise InputError(f"not a readable CSV point list ({err})", path=path) from err
    missing = [c for c in ("x", "y", "z") if c not in df.columns]
    if missing:
        raise InputError(f"point list lacks column(s) {', '.join(missing)}", path=path,
                         hint="the first line must be the header x,y,z (metres)")
    xyz = df[["x", "y", "z"]].to_numpy(dtype=float)
    labels = [str(i) for i in range(len(df))]
    return CalibrationObject(path.stem, labels, xyz)
