"""A stand-in for gaptrack's per-segment detection that only decodes (bench_pipeline).

The end-to-end benchmark's floor rows run a whole reconstruction with this in place of
:func:`gaptrack.tags.scan.detect_segment`: each worker decodes its segment as detection
does, then hands back the detections an earlier real run found in those frames (one
``<camera>.npz`` per video in the folder ``$GAPTRACK_BENCH_DETECTIONS``). Poses,
kinematics and the recording therefore do the same work as in a real run, and the time
is what the run costs apart from detection.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

COLUMNS = ("frame", "tag_id", "corners", "hamming", "quality")


def lookup_segment(path: str, options: object, segment: tuple[int, int | None],
                   tick: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
    """Decode frames ``[start, stop)`` of ``path``; the stored detections of those frames.

    ``options`` is ignored: the detections are those of the run that stored them.
    """
    from gaptrack.io.media import iter_frames
    from gaptrack.tags.scan import _REPORT_EVERY

    done = 0
    for _ in iter_frames(path, *segment):
        done += 1
        if tick is not None and done % _REPORT_EVERY == 0:
            tick(_REPORT_EVERY)
    if tick is not None and done % _REPORT_EVERY:
        tick(done % _REPORT_EVERY)
    folder = Path(os.environ["GAPTRACK_BENCH_DETECTIONS"])
    with np.load(folder / f"{Path(path).stem}.npz") as stored:
        columns = {k: stored[k] for k in COLUMNS}
    start, stop = segment
    frame = columns["frame"]
    keep = (frame >= start) & (frame < stop) if stop is not None else frame >= start
    return {**{k: v[keep] for k, v in columns.items()}, "n_frames": np.array(done)}


def store(detections: Path, cameras: Iterable[str], folder: Path) -> None:
    """Write a ``detections.parquet`` table as the files :func:`lookup_segment` reads."""
    import pyarrow.parquet as pq

    table = pq.read_table(detections).to_pandas()
    folder.mkdir(parents=True, exist_ok=True)
    for camera in cameras:  # a camera without detections gets an empty file
        rows = table[table.camera == camera]
        corners = np.stack([rows[[f"u{i}", f"v{i}"]].to_numpy(np.float64) for i in range(4)],
                           axis=1).reshape(-1, 4, 2)
        np.savez(folder / f"{camera}.npz", frame=rows.frame.to_numpy(np.int64),
                 tag_id=rows.tag_id.to_numpy(np.int64), corners=corners,
                 hamming=rows.hamming.to_numpy(np.int64),
                 quality=rows.quality.to_numpy(np.float64))


@contextmanager
def stand_in() -> Iterator[None]:
    """Within the block, runs of this process detect with :func:`lookup_segment`."""
    module = importlib.import_module("gaptrack.tags.run")
    real, module.detect_segment = module.detect_segment, lookup_segment
    try:
        yield
    finally:
        module.detect_segment = real
