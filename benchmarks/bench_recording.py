"""Recording benchmark (issue 7): writing recording.rrd vs reconstructing the same trial.

Run from the repository root::

    python benchmarks/bench_recording.py

Builds a 500-frame, 3-camera 1920x1080 trial from the robot sample's videos (its 300
frames followed by its first 200 again), reconstructs it and writes its rerun recording,
both timed in the same run, and prints the ratio (target: under 10 %).
"""

from __future__ import annotations

import platform
import tempfile
import time
from datetime import date
from pathlib import Path

from gaptrack.calibration import calibrate_images, load_object
from gaptrack.config import load_config
from gaptrack.io.media import VideoWriter, iter_frames
from gaptrack.reconstruct.run import reconstruct_trial
from gaptrack.viz import write_recording

SAMPLE = Path(__file__).resolve().parents[1] / "sample_videos" / "robot"
N_FRAMES = 500


def main() -> None:
    cfg = load_config(SAMPLE / "session.toml")
    trial = cfg.trials[0]
    cals = calibrate_images(load_object(SAMPLE / "calibration" / "object.toml"),
                            {c: SAMPLE / "calibration" / f"{c}.png" for c in cfg.cameras})
    cameras = [c.camera for c in cals]
    with tempfile.TemporaryDirectory() as tmp:
        videos = {}
        for cam in cfg.cameras:
            frames = [f for _, f in iter_frames(trial.folder / f"{cam}.mp4")]
            frames = (frames * 2)[:N_FRAMES]
            videos[cam] = Path(tmp) / f"{cam}.mp4"
            with VideoWriter(videos[cam], cfg.fps, (frames[0].shape[1], frames[0].shape[0])) as w:
                for f in frames:
                    w.write(f)
        t0 = time.perf_counter()
        result = reconstruct_trial(list(videos.values()), cameras, cfg,
                                   gap_length_m=trial.gap_length_m, trial_name="bench")
        t_reconstruct = time.perf_counter() - t0
        t0 = time.perf_counter()
        path = write_recording(Path(tmp) / "recording.rrd", cameras=cameras, config=cfg,
                               videos=videos, result=result, trial_name="bench",
                               gap_length_m=trial.gap_length_m)
        t_write = time.perf_counter() - t0
        size = path.stat().st_size / 1e6
    print(f"## Recording ({date.today()}, {platform.machine()}, Python "
          f"{platform.python_version()})\n")
    print(f"500-frame, 3-camera 1920x1080 trial: reconstruction {t_reconstruct:.1f} s, writing "
          f"recording.rrd {t_write:.2f} s = **{100 * t_write / t_reconstruct:.1f} %** of it "
          f"(target < 10 %); .rrd {size:.1f} MB (videos stored as H.264 assets).")


if __name__ == "__main__":
    main()
