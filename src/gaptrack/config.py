"""Pipeline configuration (``pipelines/*.toml``): cameras, track placement, body, trials.

::

    [session]
    fps = 500.0
    cameras = ["dorsal1", "dorsal2", "lateral"]
    frame_offsets = { lateral = 2 }   # frame f of that video shows trial frame f - 2
    codebook = "master"               # list to decode tags with (or the body's IDs)
    min_tag_side_px = 10.0            # smallest tag side to search for (see below)

    [track]                 # the track frame in the calibration frame
    origin_m = [0.10, 0.12, 0.0]      # near edge, centreline, surface height
    yaw_deg = 0.0                     # direction of track +x, about calibration z
    # located = "track.toml"          # instead of origin_m and yaw_deg: the [track] table
                                      # written by `gaptrack track locate` (relative path)
    width_m = 0.30
    gap_depth_m = 0.035

    [[track.markers]]       # optional: BEEtags on the track surfaces, for `track locate`
    tag_id = 33
    side_m = 0.012                    # side of the tag's outer black square
    surface = "near"                  # "near" or "far"
    offset_m = [-0.02, 0.07]          # tag centre: x from the surface's gap edge (near:
                                      # the track's x; far: x minus the gap length), y
    yaw_deg = 0.0                     # optional: the tag's front from track +x toward +y

    [body]                  # see gaptrack.body.model
    ...

    [individuals.A1]        # optional: one body per individual, overriding [body]
    length_m = 0.047                  # any [body] key: length_m, mass_kg, hip_height_m,
    head_m = [0.0235, 0.0, 0.0]       # head_m, shape, ...; [body] holds the defaults
    [[individuals.A1.tags]]           # the individual's tags (replace those of [body])
    id = 12
    size_m = 0.016
    position_m = [0.002, 0.0, 0.004]  # tag-to-CoM pose of this individual's tag
    rotation_deg = [3.0, 0.0, 0.0]

    [[trial]]               # optional: trials of a session, one table each
    name = "t01"
    folder = "trials/t01"             # relative to this file
    gap_length_m = 0.04               # or inf for a cliff; absent: no kinematics, no outcome
    individual = "A1"                 # optional: who ran it (statistics per individual)
    condition = "tail on"             # optional: experimental condition (statistics compare
                                      # two conditions, e.g. tail on / tail off)

    [trials]                # optional: trials by folder (may be combined with [[trial]])
    pattern = "trials/*"              # glob relative to this file; each folder is one trial,
                                      # named after the folder, holding one video per camera
    gap_length_m = 0.04               # optional: the gap length of every folder
    table = "trials.csv"              # optional: values per folder, overriding the default

``trials.table`` is a CSV file with a header row and the columns ``trial`` (a folder name
the pattern matches), ``gap_length_m`` (a number or ``inf``; an empty cell takes the
``[trials]`` default) and optionally ``individual`` and ``condition``; other columns are
ignored. Trial names must be unique across ``[[trial]]`` and the folders.

With ``[individuals.<name>]`` tables, each trial is reconstructed with its individual's
body: the one its ``individual`` names (``[[trial]]`` or the trials table), else the one
whose tags the trial's detections show (:func:`gaptrack.reconstruct.run.identify_individual`;
tags of no individual or of several make that trial fail with the reason, never a
default). An individual's table takes every key of ``[body]`` it does not give; its
``[[individuals.<name>.tags]]`` replace the default tags, its
``[[individuals.<name>.segments]]`` the default hinged segments (a tail), and a shape key
replaces the default shape (``box_m`` a default ``shape_points``; ``width_m``/``height_m`` a
default box or point cloud). No two individuals may carry the same tag ID, on the body or
on a segment; detection looks for all of them, segment tags included. Without individuals
``[body]`` is the one body of every trial and ``individual`` only a label.

``session.min_tag_side_px`` is the smallest side, in pixels, a tag shows in any camera.
Smaller quads are not searched for; from 24 px the full-frame search runs on a
half-resolution image (from 48 px a quarter), which makes it several times faster. Set it
to about half the smallest side your tags show: a tag seen at a steep angle looks
narrower.

Errors read ``file:line: message`` and name the key (a key that is absent: the line of its
table). A malformed per-trial value (gap length, individual, in ``[[trial]]`` or the CSV;
an individual that is not one of ``[individuals]``)
does not stop loading: it is kept in that trial's :attr:`TrialEntry.problem` so that a
session run reports it for that trial only and runs the others.
"""

from __future__ import annotations

import csv
import glob
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gaptrack.body.model import RigidBody, load_body
from gaptrack.errors import ConfigError, InputError
from gaptrack.geometry.rotations import rotation_about
from gaptrack.kinematics.classify import ClassifyOptions
from gaptrack.tags.codebook import LIST_NAMES


@dataclass(frozen=True)
class TrackPlacement:
    """Where the track frame lies in the calibration frame: ``X_cal = R X_track + origin``."""

    origin: NDArray[np.float64]
    yaw: float
    width_m: float = 0.30
    gap_depth_m: float = float("nan")

    @property
    def R(self) -> NDArray[np.float64]:
        return rotation_about("z", self.yaw)

    def to_track(self, points_cal: NDArray) -> NDArray:
        """Calibration-frame points (..., 3) in the track frame."""
        return (np.asarray(points_cal) - self.origin) @ self.R

    def rotation_to_track(self, R_cal: NDArray) -> NDArray:
        """A rotation expressed in the calibration frame, re-expressed in the track frame."""
        return self.R.T @ R_cal

    def reflected(self) -> TrackPlacement:
        """This placement, given in a mirrored (left-handed) calibration frame, in its
        right-handed working frame (``y`` negated, ``gaptrack.calibration.dlt.MIRROR``):
        origin ``y`` and yaw negated, so the track keeps its origin, its +x direction and
        its z (up) and is right-handed."""
        return replace(self, origin=self.origin * np.array([1.0, -1.0, 1.0]), yaw=-self.yaw)


@dataclass(frozen=True)
class TrackMarker:
    """A BEEtag stuck flat on a track surface at a known place (``[[track.markers]]``).

    Attributes
    ----------
    tag_id : int
    side_m : float
        Side of the tag's outer black square.
    surface : str
        ``"near"`` or ``"far"``.
    offset : ndarray, shape (2,)
        The tag centre's ``x`` measured from its surface's gap edge (near: the track's
        ``x``; far: the track's ``x`` minus the gap length) and its ``y`` from the centreline.
    yaw : float
        The tag's front (tag-frame +x) from track +x toward +y (rad).
    """

    tag_id: int
    side_m: float
    surface: str
    offset: NDArray[np.float64]
    yaw: float = 0.0


@dataclass(frozen=True)
class TrialEntry:
    """One trial of a session: its folder of videos and what is known about it.

    ``problem`` is empty, or says (``file:line: message``) why a per-trial value is
    malformed; ``gap_length_m`` is then NaN. ``condition`` is the trial's experimental
    condition (e.g. ``tail on``; empty when not given), copied into its trial table.
    """

    name: str
    folder: Path
    gap_length_m: float
    individual: str = ""
    problem: str = ""
    condition: str = ""


@dataclass(frozen=True)
class PipelineConfig:
    """A parsed pipeline config (see the module docstring).

    ``individuals`` maps each individual's name to its body (``[individuals.<name>]``);
    ``body`` is then the first individual's (for commands that take one body), and a
    session reconstructs each trial with :meth:`for_individual`.
    """

    path: Path
    fps: float
    cameras: tuple[str, ...]
    track: TrackPlacement
    body: RigidBody
    frame_offsets: dict[str, int] = field(default_factory=dict)
    codebook: str | None = None
    min_tag_side_px: float = 10.0
    trials: tuple[TrialEntry, ...] = ()
    calibration: Mapping = field(default_factory=dict)
    classify: Mapping = field(default_factory=dict)
    track_markers: tuple[TrackMarker, ...] = ()
    individuals: Mapping[str, RigidBody] = field(default_factory=dict)

    def offset(self, camera: str) -> int:
        return self.frame_offsets.get(camera, 0)

    @property
    def tag_ids(self) -> list[int]:
        """Every tag ID of the config's bodies (the body's and every individual's, on the
        body and on its segments), sorted: the IDs detection looks for."""
        ids = set(self.body.all_tag_ids)
        for body in self.individuals.values():
            ids.update(body.all_tag_ids)
        return sorted(ids)

    def for_individual(self, name: str) -> PipelineConfig:
        """This config with the body of the individual ``name``.

        Raises
        ------
        ConfigError
            If the config defines no individual of that name.
        """
        if name not in self.individuals:
            raise ConfigError(f"individual {name!r} is not one of [individuals] "
                              f"({', '.join(self.individuals) or 'none defined'})",
                              path=self.path, hint="name one of them, or add its body")
        return replace(self, body=self.individuals[name])

    def for_calibration(self, mirrored: bool) -> PipelineConfig:
        """This config for a calibration whose object frame is ``mirrored`` (or not): the
        track placement in the calibration's working frame (:meth:`TrackPlacement.reflected`)."""
        return replace(self, track=self.track.reflected()) if mirrored else self


_HEADER = re.compile(r"^\s*(\[\[?)([^\[\]]+)\]\]?\s*(?:#.*)?$")
_SEGMENT = re.compile(r"(.+?)\[(\d+)\]")


def line_of(text: str, key: str) -> int:
    """Line (from 1) of a dotted ``key`` in TOML ``text``.

    ``key`` is e.g. ``session.fps``, ``trial[3].gap_length_m`` (the fourth ``[[trial]]``)
    or ``body.tags[0].id``. An absent key gives the line of its table's header, an absent
    table that of its parent (the document: line 1).
    """
    lines = text.splitlines()
    spans: dict[tuple[str, int | None], tuple[int, int]] = {}
    counts: dict[str, int] = {}
    start, name = 1, ("", None)
    for number, line in enumerate(lines, 1):
        match = _HEADER.match(line)
        if match is None:
            continue
        spans.setdefault(name, (start, number))
        table = re.sub(r"[\s\"']", "", match[2])
        index = None
        if match[1] == "[[":
            index = counts.get(table, 0)
            counts[table] = index + 1
        start, name = number, (table, index)
    spans.setdefault(name, (start, len(lines) + 1))
    parts = [(m[1], int(m[2])) if (m := _SEGMENT.fullmatch(seg)) else (seg, None)
             for seg in key.split(".")]
    while parts:
        own = (".".join(n for n, _ in parts), parts[-1][1])
        if own in spans:
            return spans[own][0]
        parent = (".".join(n for n, _ in parts[:-1]), parts[-2][1] if len(parts) > 1 else None)
        if parent in spans:
            first, stop = spans[parent]
            assignment = re.compile(rf"^\s*[\"']?{re.escape(parts[-1][0])}[\"']?\s*=")
            for number in range(first, stop):
                if assignment.match(lines[number - 1]):
                    return number
            if parent[0]:
                return first
        parts = parts[:-1]
    return 1


@dataclass(frozen=True)
class _Source:
    """The config file being parsed: errors and problems located by key."""

    path: Path
    text: str

    def at(self, key: str) -> str:
        return f"{self.path}:{line_of(self.text, key)}"

    def error(self, message: str, key: str, hint: str | None = None) -> ConfigError:
        return ConfigError(message, hint=hint, path=self.path, line=line_of(self.text, key),
                           key=key)


def _syntax_error(err: tomllib.TOMLDecodeError, text: str, path: Path) -> ConfigError:
    """tomllib's message as ``file:line: malformed TOML: ... (column C): <the line>``."""
    message = str(err)
    match = re.search(r"\s*\(at line (\d+), column (\d+)\)$", message)
    lines = text.splitlines()
    if match is None:
        return ConfigError(f"malformed TOML: {message}", path=path, line=max(len(lines), 1))
    line = int(match[1])
    shown = lines[line - 1].strip() if line <= len(lines) else ""
    return ConfigError(f"malformed TOML: {message[:match.start()]} (column {match[2]}): "
                       f"{shown!r}", path=path, line=line)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _table(data: Mapping, key: str, src: _Source, *, required: bool = True) -> Mapping:
    value = data.get(key)
    if value is None and not required:
        return {}
    if not isinstance(value, dict):
        raise src.error(f"missing table [{key}]" if value is None else
                        f"{key} must be a table ([{key}])", key)
    return value


def _number(table: Mapping, key: str, prefix: str, src: _Source,
            default: float | None = None, *, positive: bool = True) -> float:
    """``table[key]`` as a float; ``default`` when absent (None: the key is required)."""
    if key not in table:
        if default is None:
            raise src.error(f"missing key {prefix}{key}", prefix + key)
        return default
    value = table[key]
    if not _is_number(value) or (positive and not value > 0):
        kind = "a positive number" if positive else "a number"
        raise src.error(f"{prefix}{key} must be {kind} (got {value!r})", prefix + key)
    return float(value)


def _gap_length(value: object) -> tuple[float, str]:
    """A gap length from TOML or CSV (number, ``inf``), or NaN and what is wrong with it."""
    try:
        gap = float(value) if isinstance(value, str) or _is_number(value) else float("nan")
    except ValueError:
        gap = float("nan")
    if gap > 0:
        return gap, ""
    return float("nan"), f"gap_length_m must be a positive number or inf (got {value!r})"


def load_config(path: str | Path) -> PipelineConfig:
    """Read and check a pipeline TOML file (see the module docstring).

    Raises
    ------
    InputError
        The file is missing or unreadable.
    ConfigError
        Malformed TOML or a malformed session-wide value, as ``file:line: message``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("no such config file", path=path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read config ({err})", path=path) from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise _syntax_error(err, text, path) from err
    src = _Source(path, text)
    try:
        return _parse(data, src)
    except ConfigError as err:
        if err.line is not None or err.key is None:
            raise
        raise src.error(err.message, err.key, err.hint) from err


def _parse(data: Mapping, src: _Source) -> PipelineConfig:
    session = _table(data, "session", src)
    fps = _number(session, "fps", "session.", src)
    cameras = session.get("cameras")
    if not isinstance(cameras, list) or not cameras or not all(isinstance(c, str)
                                                              for c in cameras):
        raise src.error(f"session.cameras must be a non-empty list of names (got {cameras!r})",
                        "session.cameras")
    offsets = session.get("frame_offsets", {})
    if not isinstance(offsets, dict) or not all(isinstance(v, int) and not isinstance(v, bool)
                                                for v in offsets.values()):
        raise src.error("session.frame_offsets must map camera names to integers",
                        "session.frame_offsets")
    unknown = sorted(set(offsets) - set(cameras))
    if unknown:
        raise src.error(f"session.frame_offsets names unknown camera(s) {unknown}",
                        "session.frame_offsets")
    codebook = session.get("codebook")
    if codebook is not None and codebook not in LIST_NAMES:
        raise src.error(f"session.codebook must be one of {', '.join(LIST_NAMES)} "
                        f"(got {codebook!r})", "session.codebook",
                        hint="or leave it out to decode only the body's tag IDs")
    min_side = _number(session, "min_tag_side_px", "session.", src, 10.0)
    track = _table(data, "track", src)
    origin, yaw = _placement(track, src)
    placement = TrackPlacement(origin, yaw, _number(track, "width_m", "track.", src, 0.30),
                               _number(track, "gap_depth_m", "track.", src, float("nan")))
    individuals_spec = _table(data, "individuals", src, required=False)
    defaults = _table(data, "body", src, required=not individuals_spec)
    individuals = _individuals(individuals_spec, defaults, src)
    body = (next(iter(individuals.values())) if individuals
            else load_body(defaults, path=src.path))
    classify = _table(data, "classify", src, required=False)
    options = {f.name for f in fields(ClassifyOptions)}
    for key, value in classify.items():
        if key not in options:
            raise src.error(f"unknown classify option classify.{key} (options: "
                            f"{', '.join(sorted(options))})", f"classify.{key}")
        if not _is_number(value):
            raise src.error(f"classify.{key} must be a number (got {value!r})",
                            f"classify.{key}")
    trials = _trials(data, src)
    if individuals:
        trials = tuple(_check_individual(t, individuals, src) for t in trials)
    if not math.isfinite(placement.gap_depth_m) and any(
            math.isfinite(t.gap_length_m) for t in trials):
        raise src.error("track.gap_depth_m is missing: trials with a gap length need the "
                        "gap's depth for the floor-contact test", "track.gap_depth_m",
                        hint="give the depth of the gap in metres, e.g. gap_depth_m = 0.035")
    return PipelineConfig(src.path, fps, tuple(cameras), placement, body, dict(offsets),
                          codebook, min_side, trials,
                          _table(data, "calibration", src, required=False), classify,
                          _markers(track, src), individuals)


def _individuals(spec: Mapping, defaults: Mapping, src: _Source) -> dict[str, RigidBody]:
    """The bodies of ``[individuals.<name>]``, each its table over the ``[body]`` defaults.

    Raises
    ------
    ConfigError
        For a malformed body, or a tag ID on two individuals (naming both and the ID).
    """
    bodies: dict[str, RigidBody] = {}
    owner: dict[int, str] = {}
    for name, own in spec.items():
        where = f"individuals.{name}"
        if not isinstance(own, dict):
            raise src.error(f"{where} must be a table ([{where}])", where)
        if "name" in own:
            raise src.error(f"{where}.name: an individual is named by its table's key",
                            f"{where}.name", hint=f"drop the key; [{where}] names {name!r}")
        merged = {k: v for k, v in defaults.items() if k != "name"}
        if "width_m" in own or "height_m" in own:
            merged.pop("box_m", None)
            merged.pop("shape_points", None)
        if "box_m" in own:
            merged.pop("shape_points", None)
        body = load_body({**merged, **own, "name": name}, path=src.path, prefix=where)
        for tag_id in body.all_tag_ids:
            if tag_id in owner:
                raise src.error(f"tag {tag_id} is on individuals {owner[tag_id]!r} and "
                                f"{name!r}", f"{where}.tags",
                                hint="give every individual its own tag IDs (the session "
                                "tells trials apart by them)")
            owner[tag_id] = name
        bodies[str(name)] = body
    return bodies


def _check_individual(trial: TrialEntry, individuals: Mapping[str, RigidBody],
                      src: _Source) -> TrialEntry:
    """``trial``, with a problem if it names an individual that has no body."""
    if not trial.individual or trial.individual in individuals:
        return trial
    problem = (f"{src.path}: trial {trial.name}: individual {trial.individual!r} is not one "
               f"of [individuals] ({', '.join(individuals)})")
    return replace(trial, problem="; ".join(p for p in (trial.problem, problem) if p))


def _origin_yaw(track: Mapping, src: _Source, prefix: str = "track."
                ) -> tuple[NDArray[np.float64], float]:
    origin = track.get("origin_m", [0.0, 0.0, 0.0])
    if not isinstance(origin, list) or len(origin) != 3 or not all(map(_is_number, origin)):
        raise src.error(f"{prefix}origin_m must be a list of three numbers (got {origin!r})",
                        prefix + "origin_m")
    return (np.asarray(origin, dtype=float),
            math.radians(_number(track, "yaw_deg", prefix, src, 0.0, positive=False)))


def _placement(track: Mapping, src: _Source) -> tuple[NDArray[np.float64], float]:
    """Origin and yaw of ``[track]``: its own ``origin_m``, ``yaw_deg``, or those of the
    ``[track]`` table of the file ``located`` names (``gaptrack track locate -o``)."""
    if "located" not in track:
        return _origin_yaw(track, src)
    name = track["located"]
    if not isinstance(name, str) or not name:
        raise src.error(f"track.located must be a file name (got {name!r})", "track.located")
    given = [k for k in ("origin_m", "yaw_deg") if k in track]
    if given:
        raise src.error(f"track.located and track.{given[0]} are both given", "track.located",
                        hint="keep one: the located file or the hand-typed placement")
    path = src.path.parent / name
    try:
        text = path.read_text()
        located = tomllib.loads(text)
    except (OSError, UnicodeDecodeError) as err:
        raise src.error(f"track.located: cannot read {path} ({err})", "track.located",
                        hint="write it with `gaptrack track locate ... -o` first") from err
    except tomllib.TOMLDecodeError as err:
        raise _syntax_error(err, text, path) from err
    other = _Source(path, text)
    table = _table(located, "track", other)
    missing = [k for k in ("origin_m", "yaw_deg") if k not in table]
    if missing:
        raise other.error(f"missing key track.{missing[0]}", f"track.{missing[0]}",
                          hint="the file `gaptrack track locate -o` writes has both")
    return _origin_yaw(table, other)


def _markers(track: Mapping, src: _Source) -> tuple[TrackMarker, ...]:
    """The ``[[track.markers]]`` entries."""
    listed = track.get("markers", [])
    if not isinstance(listed, list) or not all(isinstance(e, dict) for e in listed):
        raise src.error("track.markers must be a list of [[track.markers]] tables",
                        "track.markers")
    markers, seen = [], set()
    for k, entry in enumerate(listed):
        where = f"track.markers[{k}]."
        unknown = sorted(set(entry) - {"tag_id", "side_m", "surface", "offset_m", "yaw_deg"})
        if unknown:
            raise src.error(f"unknown key {where}{unknown[0]} (keys: tag_id, side_m, surface, "
                            "offset_m, yaw_deg)", where + unknown[0])
        tag_id = entry.get("tag_id")
        if not isinstance(tag_id, int) or isinstance(tag_id, bool) or tag_id < 0:
            raise src.error(f"{where}tag_id must be a tag ID (got {tag_id!r})", where + "tag_id")
        if tag_id in seen:
            raise src.error(f"tag {tag_id} is listed twice in [[track.markers]]",
                            where + "tag_id", hint="give every marker its own tag")
        seen.add(tag_id)
        surface = entry.get("surface")
        if surface not in ("near", "far"):
            raise src.error(f'{where}surface must be "near" or "far" (got {surface!r})',
                            where + "surface")
        offset = entry.get("offset_m")
        if not isinstance(offset, list) or len(offset) != 2 or not all(map(_is_number, offset)):
            raise src.error(f"{where}offset_m must be a list of two numbers, [x, y] (got "
                            f"{offset!r})", where + "offset_m")
        markers.append(TrackMarker(
            tag_id, _number(entry, "side_m", where, src), surface,
            np.asarray(offset, dtype=float),
            math.radians(_number(entry, "yaw_deg", where, src, 0.0, positive=False))))
    return tuple(markers)


def _trials(data: Mapping, src: _Source) -> tuple[TrialEntry, ...]:
    """The ``[[trial]]`` entries, then the folders of ``[trials]``; names unique."""
    entries: list[TrialEntry] = []
    defined: dict[str, str] = {}

    def add(entry: TrialEntry, where: str, key: str) -> None:
        if entry.name in defined:
            raise src.error(f"trial {entry.name!r} is defined twice: {defined[entry.name]} "
                            f"and {where}", key, hint="give every trial its own name")
        defined[entry.name] = where
        entries.append(entry)

    listed = data.get("trial", [])
    if not isinstance(listed, list) or not all(isinstance(e, dict) for e in listed):
        raise src.error("trial must be a list of [[trial]] tables", "trial")
    base = src.path.parent
    for k, entry in enumerate(listed):
        where = f"trial[{k}]."
        for key in ("name", "folder"):
            if not isinstance(entry.get(key), str) or not entry[key]:
                raise src.error(f"{where}{key} must be given as a non-empty string "
                                f"(got {entry.get(key)!r})", where + key)
        problems = []
        gap, problem = (_gap_length(entry["gap_length_m"]) if "gap_length_m" in entry
                        else (float("nan"), ""))
        if problem:
            problems.append(f"{src.at(where + 'gap_length_m')}: {where}{problem}")
        individual = entry.get("individual", "")
        if not isinstance(individual, str | int) or isinstance(individual, bool):
            problems.append(f"{src.at(where + 'individual')}: {where}individual must be a "
                            f"name (got {individual!r})")
            individual = ""
        condition = entry.get("condition", "")
        if not isinstance(condition, str):
            problems.append(f"{src.at(where + 'condition')}: {where}condition must be a "
                            f"name (got {condition!r})")
            condition = ""
        add(TrialEntry(entry["name"], base / entry["folder"], gap, str(individual),
                       "; ".join(problems), condition.strip()),
            f"{src.at(where + 'name')} ([[trial]])", where + "name")
    spec = _table(data, "trials", src, required=False)
    if not spec:
        return tuple(entries)
    unknown = sorted(set(spec) - {"pattern", "gap_length_m", "table"})
    if unknown:
        raise src.error(f"unknown key trials.{unknown[0]} (keys: pattern, gap_length_m, "
                        "table)", f"trials.{unknown[0]}")
    pattern = spec.get("pattern")
    if not isinstance(pattern, str) or not pattern:
        raise src.error(f"trials.pattern must be a folder pattern such as \"trials/*\" "
                        f"(got {pattern!r})", "trials.pattern")
    folders = sorted(p for p in (base / f for f in glob.glob(pattern, root_dir=base))
                     if p.is_dir())
    if not folders:
        raise src.error(f"trials.pattern {pattern!r} matches no folder in {base}",
                        "trials.pattern")
    default = float("nan")
    if "gap_length_m" in spec:
        default, problem = _gap_length(spec["gap_length_m"])
        if problem:
            raise src.error(f"trials.{problem}", "trials.gap_length_m")
    rows = {}
    if "table" in spec:
        if not isinstance(spec["table"], str):
            raise src.error(f"trials.table must be a CSV file name (got {spec['table']!r})",
                            "trials.table")
        rows = _trial_table(base / spec["table"], {f.name for f in folders}, src)
    for folder in folders:
        line, gap_text, individual, condition = rows.get(folder.name, (0, "", "", ""))
        gap, problem = _gap_length(gap_text) if gap_text else (default, "")
        if problem:
            problem = f"{base / spec['table']}:{line}: trial {folder.name}: {problem}"
        add(TrialEntry(folder.name, folder, gap, individual, problem, condition),
            f"folder {folder} ({src.at('trials.pattern')}, trials.pattern)", "trials.pattern")
    return tuple(entries)


def _trial_table(path: Path, folders: set[str], src: _Source
                 ) -> dict[str, tuple[int, str, str, str]]:
    """Rows of ``trials.table``: folder name -> (line, gap length text, individual,
    condition)."""
    try:
        with path.open(newline="") as file:
            reader = csv.DictReader(file)
            header = [c.strip() for c in reader.fieldnames or []]
            reader.fieldnames = header
            missing = [c for c in ("trial", "gap_length_m") if c not in header]
            if missing:
                raise ConfigError(f"missing column(s) {', '.join(missing)} (columns: "
                                  f"{', '.join(header) or 'none'})", path=path, line=1,
                                  hint="the header row needs trial,gap_length_m[,individual]"
                                       "[,condition]")
            rows: dict[str, tuple[int, str, str, str]] = {}
            for row in reader:
                line = reader.line_num
                name = (row["trial"] or "").strip()
                if name not in folders:
                    raise ConfigError(f"no folder named {name!r} matches trials.pattern "
                                      f"({src.at('trials.pattern')})", path=path, line=line)
                if name in rows:
                    raise ConfigError(f"trial {name!r} is listed twice (lines "
                                      f"{rows[name][0]} and {line})", path=path, line=line)
                rows[name] = (line, (row["gap_length_m"] or "").strip(),
                              (row.get("individual") or "").strip(),
                              (row.get("condition") or "").strip())
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise src.error(f"trials.table: cannot read {path} ({err})", "trials.table") from err
    return rows
