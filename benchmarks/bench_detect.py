"""Detector benchmark (issues 3, 18): accuracy on the studio and hazard sets, false
positives, speed on tag boards and on texture-rich gap-trial frames.

Run from the repository root::

    pip install -e ".[bench]" && python benchmarks/bench_detect.py            # full run
    python benchmarks/bench_detect.py --quick                                  # smoke run

Prints a Markdown report (paste it into docs/benchmarks.md). Speed is measured side by
side in one run, detector calls interleaved frame by frame on the same frames, and
reported as medians and ratios, because the machines are shared and noisy. Tracking mode
runs on 25-frame sequences made from each frame by a slow drift. AprilTag 3 is timed in
a process of its own (pupil-apriltags corrupts its process's heap).

The hazard set (issue 18) has tags cut at their black border on dark insect-like bodies,
dim exposure, defocus blur, glints, antennae crossing tags, H.264 and 10/12-bit frames
(:func:`gaptrack.synth.benchset.hazard_images`). The gap-trial speed rows time both
detectors on the same frames of studio trials (both presets, all three cameras), where
texture, not tags, fills the frame; ArUco finds no marker there, so the rows compare the
cost of searching a real trial's frame.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from datetime import date
from pathlib import Path

import cv2
import numpy as np

from gaptrack.io.media import VideoWriter, iter_frames
from gaptrack.synth.benchset import (
    bench_images,
    hazard_images,
    tag_free_hazard_images,
    tag_free_images,
    trial_frames,
)
from gaptrack.synth.presets import preset
from gaptrack.tags.codebook import Codebook
from gaptrack.tags.detect import _decode, _noise_sigma, detect, to_grey
from gaptrack.tags.track import track

BINS = [(10, 14), (14, 20), (20, 30), (30, 60), (60, 1000)]
TRACKING = "gaptrack BEEtag (tracking mode, 25-frame drift)"


def _match(found, image):
    """Per true tag: detected corners (or None); plus the count of wrong-ID detections."""
    by_id = {d.tag_id: d for d in found}
    wrong = sum(1 for d in found if d.tag_id not in set(image.tag_ids.tolist()))
    return [by_id.get(int(t)) for t in image.tag_ids], wrong


SIZES = [14, 16, 18, 20, 24, 30, 40, 60, 100, 150]


def _scored(frames) -> tuple[list, int]:
    """Per true tag of each frame: (shortest side px, crossed, corner errors or None);
    and the count of wrong-ID detections."""
    book = Codebook.named("master")
    rows, wrong_total = [], 0
    for image in frames:
        matched, wrong = _match(detect(image.image, codebook=book), image)
        wrong_total += wrong
        crossed = image.occluded if image.occluded is not None else [False] * len(matched)
        for k, det in enumerate(matched):
            err = None if det is None else det.corners - image.corners[k]
            rows.append((image.min_side_px[k], bool(crossed[k]), err))
    return rows, wrong_total


def accuracy(n_images: int, noise: float, seed: int) -> dict:
    """Recall per projected-size bin, RMS corner error, wrong IDs."""
    rows, wrong = _scored(bench_images(n_images, SIZES, noise_sigma=noise, seed=seed))
    return {"rows": rows, "wrong": wrong, "n_images": n_images, "noise": noise}


def hazard_accuracy(n_images: int, seed: int, bit_depth: int = 8) -> dict:
    """Recall and RMS corner error per size bin on the hazard set, clear and crossed tags."""
    rows, wrong = _scored(hazard_images(n_images, SIZES, seed=seed, bit_depth=bit_depth))
    return {"rows": rows, "wrong": wrong, "n_images": n_images, "bits": bit_depth}


def hazard_table(result: dict) -> str:
    lines = [f"Hazard set: {result['n_images']} frames 1280x1024, {result['bits']}-bit, "
             "6 tags each cut at the black border on dark bodies (albedo 0.05-0.2), tilt up "
             "to 60 deg, white 60-110, defocus sigma 0.5-1.5 px, glints on 30 %, antennae "
             "across 25 %, H.264 (crf 28) on a quarter of 8-bit frames. Size = shortest "
             "projected side.", "",
             "| size (px) | clear tags | recall | RMS corner error (px) | crossed tags | recall |",
             "|---|---|---|---|---|---|"]
    for lo, hi in BINS:
        clear = [r for r in result["rows"] if lo <= r[0] < hi and not r[1]]
        crossed = [r for r in result["rows"] if lo <= r[0] < hi and r[1]]
        if not clear and not crossed:
            continue
        hits = [r[2] for r in clear if r[2] is not None]
        rms = np.sqrt(np.mean(np.sum(np.concatenate(hits) ** 2, axis=1))) if hits else np.nan
        label = f"{lo}-{hi}" if hi < 1000 else f">= {lo}"
        rec = f"{len(hits) / len(clear):.2%}" if clear else "-"
        xrec = (f"{sum(r[2] is not None for r in crossed) / len(crossed):.2%}"
                if crossed else "-")
        lines.append(f"| {label} | {len(clear)} | {rec} | {rms:.3f} | {len(crossed)} | {xrec} |")
    lines.append(f"\nWrong IDs: **{result['wrong']}**.")
    return "\n".join(lines)


BREAKDOWN = {  # one hazard at a time, on every frame, beside dim exposure and defocus
    "dim + defocus 0.5-1.5 px only": {},
    "+ H.264 crf 28 on every frame": {"h264_fraction": 1.0, "crf": 28},
    "+ H.264 crf 23 (FFmpeg's default) on every frame": {"h264_fraction": 1.0, "crf": 23},
    "+ H.264 crf 18 on every frame": {"h264_fraction": 1.0, "crf": 18},
    "+ a glint on every tag": {"specular_fraction": 1.0},
}


def hazard_breakdown(n_images: int, seed: int) -> str:
    """Recall per hazard, and the recall of reading each tag at its true corners (the
    reader's ceiling: what the frame still holds once the corners are right)."""
    book = Codebook.named("master")
    lines = ["| hazards | " + " | ".join(f"{lo}-{hi} px" if hi < 1000 else f">= {lo} px"
                                         for lo, hi in BINS[1:]) + " | wrong IDs |",
             "|---|" + "---|" * len(BINS)]
    for name, extra in BREAKDOWN.items():
        options = {"specular_fraction": 0.0, "crossed_fraction": 0.0, "h264_fraction": 0.0,
                   **extra}
        rows, wrong = [], 0
        for image in hazard_images(n_images, SIZES, seed=seed, **options):
            grey = to_grey(image.image)
            matched, bad = _match(detect(grey, codebook=book), image)
            wrong += bad
            sigma = _noise_sigma(grey)
            for k, det in enumerate(matched):
                read = _decode(grey, image.corners[k][None], book, None, sigma)
                truth_read = any(d.tag_id == image.tag_ids[k] for d in read)
                rows.append((image.min_side_px[k], det is not None, truth_read))
        cells = []
        for lo, hi in BINS[1:]:
            sel = [r for r in rows if lo <= r[0] < hi]
            cells.append(f"{np.mean([r[1] for r in sel]):.0%} ({np.mean([r[2] for r in sel]):.0%})"
                         f" of {len(sel)}" if sel else "-")
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {wrong} |")
    return "\n".join(lines)


def accuracy_table(result: dict) -> str:
    lines = [f"Studio set: {result['n_images']} frames 1280x1024, 6 tags each, tilt up to 60 deg, "
             f"noise sigma {result['noise']:g}, motion blur up to 1.5 px, vignetting 0.3, "
             "uneven light, dark clutter. Size = shortest projected side.", "",
             "| size (px) | tags | recall | RMS corner error (px) |", "|---|---|---|---|"]
    for lo, hi in BINS:
        sel = [r for r in result["rows"] if lo <= r[0] < hi]
        if not sel:
            continue
        hits = [r[2] for r in sel if r[2] is not None]
        rms = np.sqrt(np.mean(np.sum(np.concatenate(hits) ** 2, axis=1))) if hits else np.nan
        label = f"{lo}-{hi}" if hi < 1000 else f">= {lo}"
        lines.append(f"| {label} | {len(sel)} | {len(hits) / len(sel):.2%} | {rms:.3f} |")
    lines.append(f"\nWrong IDs: **{result['wrong']}**.")
    return "\n".join(lines)


def false_positives(n_frames: int) -> tuple[int, int]:
    book = Codebook.named("master")
    count = sum(len(detect(f, codebook=book)) for f in tag_free_images(n_frames))
    return count, n_frames


def hazard_false_positives(n_frames: int) -> tuple[int, int]:
    book = Codebook.named("master")
    return sum(len(detect(f, codebook=book)) for f in tag_free_hazard_images(n_frames)), n_frames


def trial_speed(name: str, n: int) -> dict[str, float]:
    """Median ms per frame of both detectors on the same frames of a studio gap trial."""
    frames = [f for item in trial_frames(preset(name), n) for f in item.values()]
    aruco = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_1000),
                                    cv2.aruco.DetectorParameters())
    runs = {"gaptrack BEEtag (full frame)": detect,
            "OpenCV ArUco DICT_5X5_1000": aruco.detectMarkers}
    times: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(3):
        for frame in frames:
            for key, run in runs.items():
                t0 = time.perf_counter()
                run(frame)
                times[key].append(time.perf_counter() - t0)
    sequence = frames[::3]  # one camera's frames in order: a video for tracking mode
    t0 = time.perf_counter()
    for _ in track(sequence):
        pass
    times[TRACKING_TRIAL] = [(time.perf_counter() - t0) / len(sequence)]
    return {k: 1000 * float(np.median(v)) for k, v in times.items()}


TRACKING_TRIAL = "gaptrack BEEtag (tracking mode, the trial's frames)"


def _speed_frames(width: int, height: int, family: str, n: int) -> list[np.ndarray]:
    return [b.image for b in bench_images(n, [40, 60, 80, 100], tags_per_image=4,
                                          max_tilt_deg=40, noise_sigma=2.0, blur_px=0.5,
                                          width=width, height=height, family=family,
                                          seed=11, supersample=2)]


def speed(width: int, height: int, n: int) -> dict[str, float]:
    """Median ms per frame for each detector on frames with the same tag sizes and poses."""
    frames = {f: _speed_frames(width, height, f, n) for f in ("beetag", "aruco-5x5",
                                                              "apriltag-36h11")}
    aruco = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_1000),
                                    cv2.aruco.DetectorParameters())
    detectors = {
        "gaptrack BEEtag (full frame)": ("beetag", lambda im: detect(im)),
        "OpenCV ArUco DICT_5X5_1000": ("aruco-5x5", lambda im: aruco.detectMarkers(im)),
    }
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.mp4"
        with VideoWriter(path, 500.0, (width, height)) as writer:
            for f in frames["beetag"]:
                writer.write(f)
        times = {name: [] for name in detectors} | {TRACKING: [], "H.264 decode only": []}
        sequences = [_drifting(f) for f in frames["beetag"]]
        for _ in range(3):  # repeat passes, interleaving detectors frame by frame
            for i in range(n):
                for name, (family, run) in detectors.items():
                    t0 = time.perf_counter()
                    run(frames[family][i])
                    times[name].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                for _ in track(sequences[i]):
                    pass
                times[TRACKING].append((time.perf_counter() - t0) / len(sequences[i]))
            t0 = time.perf_counter()
            count = sum(1 for _ in iter_frames(path))
            times["H.264 decode only"].extend([(time.perf_counter() - t0) / count] * count)
    out = {name: 1000 * float(np.median(t)) for name, t in times.items()}
    april = _apriltag_ms(frames["apriltag-36h11"])
    if april is not None:
        out["AprilTag 3 tag36h11 (pupil-apriltags, own process)"] = april
    return out


def _drifting(frame: np.ndarray, n: int = 25) -> list[np.ndarray]:
    """``n`` frames of a slow drift (0.7, 0.4) px per frame: a video for tracking mode."""
    h, w = frame.shape
    return [cv2.warpAffine(frame, np.float32([[1, 0, 0.7 * k], [0, 1, 0.4 * k]]), (w, h),
                           flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            for k in range(n)]


def _apriltag_times(frames: list[np.ndarray]) -> list[float]:
    from pupil_apriltags import Detector

    april = Detector(families="tag36h11", nthreads=1)
    times = []
    for _ in range(3):
        for frame in frames:
            t0 = time.perf_counter()
            april.detect(frame)
            times.append(time.perf_counter() - t0)
    return times


def _apriltag_ms(frames: list[np.ndarray]) -> float | None:
    """Median ms per frame of AprilTag 3, timed in a separate process: pupil-apriltags
    corrupts the heap of the process it runs in (seen here as a malloc abort at exit)."""
    try:
        import pupil_apriltags  # noqa: F401
    except ImportError:
        return None
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        return 1000 * float(np.median(pool.submit(_apriltag_times, frames).result()))


def speed_table(results: dict[tuple[int, int], dict[str, float]]) -> str:
    lines = ["| detector | " + " | ".join(f"{w}x{h} ms/frame (frames/s)" for w, h in results)
             + " | throughput vs ArUco |", "|---|" + "---|" * (len(results) + 1)]
    names = next(iter(results.values())).keys()
    for name in names:
        cells = [f"{r[name]:.2f} ({1000 / r[name]:.0f})" for r in results.values()]
        ratio = ", ".join(f"{r['OpenCV ArUco DICT_5X5_1000'] / r[name]:.2f}x"
                          for r in results.values())
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {ratio} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke test")
    parser.add_argument("--speed-only", action="store_true", help="only the speed tables")
    args = parser.parse_args()
    n_acc, n_free, n_speed = (20, 200, 10) if args.quick else (400, 10000, 60)
    n_trial = 20 if args.quick else 100
    print(f"## Detector ({date.today()}, {platform.machine()}, {platform.processor() or '?'}, "
          f"Python {platform.python_version()}, OpenCV {cv2.__version__})\n")
    if not args.speed_only:
        quality(n_acc, n_free)
    cv2.setNumThreads(1)
    print("\n### Speed on gap-trial frames, OpenCV threads = 1 (studio trials, 3 cameras; "
          "medians)\n")
    print(speed_table({(p.width, p.height): trial_speed(p.name, n_trial)
                       for p in map(preset, ("animal", "robot"))}))
    sizes = ((1280, 1024), (1920, 1080))
    default_threads = cv2.getNumThreads()
    for threads in sorted({1, default_threads}):
        # gaptrack's detector is meant to run one call per core (files and frames in
        # parallel); OpenCV's own threads (ArUco's, and the filters gaptrack calls) are
        # shown both off and at OpenCV's default
        cv2.setNumThreads(threads)
        print(f"\n### Speed, OpenCV threads = {threads} (4 tags of 40-100 px per frame; "
              "medians)\n")
        print(speed_table({(w, h): speed(w, h, n_speed) for w, h in sizes}))
    cv2.setNumThreads(default_threads)


def quality(n_acc: int, n_free: int) -> None:
    """Print the accuracy and false-positive tables."""
    print("### Accuracy, noise sigma 3\n")
    print(accuracy_table(accuracy(n_acc, 3.0, seed=1)))
    print("\n### Corner accuracy, noise sigma 2\n")
    print(accuracy_table(accuracy(n_acc // 2, 2.0, seed=2)))
    fp, n = false_positives(n_free)
    print(f"\n### False positives\n\n{fp} detections in {n} tag-free frames (1280x1024, "
          "clutter, texture, noise sigma 3, uneven light).")
    print("\n### Hazard set (8-bit)\n")
    print(hazard_table(hazard_accuracy(n_acc, seed=5)))
    for bits in (10, 12):
        print(f"\n### Hazard set ({bits}-bit)\n")
        print(hazard_table(hazard_accuracy(max(n_acc // 4, 5), seed=6, bit_depth=bits)))
    print(f"\n### Where the misses come from ({max(n_acc // 20, 5)} frames per row; in "
          "brackets: read at the true corners)\n")
    print(hazard_breakdown(max(n_acc // 20, 5), seed=21))
    fp, n = hazard_false_positives(n_free)
    print(f"\n{fp} detections in {n} tag-free hazard frames (dark insect bodies, legs, "
          "textured ground, dim, blurred).")


if __name__ == "__main__":
    main()
