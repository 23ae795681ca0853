"""Arc fits per second, batched: ``ml`` against the paper's closed form (the baseline).

A batch of 10,000 sweeps (6 points x 20 deg, radius 100-200 mm, sigma 0.01 mm, from the
independent generator tests/simdata.py) is fitted with ``fit_arcs(..., "ml")`` and with
``fit_arcs(..., "paper")``, several times each; the median wall times give fits/s and their ratio.
Goal (issue 2): ml >= 0.3x paper. Also the peak memory of the 10,000-sweep batch fit: the
tracemalloc peak of the fit call, and the peak RSS of a fresh process that only loads the batch
and fits it. Goal: < 500 MB.

    python bench/arcfit_throughput.py [--sweeps N] [--repeats K] [--check]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import _common  # noqa: F401  (sets sys.path)
import numpy as np
from _common import Goals, maxrss_mb, median_time, traced_peak_mb

import simdata
from metrology.arcfit import fit_arcs


def make_batch(count: int, seed: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(count, 6, 3) points in mm and (count, 6) read-back angles in rad."""
    rng = np.random.default_rng(seed)
    data = [simdata.circle_sweep(rng, rng.uniform(100.0, 200.0)) for _ in range(count)]
    return np.array([d[2] for d in data]), np.radians(np.array([d[1] for d in data]))


def child_memory(path: str) -> None:
    """Run in a fresh process: load the batch, fit it with both methods, report peak RSS."""
    with np.load(path) as z:
        pts, ang = z["points"], z["angles"]
    before = maxrss_mb()
    fit_arcs(pts, ang, "ml")
    after_ml = maxrss_mb()
    fit_arcs(pts, ang, "paper")
    print(json.dumps({"loaded": before, "ml": after_ml, "both": maxrss_mb()}))


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweeps", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--check", action="store_true", help="exit 1 if a goal is missed")
    ap.add_argument("--child-memory", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_memory:
        child_memory(args.child_memory)
        return 0

    pts, ang = make_batch(args.sweeps)
    n = len(pts)
    print(f"batch: {n} sweeps x {pts.shape[1]} points, 20 deg steps, radius 100-200 mm, sigma 0.01 mm")
    print(f"numpy {np.__version__}, {os.cpu_count()} CPUs, median of {args.repeats} runs")
    t_paper, tp = median_time(lambda: fit_arcs(pts, ang, "paper"), args.repeats)
    t_ml, tm = median_time(lambda: fit_arcs(pts, ang, "ml"), args.repeats)
    spread = lambda t: f"{min(t) * 1e3:.1f}-{max(t) * 1e3:.1f} ms"  # noqa: E731
    print(f"paper (baseline): {n / t_paper:12,.0f} fits/s  ({t_paper * 1e3:.1f} ms/batch, {spread(tp)})")
    print(f"ml              : {n / t_ml:12,.0f} fits/s  ({t_ml * 1e3:.1f} ms/batch, {spread(tm)})")

    # A sweep at a time, for scale: what a caller looping in Python would get.
    few = min(n, 500)
    t_one, _ = median_time(lambda: [fit_arcs(pts[i], ang[i], "ml") for i in range(few)], 3)
    print(f"ml, one sweep per call: {few / t_one:10,.0f} fits/s ({t_ml / t_one * few / n:.3f}x batched)")

    goals = Goals()
    ratio = t_paper / t_ml
    print(goals.check("throughput ml / paper (batched)", ratio, ">= 0.3", ratio >= 0.3))

    peak_ml = traced_peak_mb(lambda: fit_arcs(pts, ang, "ml"))
    peak_paper = traced_peak_mb(lambda: fit_arcs(pts, ang, "paper"))
    print(f"tracemalloc peak of one batch fit: ml {peak_ml:.1f} MB, paper {peak_paper:.1f} MB")
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "batch.npz")
        np.savez(path, points=pts, angles=ang)
        out = subprocess.run(
            [sys.executable, __file__, "--child-memory", path], capture_output=True, text=True, check=True
        )
    rss = json.loads(out.stdout)
    print(
        f"peak RSS of a fresh process that loads the batch and fits it: {rss['both']:.1f} MB "
        f"(after imports and loading, before fitting: {rss['loaded']:.1f} MB)"
    )
    worst = rss["both"]
    print(goals.check(f"peak RSS of the {n}-sweep batch fit, MB", worst, "< 500", worst < 500))
    print(f"  = {worst / 500:.3f}x the 500 MB budget")
    return goals.finish(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
