"""Template benchmark (issue 6): sweep speed with 1 and 2 worker processes, dt convergence.

Run from the repository root::

    python benchmarks/bench_template.py              # 10^6 conditions, 3 rounds
    python benchmarks/bench_template.py --n 100000   # smoke run

Prints a Markdown section (paste it into docs/benchmarks.md). The conditions are random
animal conditions over the figure-6 ranges (Fr 0.1-5, beta0 -10-40 deg, omega0 -400-100
deg/s, theta0 0-30 deg). jobs=1 and jobs=2 run alternately in each round and are reported
as medians and their ratio, because the machines are shared and noisy; the load average
before the run is printed for the same reason.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from datetime import date

import numpy as np

from gaptrack.template import PRESETS, max_gap
from gaptrack.template.model import CHUNK, G

DT_MS = (4.0, 2.0, 1.0, 0.5, 0.25)
REF_DT_MS = 0.01
SPEEDS = (0.65, 0.30)


def conditions(n: int, seed: int = 0):
    """Random animal initial conditions (v0 m/s, beta0 rad, omega0 rad/s, theta0 rad)."""
    rng = np.random.default_rng(seed)
    v0 = rng.uniform(0.1, 5.0, n) * np.sqrt(G * PRESETS["animal"].hip_height_m)
    beta0 = np.radians(rng.uniform(-10, 40, n))
    omega0 = np.radians(rng.uniform(-400, 100, n))
    theta0 = np.radians(rng.uniform(0, 30, n))
    return v0, beta0, omega0, theta0


def timings(n: int, rounds: int) -> tuple[dict[int, list[float]], bool]:
    """Wall-clock seconds per round for jobs=1 and jobs=2; whether the results agree."""
    args = conditions(n)
    times: dict[int, list[float]] = {1: [], 2: []}
    results = {}
    for _ in range(rounds):
        for jobs in (1, 2):
            t0 = time.perf_counter()
            results[jobs] = max_gap("animal", *args, jobs=jobs)
            times[jobs].append(time.perf_counter() - t0)
    return times, bool(np.array_equal(results[1], results[2]))


def speed_section(n: int, rounds: int) -> list[str]:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    times, same = timings(n, rounds)
    med = {jobs: statistics.median(t) for jobs, t in times.items()}
    return [
        f"{n:,} random animal conditions (figure-6 ranges, theta0 0-30 deg), dt = 1 ms, "
        f"chunks of {CHUNK:,}; {rounds} rounds, jobs=1 and jobs=2 alternating. "
        f"{os.cpu_count()} CPUs, load average {load:.2f} before the run.",
        "",
        "| jobs | median (s) | all rounds (s) | per condition (µs) |",
        "|---|---|---|---|",
        *(f"| {jobs} | {med[jobs]:.2f} | {', '.join(f'{t:.2f}' for t in times[jobs])} | "
          f"{med[jobs] / n * 1e6:.2f} |" for jobs in (1, 2)),
        "",
        f"Speed-up jobs=2 / jobs=1: {med[1] / med[2]:.2f}x. "
        f"Results identical: {'yes' if same else 'NO'}.",
    ]


def convergence_section() -> list[str]:
    beta0 = np.radians(20.0)
    ref = max_gap("animal", np.array(SPEEDS), beta0, 0.0, dt=REF_DT_MS * 1e-3)
    lines = [
        "Figure 4(b) case: animal, beta0 = 20 deg, omega0 = 0, theta0 = 0; "
        f"reference dt = {REF_DT_MS} ms. d in mm, error relative to the reference.",
        "",
        "| dt (ms) | " + " | ".join(f"d at {v:.2f} m/s (mm) | error" for v in SPEEDS) + " |",
        "|---|" + "---|---|" * len(SPEEDS),
    ]
    for dt_ms in DT_MS:
        d = max_gap("animal", np.array(SPEEDS), beta0, 0.0, dt=dt_ms * 1e-3)
        cells = [f"{x * 1e3:.3f} | {(x - r) / r:+.3%}" for x, r in zip(d, ref, strict=True)]
        lines.append(f"| {dt_ms:g} | " + " | ".join(cells) + " |")
    lines.append(f"| {REF_DT_MS:g} (ref.) | "
                 + " | ".join(f"{r * 1e3:.3f} | -" for r in ref) + " |")
    return lines


def cpu_name() -> str:
    """CPU model from /proc/cpuinfo where there is one (platform.processor() is often empty)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            return next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown CPU"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10**6, help="conditions per run")
    parser.add_argument("--rounds", type=int, default=3, help="runs per jobs setting")
    opts = parser.parse_args()
    lines = [
        "## Template (issue 6)",
        "",
        f"{date.today().isoformat()}, {platform.platform()}, {cpu_name()}, "
        f"Python {platform.python_version()}, numpy {np.__version__}.",
        "",
        "### Sweep speed",
        "",
        *speed_section(opts.n, opts.rounds),
        "",
        "### Step-size convergence",
        "",
        *convergence_section(),
    ]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
