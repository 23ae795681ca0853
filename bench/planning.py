"""Pose planning on the HA-06 sim cell: motion time, observability, and 28 planned against 56 random.

For each seed, ``sim.cell.make_sim_cell`` places a seeded tracker 2.5 m from a seeded 'true'
HA-06 (1 mm / 0.1 deg errors on every link and tool parameter). The pool is ``--pool`` random
configurations from ``metrology.planning.candidates`` that keep the reflector within
``--half-angle`` of the tracker for the whole 6 x 20 deg sweep (25 deg: the demo's 30 deg
acceptance less its 5 deg margin); random sets are drawn from the same pool.

(a) Motion time (30 deg/s, 60 deg/s^2, trapezoidal, slowest joint governing, from the robot's
    start position): ``planning.order`` on the 56 planned configurations against the order
    ``select`` returned them in, and against 20 random orders (goal: at least 20 % less).
(b) Observability O1 of the planned set against 20 random sets of the same size (56 and 28).
(c) Does 28 planned calibrate as well as 56 random? Sweeps are generated straight from the cell's
    true model (poses in {S}) with the cell's noise: the tracker's 5 um + 2.5 um/m per axis on
    the point, 0.001 deg encoder noise on the read-back joints; then
    ``metrology.calibration.calibrate`` (raw points, joint noise weighed). Figure: mean position
    error of {E}'s origin against the truth over 300 feasible validation configurations, beside
    the floor the fit's own covariance predicts there (``identify.predicted_position_rms``, far
    less noisy than the error) and the planner's linearised floor
    (``planning.position_error_floor``), for random 56 (the baseline), random 28, and sets of 28
    and of ``--match`` selected by O1 (the default) and by I, each blind to the noise or weighed
    by the cell's noise model ("+noise", ``planning.Noise``), over ``--seeds`` x ``--repeats``
    noise draws. Goal: planned 28 within 5 % of random 56. Also shown: the error against measured
    validation poses (56 random sweeps, the statistic of the demo's report: mostly their own
    noise); the least any 28 configurations of the pool could reach (the continuous I-optimal
    design over the pool by the multiplicative algorithm, converged when the equivalence-theorem
    ratio is 1, scaled to 28 configurations) against random 56; and the smallest planned count
    that does come within 5 %. ``--explore`` adds the planner's floor for every criterion over
    pool sizes 600 / 2400 and view cones 25 / 45 / 60 deg, and greedy-only O1.
(d) ``planning.select`` CPU (and wall) time for 56 of a 600 pool, every criterion (goal < 2 s).

    python bench/planning.py [--seeds N] [--repeats R] [--pool N] [--match N] [--explore] [--check]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import _common  # noqa: F401  (sets sys.path)
import numpy as np
from _common import Goals

from metrology import planning
from metrology.calibration import calibrate
from metrology.identify import predicted_position_rms
from metrology.kinematics import forward
from metrology.robot import RobotModel
from metrology.sweep import Sweep
from sim.cell import SimCell, make_sim_cell

SPEC = planning.SweepSpec()
SPEED = math.radians(30.0)  # the plan's default speed; acceleration twice it, as plan.py does
N_VALIDATION = 300
N_RANDOM = 20


class Setup:
    """One seeded cell: its pool, a validation sample of the feasible workspace, the planned sets."""

    def __init__(self, seed: int, pool: int, half_angle_deg: float) -> None:
        self.seed = seed
        self.cell: SimCell = make_sim_cell("ha06", seed=seed)
        self.nominal: RobotModel = self.cell.nominal_model
        self.true: RobotModel = self.cell.true_model
        self.view = planning.View(self.cell.tracker_position_mm(), math.radians(half_angle_deg))
        rng = np.random.default_rng([seed, 1])
        self.pool = planning.candidates(self.nominal, pool, SPEC, self.view, rng)
        self.validation = planning.candidates(self.nominal, N_VALIDATION, SPEC, self.view, rng)
        self.true_val = forward(self.true, self.validation)[:, :3, 3]
        self.start = np.radians(self.cell.robot.actual_joints_deg)
        tracker = self.cell.tracker
        self.noise = planning.Noise(
            tracker.sigma_mm,
            tracker.sigma_mm_per_m,
            math.radians(self.cell.robot.encoder_noise_deg),
            self.cell.tracker_position_mm(),
        )
        self._selected: dict[tuple[str, int, bool], np.ndarray] = {}

    def selected(self, index: str, count: int, noise_aware: bool = False) -> np.ndarray:
        key = (index, count, noise_aware)
        if key not in self._selected:
            noise = self.noise if noise_aware else None
            self._selected[key] = planning.select(self.nominal, self.pool, count, SPEC, index, noise=noise)
        return self._selected[key]

    def floor(self, configs: np.ndarray) -> float:
        """The planner's linearised RMS position error over the validation sample, mm."""
        return planning.position_error_floor(self.nominal, configs, SPEC, self.validation, self.noise)

    def sweeps(self, configs: np.ndarray, rng: np.random.Generator, prefix: str) -> list[Sweep]:
        """Sweeps as the sim cell would record them: true points plus tracker noise, noisy joints."""
        q = planning.sweep_joints(configs, SPEC)
        k, m, n = q.shape
        p = forward(self.true, q.reshape(-1, n))[:, :3, 3]
        sigma = np.array([self.cell.tracker.sigma_at_mm(d) for d in np.linalg.norm(p, axis=1)])
        xyz = p + rng.normal(size=p.shape) * sigma[:, None]
        enc = math.radians(self.cell.robot.encoder_noise_deg)
        joints = q.reshape(-1, n) + rng.normal(0.0, enc, (k * m, n))
        return [Sweep(f"{prefix}-{i:03d}", joints[i * m : (i + 1) * m], xyz[i * m : (i + 1) * m]) for i in range(k)]


# -- (a) and (b) -------------------------------------------------------------------------------------


def motion_times(s: Setup, rng: np.random.Generator) -> dict[str, float]:
    cal = s.pool[s.selected("O1", 56)]
    speed = np.full(s.nominal.n_joints, SPEED)
    accel = 2.0 * speed
    given = planning.tour_time(cal, SPEC, speed, accel, s.start)
    t0 = time.perf_counter()
    perm, planned = planning.order(cal, SPEC, speed, accel, s.start)
    elapsed = time.perf_counter() - t0
    check = planning.tour_time(cal[perm], SPEC, speed, accel, s.start)
    shuffled = [
        planning.tour_time(cal[rng.permutation(len(cal))], SPEC, speed, accel, s.start) for _ in range(N_RANDOM)
    ]
    return {
        "planned": planned,
        "recomputed": check,
        "given": given,
        "random": float(np.mean(shuffled)),
        "random_min": float(np.min(shuffled)),
        "order_s": elapsed,
    }


def observability(s: Setup, count: int, rng: np.random.Generator) -> dict[str, float]:
    planned = planning.observability(s.nominal, s.pool[s.selected("O1", count)], SPEC, "O1")
    rand = [
        planning.observability(s.nominal, s.pool[rng.choice(len(s.pool), count, replace=False)], SPEC, "O1")
        for _ in range(N_RANDOM)
    ]
    return {"planned": planned, "random": float(np.mean(rand)), "random_max": float(np.max(rand))}


# -- (c) ---------------------------------------------------------------------------------------------


def continuous_bound(s: Setup, iterations: int = 1500) -> tuple[float, float]:
    """(least error of any 28 pool configurations / random 56, equivalence-theorem ratio) with the
    cell's noise: the continuous I-optimal design over the pool by the multiplicative algorithm."""
    blocks, idx = planning._blocks(s.nominal, s.pool, SPEC, s.noise)
    info = np.einsum("kri,krj->kij", blocks, blocks)
    w = planning._position_weight(s.nominal, s.validation, idx)
    weights = np.full(len(info), 1.0 / len(info))
    for _ in range(iterations):
        mi = np.linalg.inv(np.einsum("k,kij->ij", weights, info))
        d = np.einsum("kij,ji->k", info, mi @ w @ mi)
        weights *= np.sqrt(d)
        weights /= weights.sum()
    mi = np.linalg.inv(np.einsum("k,kij->ij", weights, info))
    best = np.trace(w @ mi)
    gap = float(np.einsum("kij,ji->k", info, mi @ w @ mi).max() / best)
    rng = np.random.default_rng([s.seed, 3])
    r56 = np.mean(
        [np.trace(w @ np.linalg.inv(info[rng.choice(len(info), 56, replace=False)].sum(0))) for _ in range(40)]
    )
    return math.sqrt(best / 28 / r56), gap


def smallest_match(setups: list[Setup], index: str, aware: bool, goal: float = 1.05) -> tuple[int, float]:
    """The least planned count (step 2) whose linearised floor is within ``goal`` of random 56's."""
    r56 = []
    for s in setups:
        rng = np.random.default_rng([s.seed, 4])
        r56.append(np.mean([s.floor(s.pool[rng.choice(len(s.pool), 56, replace=False)]) for _ in range(20)]))
    ratio = math.inf
    for count in range(28, 57, 2):
        ratio = float(
            np.mean([s.floor(s.pool[s.selected(index, count, aware)]) / r for s, r in zip(setups, r56, strict=True)])
        )
        if ratio <= goal:
            return count, ratio
    return 56, ratio


EXPLORE = [  # label, criterion, noise-aware, exchange passes
    ("O1", "O1", False, 5),
    ("O1 greedy", "O1", False, 0),
    ("O1+n", "O1", True, 5),
    ("O3+n", "O3", True, 5),
    ("O4+n", "O4", True, 5),
    ("I", "I", False, 5),
    ("I+n", "I", True, 5),
]


def explore(seeds: list[int], cones: list[float], pools: list[int]) -> None:
    """The planner's linearised floor of 28 configurations / random 56 (same pool, same cone), for
    every criterion, pool size and view cone: what the planner can reach, without Monte Carlo."""
    head = "".join(f"{label:>10}" for label, *_ in EXPLORE)
    print(f"  {'cone':>5} {'pool':>5} {'random 28':>10}{head} {'bound':>7}")
    for cone in cones:
        for size in pools:
            rows = []
            for seed in seeds:
                s = Setup(seed, size, cone)
                rng = np.random.default_rng([seed, 4])
                r56 = np.mean([s.floor(s.pool[rng.choice(size, 56, replace=False)]) for _ in range(20)])
                r28 = np.mean([s.floor(s.pool[rng.choice(size, 28, replace=False)]) for _ in range(20)])
                row = [r28 / r56]
                for _, index, aware, passes in EXPLORE:
                    noise = s.noise if aware else None
                    sel = planning.select(s.nominal, s.pool, 28, SPEC, index, passes=passes, noise=noise)
                    row.append(s.floor(s.pool[sel]) / r56)
                row.append(continuous_bound(s)[0])
                rows.append(row)
            m = np.mean(rows, axis=0)
            print(f"  {cone:5.0f} {size:5d} " + "".join(f"{v:10.3f}" for v in m[:-1]) + f" {m[-1]:7.3f}")


Design = tuple[str, str, int, bool]  # name, "random" or a criterion, count, noise-aware
FIGURES = ("truth", "floor", "measured", "linear")


def calibrations(s: Setup, designs: list[Design], repeats: int) -> dict[str, dict[str, list[float]]]:
    """Per design and run: validation error vs truth, the fit's predicted floor, error vs measured
    validation poses, and the planner's linearised floor (mm)."""
    out: dict[str, dict[str, list[float]]] = {d[0]: {k: [] for k in FIGURES} for d in designs}
    enc = math.radians(s.cell.robot.encoder_noise_deg)
    for r in range(repeats):
        rng = np.random.default_rng([s.seed, 2, r])
        val_configs = s.validation[rng.choice(len(s.validation), 56, replace=False)]
        val_sweeps = s.sweeps(val_configs, rng, "V")
        for name, kind, count, aware in designs:
            if kind == "random":
                configs = s.pool[rng.choice(len(s.pool), count, replace=False)]
            else:
                configs = s.pool[s.selected(kind, count, aware)]
            cal = calibrate(s.nominal, s.sweeps(configs, rng, "C"), val_sweeps, mode="points", joint_sigma=enc)
            err = np.linalg.norm(forward(cal.after, s.validation)[:, :3, 3] - s.true_val, axis=1)
            out[name]["truth"].append(float(err.mean()))
            out[name]["floor"].append(float(predicted_position_rms(cal.identification, s.validation).mean()))
            out[name]["measured"].append(float(cal.statistics["validation"]["after"]["position_mm"]["mean"]))
            out[name]["linear"].append(s.floor(configs))
    return out


# -- (d) ---------------------------------------------------------------------------------------------


def select_times(s: Setup) -> dict[str, tuple[float, float]]:
    pool = s.pool if len(s.pool) >= 600 else planning.candidates(s.nominal, 600, SPEC, s.view, np.random.default_rng(9))
    pool = pool[:600]
    out = {}
    for index in planning.CRITERIA:
        for name, noise in ((index, None), (f"{index}+noise", s.noise)):
            runs = []
            for _ in range(3):
                w0, c0 = time.perf_counter(), time.process_time()
                planning.select(s.nominal, pool, 56, SPEC, index, noise=noise)
                runs.append((time.perf_counter() - w0, time.process_time() - c0))
            out[name] = sorted(runs)[1]  # the median run by wall time
    return out


def mean_sem(values: list[float]) -> tuple[float, float]:
    v = np.asarray(values)
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else 0.0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=6, help="noise draws (and random sets) per seed")
    ap.add_argument("--pool", type=int, default=600)
    ap.add_argument("--half-angle", type=float, default=25.0, help="planning view cone, deg")
    ap.add_argument("--match", type=int, default=44, help="a second planned count to compare with random 56")
    ap.add_argument(
        "--explore", action="store_true", help="also tabulate every criterion over pool sizes and view cones"
    )
    ap.add_argument("--check", action="store_true", help="exit 1 if a goal is missed")
    args = ap.parse_args(argv)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    goals = Goals()
    t_start = time.perf_counter()
    setups = [Setup(seed, args.pool, args.half_angle) for seed in seeds]
    print(
        f"HA-06 sim cells, seeds {seeds[0]}-{seeds[-1]}; pool {args.pool} feasible configurations in a "
        f"{args.half_angle:g} deg view cone; 6 x 20 deg sweeps"
    )

    # (a) motion time
    rng = np.random.default_rng(11)
    mt = [motion_times(s, rng) for s in setups]
    ratio_given = np.array([m["planned"] / m["given"] for m in mt])
    ratio_random = np.array([m["planned"] / m["random"] for m in mt])
    print("\n(a) motion time between the sweeps of the 56 planned configurations, order() against:")
    print(
        f"  the selection order:  planned / given  = {ratio_given.mean():.3f} "
        f"(seeds {ratio_given.min():.3f}-{ratio_given.max():.3f}); "
        f"planned {np.mean([m['planned'] for m in mt]):.0f} s, given {np.mean([m['given'] for m in mt]):.0f} s"
    )
    print(
        f"  20 random orders:     planned / random = {ratio_random.mean():.3f} "
        f"(seeds {ratio_random.min():.3f}-{ratio_random.max():.3f}); "
        f"random mean {np.mean([m['random'] for m in mt]):.0f} s"
    )
    print(
        f"  order() takes {np.mean([m['order_s'] for m in mt]) * 1e3:.0f} ms; its reported time equals "
        f"tour_time of its order to {max(abs(m['planned'] - m['recomputed']) for m in mt):.1e} s"
    )
    worst = 1.0 - ratio_random.max()
    print(goals.check("motion time saved against a random order, worst seed", worst, ">= 0.20", worst >= 0.20))

    # (b) observability
    print("\n(b) O1 of the planned set against 20 random sets of the same size from the same pool:")
    beat_all = True
    for count in (56, 28):
        ob = [observability(s, count, rng) for s in setups]
        r = np.array([o["planned"] / o["random"] for o in ob])
        rmax = np.array([o["planned"] / o["random_max"] for o in ob])
        beat_all &= bool(rmax.min() > 1.0)
        print(
            f"  {count} configurations: planned / random mean = {r.mean():.3f} (seeds {r.min():.3f}-{r.max():.3f}); "
            f"planned / best of 20 = {rmax.min():.3f} at worst"
        )
    print(
        goals.check(
            "planned O1 above the best random set, every seed (bench's own check)", float(beat_all), "1", beat_all
        )
    )

    # (c) calibration
    m = args.match
    designs: list[Design] = [
        ("random 56", "random", 56, False),
        ("random 28", "random", 28, False),
        ("O1 28", "O1", 28, False),
        ("O1+noise 28", "O1", 28, True),
        ("I 28", "I", 28, False),
        ("I+noise 28", "I", 28, True),
        (f"O1 {m}", "O1", m, False),
        (f"I+noise {m}", "I", m, True),
    ]
    pooled: dict[str, dict[str, list[float]]] = {d[0]: {k: [] for k in FIGURES} for d in designs}
    for s in setups:
        for name, vals in calibrations(s, designs, args.repeats).items():
            for k, v in vals.items():
                pooled[name][k] += v
    base = {k: np.array(pooled["random 56"][k]) for k in FIGURES}
    runs = len(base["truth"])
    print(
        f"\n(c) calibrations from generated sweeps with the cell's noise, {runs} runs a design "
        f"({len(seeds)} seeds x {args.repeats} noise draws, a new random set each); baseline random 56."
    )
    print(
        "  Ratios to random 56 of: the mean validation error vs truth (+- its standard error, paired by run);\n"
        "  the floor the fit's covariance predicts; the planner's own linearised floor; the error vs\n"
        "  measured validation poses (mostly their own noise)."
    )
    print(f"  {'design':13} {'vs truth um':>11} {'ratio':>6} {'+-':>6} {'floor':>6} {'planner':>8} {'measured':>9}")
    ratios: dict[str, dict[str, float]] = {}
    for name, *_ in designs:
        p = {k: np.array(v) for k, v in pooled[name].items()}
        paired = p["truth"] / base["truth"]
        ratios[name] = {k: float(p[k].mean() / base[k].mean()) for k in FIGURES}
        print(
            f"  {name:13} {1e3 * p['truth'].mean():11.3f} {ratios[name]['truth']:6.3f} "
            f"{paired.std(ddof=1) / math.sqrt(len(paired)):6.3f} {ratios[name]['floor']:6.3f} "
            f"{ratios[name]['linear']:8.3f} {ratios[name]['measured']:9.3f}"
        )
    bounds = [continuous_bound(s) for s in setups]
    lb = np.array([b[0] for b in bounds])
    print(
        f"  least error any 28 configurations of the pool can reach / random 56 (continuous I-optimal design, "
        f"cell noise): {lb.mean():.3f} (seeds {lb.min():.3f}-{lb.max():.3f}; equivalence ratio "
        f"{max(b[1] for b in bounds):.4f}, 1 at the optimum)"
    )
    for label, index, aware in (("O1", "O1", False), ("I+noise", "I", True)):
        count, ratio = smallest_match(setups[:3], index, aware)
        print(
            f"  smallest planned {label} count within 5 % of random 56 by the planner's floor (seeds "
            f"{seeds[0]}-{seeds[min(2, len(seeds) - 1)]}): {count} ({ratio:.3f}), {1 - count / 56:.0%} less robot time"
        )
    for name in ("O1 28", "I+noise 28"):
        r = ratios[name]["truth"]
        label = f"planned {name} / random 56, mean validation error vs truth"
        print(goals.check(label, r, "<= 1.05", r <= 1.05))

    if args.explore:
        print(
            "\n(c') the planner's linearised floor, 28 planned / 56 random from the same pool and cone, seeds "
            f"{seeds[0]}-{seeds[min(1, len(seeds) - 1)]} (n: weighed by the cell's noise; bound: any 28 of the pool):"
        )
        explore(seeds[:2], [25.0, 45.0, 60.0], [600, 2400])
    else:
        print("  (--explore tabulates every criterion over pool sizes 600/2400 and cones 25/45/60 deg)")

    # (d) select() time
    print("\n(d) planning.select, 56 of a 600 pool, median of 3 (CPU: this process's own, BLAS threads included;")
    print("    wall also holds waiting for the CPU on a busy machine):")
    times = select_times(setups[0])
    for index, (wall, cpu) in times.items():
        print(f"  {index:9}: CPU {cpu:.2f} s ({cpu / 2.0:.2f} x the 2 s budget), wall {wall:.2f} s")
    cpu = times["O1"][1]
    print(goals.check("select() O1 (the default) CPU time / 2 s", cpu / 2.0, "< 1", cpu < 2.0))
    slowest = max(times, key=lambda k: times[k][1])
    cpu = times[slowest][1]
    print(goals.check(f"select() slowest criterion ({slowest}) CPU time / 2 s", cpu / 2.0, "< 1", cpu < 2.0))
    print(f"\n{time.perf_counter() - t_start:.0f} s in all")
    return goals.finish(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
