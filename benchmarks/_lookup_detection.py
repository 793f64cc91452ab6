"""A stand-in for gaptrack's per-segment detection that only decodes (bench_pipeline).

The end-to-end benchmark's floor row runs a whole reconstruction with this in place of
:func:`gaptrack.tags.scan.detect_segment`: each worker decodes its segment as detection
does, then hands back the detections an earlier real run found in those frames (one
``<camera>.npz`` per video in the folder ``$GAPTRACK_BENCH_DETECTIONS``). Poses,
kinematics and the recording therefore do the same work as in a real run, and the time
is what the run costs apart from detection itself.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

COLUMNS = ("frame", "tag_id", "corners", "hamming", "quality")
_REPORT_EVERY = 10


def lookup_segment(path: str, options: object, segment: tuple[int, int | None],
                   tick: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
    """Decode frames ``[start, stop)`` of ``path``; the stored detections of those frames."""
    from gaptrack.io.media import iter_frames

    done = 0
    for _ in iter_frames(path, *segment):
        done += 1
        if tick is not None and done % _REPORT_EVERY == 0:
            tick(_REPORT_EVERY)
    if tick is not None and done % _REPORT_EVERY:
        tick(done % _REPORT_EVERY)
    stored = np.load(Path(os.environ["GAPTRACK_BENCH_DETECTIONS"]) / f"{Path(path).stem}.npz")
    start, stop = segment
    keep = (stored["frame"] >= start) & (stored["frame"] < (stop if stop is not None
                                                             else np.iinfo(np.int64).max))
    return {**{k: stored[k][keep] for k in COLUMNS}, "n_frames": np.array(done)}


def store(detections: Path, folder: Path) -> None:
    """Write a ``detections.parquet`` table as the per-camera files :func:`lookup_segment`
    reads."""
    import pyarrow.parquet as pq

    table = pq.read_table(detections).to_pandas()
    folder.mkdir(parents=True, exist_ok=True)
    for camera, rows in table.groupby("camera"):
        corners = np.stack([rows[[f"u{i}", f"v{i}"]].to_numpy() for i in range(4)], axis=1)
        np.savez(folder / f"{camera}.npz", frame=rows.frame.to_numpy(np.int64),
                 tag_id=rows.tag_id.to_numpy(np.int64), corners=corners,
                 hamming=rows.hamming.to_numpy(np.int64),
                 quality=rows.quality.to_numpy(np.float64))
