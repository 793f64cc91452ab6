"""Content-hash caching of pipeline stages: file digests, stage keys and trial manifests.

A stage's *key* hashes everything its outputs depend on (input file contents, options,
the keys of earlier stages and the gaptrack version). ``OUT/<trial>/manifest.json``
records, per stage, the key it was run with and the files it wrote::

    {"stages": {"detect": {"key": "3f...", "outputs": ["detections.parquet"]}}}

Before a stage runs, its entry is recorded with the key :data:`PENDING` (its outputs are
gaptrack's from then on, but not up to date); its outputs are then written atomically and
the manifest last (also atomically) with the stage's key. A run killed at any point
leaves every stage with its key complete: a re-run redoes only the rest.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gaptrack import __version__
from gaptrack.errors import InputError, OutputExistsError
from gaptrack.io.atomic import write_atomic
from gaptrack.io.media import media_files

MANIFEST = "manifest.json"
PENDING = ""
"""Key of a stage that started but did not finish (never up to date)."""

_CHUNK = 1 << 20
_DIGESTS: dict[tuple[str, int, int], str] = {}


def file_digest(path: str | Path) -> str:
    """Hex blake2b (16 bytes) of a file's content, memoised on (path, size, mtime).

    Raises
    ------
    InputError
        If the file cannot be read.
    """
    path = Path(path)
    try:
        resolved = path.resolve()
        stat = resolved.stat()
        memo = (str(resolved), stat.st_size, stat.st_mtime_ns)
        if memo not in _DIGESTS:
            digest = hashlib.blake2b(digest_size=16)
            with resolved.open("rb") as f:
                while chunk := f.read(_CHUNK):
                    digest.update(chunk)
            _DIGESTS[memo] = digest.hexdigest()
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror or err}", path=path) from err
    return _DIGESTS[memo]


def media_digest(path: str | Path) -> str:
    """:func:`file_digest` of a camera's media: of the file, or of every file it consists
    of (a folder's frames by name, an MRAW file and its header).

    Raises
    ------
    InputError
        If a file cannot be read.
    """
    files = media_files(path)
    if files == [Path(path)]:
        return file_digest(path)
    digest = hashlib.blake2b(digest_size=16)
    for file in files:
        digest.update(f"{file.name}\0{file_digest(file)}\0".encode())
    return digest.hexdigest()


def _plain(value: Any) -> Any:
    """``value`` as JSON-ready builtins, deterministically (dataclasses, arrays, paths)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, set | frozenset):
        return sorted(_plain(v) for v in value)
    if isinstance(value, np.generic):
        return _plain(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)  # "inf", "nan": JSON has no such numbers
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, str | int | float | bool):
        return value
    raise TypeError(f"cannot key a {type(value).__name__}")


def stage_key(*parts: Any) -> str:
    """Hex blake2b of a canonical JSON of ``parts`` and the gaptrack version."""
    text = json.dumps([__version__, *map(_plain, parts)], sort_keys=True,
                      separators=(",", ":"), allow_nan=False)
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


@dataclasses.dataclass
class Manifest:
    """The stages recorded in ``folder/manifest.json`` (see the module docstring)."""

    folder: Path
    stages: dict[str, dict[str, Any]]

    @classmethod
    def read(cls, folder: str | Path) -> Manifest:
        """Read tolerantly: a missing or corrupt manifest means nothing is cached."""
        folder = Path(folder)
        try:
            data = json.loads((folder / MANIFEST).read_text())
            stages = {str(name): entry for name, entry in data["stages"].items()
                      if isinstance(entry.get("key"), str)
                      and isinstance(entry.get("outputs"), list)}
        except (OSError, ValueError, TypeError, KeyError, AttributeError):
            stages = {}
        return cls(folder, stages)

    def outputs(self) -> set[str]:
        """Every file name a recorded stage wrote."""
        return {str(name) for entry in self.stages.values() for name in entry["outputs"]}

    def up_to_date(self, stage: str, key: str) -> bool:
        """The stage ran with ``key`` and every output it recorded still exists."""
        entry = self.stages.get(stage)
        return entry is not None and key != PENDING and entry["key"] == key and all(
            (self.folder / name).is_file() for name in entry["outputs"])

    def warnings(self, stage: str) -> list[str]:
        """Warnings the stage reported when it ran."""
        return [str(w) for w in self.stages.get(stage, {}).get("warnings", [])]

    def record(self, stage: str, key: str, outputs: Sequence[str],
               warnings: Sequence[str] = ()) -> None:
        """Record a stage (finished, or :data:`PENDING`); rewrites the manifest atomically."""
        self.stages[stage] = {"key": key, "outputs": list(outputs),
                              "warnings": list(warnings)}
        text = json.dumps({"stages": self.stages}, indent=1, sort_keys=True)
        write_atomic(self.folder / MANIFEST, lambda p: p.write_text(text + "\n"))


def check_outputs(folder: str | Path, names: Iterable[str], *, force: bool) -> None:
    """Refuse, without ``force``, existing files among ``names`` that gaptrack did not record.

    Raises
    ------
    OutputExistsError
        Naming the first such file.
    """
    folder = Path(folder)
    if force:
        return
    ours = Manifest.read(folder).outputs()
    for name in names:
        path = folder / name
        if path.exists() and name not in ours:
            raise OutputExistsError("output exists and was not written by this session",
                                    path=path, hint="pass --force to overwrite it, or "
                                                    "choose another output folder")
