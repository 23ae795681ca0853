"""Pose planning: feasibility and line of sight, observability-driven selection, motion-time order."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import simdata
from metrology import planning
from metrology.robot import builtin_model
from service.console import main

MODEL = builtin_model("ha06")
SPEC = planning.SweepSpec()
TRACKER = (2500.0, 300.0, 600.0)
VIEW = planning.View(TRACKER, math.radians(30.0))


def _angle_to_tracker(robot: simdata.Robot, q_deg) -> float:
    """Independent line-of-sight check: angle between {E}'s z and the line to the tracker, deg."""
    t = robot.fk(q_deg)
    to = np.asarray(TRACKER) - t[:3, 3]
    return math.degrees(math.acos(np.clip(t[:3, 2] @ to / np.linalg.norm(to), -1, 1)))


@pytest.fixture(scope="module")
def pool() -> np.ndarray:
    return planning.candidates(MODEL, 300, SPEC, VIEW, np.random.default_rng(0))


@pytest.mark.parametrize(("count", "max_draws", "stops_early"), [(300, 200_000, True), (3, 30_000, False)])
def test_a_tracker_out_of_range_fails_as_soon_as_it_is_hopeless(count, max_draws, stops_early):
    """The tracker 25 km away, past the view's 20 m range: 300 configurations cannot come from
    200,000 draws, and the planner says so after a few batches; 3 might come from 30,000 as far as
    it can tell, so it draws to the end."""
    view = planning.View((25_000_000.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="keep the reflector in view") as info:
        planning.candidates(MODEL, count, SPEC, view, np.random.default_rng(1), max_draws=max_draws)
    drawn = int(str(info.value).split(" after ")[1].split()[0])
    assert drawn < max_draws if stops_early else drawn >= max_draws
    assert drawn <= 20_000 or not stops_early


def test_candidates_keep_the_whole_sweep_in_limits_and_in_view(pool):
    robot = simdata.ha06()
    lim = MODEL.limits
    for q in pool[:40]:
        for k in range(SPEC.points):
            qk = q.copy()
            qk[-1] += SPEC.offsets()[k]
            assert np.all(qk >= lim[:, 0]) and np.all(qk <= lim[:, 1])
            assert _angle_to_tracker(robot, np.degrees(qk)) <= 30.0 + 1e-6


def test_impossible_view_is_a_clear_error():
    behind = planning.View((0.0, 0.0, -20000.0), math.radians(1.0), min_range=19000)
    with pytest.raises(ValueError, match="keep the reflector in view"):
        planning.candidates(MODEL, 50, SPEC, behind, np.random.default_rng(0), max_draws=20000)


def test_selection_beats_random_sets_on_every_index(pool):
    rng = np.random.default_rng(1)
    for index in planning.INDICES:
        chosen = planning.select(MODEL, pool, 28, SPEC, index)
        assert len(set(chosen.tolist())) == 28
        best = planning.observability(MODEL, pool[chosen], SPEC, index)
        randoms = [
            planning.observability(MODEL, pool[rng.choice(len(pool), 28, replace=False)], SPEC, index)
            for _ in range(10)
        ]
        assert best > max(randoms), index


def test_order_cuts_motion_time_by_a_fifth_against_random_orders(pool):
    speed = np.full(6, math.radians(30.0))
    accel = speed * 2
    configs = pool[:40]
    perm, planned = planning.order(configs, SPEC, speed, accel)
    assert sorted(perm.tolist()) == list(range(40))
    assert planned == pytest.approx(planning.tour_time(configs[perm], SPEC, speed, accel))
    rng = np.random.default_rng(2)
    random_mean = np.mean([planning.tour_time(configs[rng.permutation(40)], SPEC, speed, accel) for _ in range(20)])
    assert planned <= 0.8 * random_mean


def test_travel_time_trapezoid():
    speed, accel = np.array([1.0]), np.array([2.0])
    assert planning.travel_time(np.array([0.0]), np.array([0.25]), speed, accel) == pytest.approx(2 * math.sqrt(0.125))
    assert planning.travel_time(np.array([0.0]), np.array([3.0]), speed, accel) == pytest.approx(3.0 + 0.5)


def test_plan_cli_writes_feasible_configurations(tmp_path, capsys):
    out = tmp_path / "plan.json"
    code = main(
        [
            "plan",
            "--robot",
            "ha06",
            "--count",
            "12",
            "--tracker-at",
            ",".join(map(str, TRACKER)),
            "-o",
            str(out),
            "--pool",
            "150",
        ]
    )
    text = capsys.readouterr().out
    assert code == 0 and "observability O1" in text and "motion time" in text
    doc = json.loads(out.read_text())
    assert doc["format"] == "arcpose.joints/1" and len(doc["joints_deg"]) == 12
    robot = simdata.ha06()
    for q in doc["joints_deg"]:
        assert _angle_to_tracker(robot, q) <= 30.0


@pytest.mark.parametrize(
    "argv,fragment",
    [
        (["--tracker-at", "1,2"], "--tracker-at"),
        (["--tracker-at", "a,b,c"], "--tracker-at"),
        (["--tracker-at", "0,0,-30000", "--half-angle", "1"], "in view"),
        (["--tracker-at", "1,2,3", "--sweep", "2x10"], "--sweep"),
    ],
)
def test_plan_cli_bad_input_exits_2(tmp_path, capsys, argv, fragment):
    out = tmp_path / "plan.json"
    assert main(["plan", "--robot", "ha06", "--count", "5", "-o", str(out), "--pool", "200", *argv]) == 2
    err = capsys.readouterr().err
    assert fragment in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_spread_covers_each_joints_range_evenly():
    """planning.spread: 56 of 2,000 random configurations whose angles leave no wide gap on any joint (a
    joint held through its sweep is seen at one angle per configuration; issue 12's joint-error terms
    are functions of it). A random pick of the same pool leaves gaps about twice as wide."""
    rng = np.random.default_rng(4)
    pool = rng.uniform(-1.4, 1.4, (2000, 6))
    lo, hi = pool.min(axis=0), pool.max(axis=0)
    chosen = planning.spread(pool, 56, np.random.default_rng(5))
    assert len(set(chosen.tolist())) == 56
    random_pick = pool[:56]
    least = 6 / 57  # every gap 1/57 of its joint's range
    assert planning.spread_cost(pool[chosen], lo, hi) < 1.25 * least
    assert planning.spread_cost(random_pick, lo, hi) > 1.6 * least
    gap = np.diff(np.sort(pool[chosen], axis=0), axis=0).max(axis=0) / (hi - lo)
    assert gap.max() < 2.5 / 57
    assert np.diff(np.sort(random_pick, axis=0), axis=0).max(axis=0).min() / (hi - lo).max() > gap.max()


def test_plan_cli_spread_uses_planning_spread(tmp_path, capsys, monkeypatch):
    """``arcpose plan --index spread`` (and AutoPlan/PlannedSet ``index: spread``) picks by planning.spread."""
    picked = []
    real = planning.spread

    def spy(pool, count, rng, **kw):
        chosen = real(pool, count, rng, **kw)
        picked.append(np.degrees(pool[chosen]))
        return chosen

    monkeypatch.setattr(planning, "spread", spy)
    out = tmp_path / "plan.json"
    argv = ["plan", "--robot", "ha06", "--count", "12", "--tracker-at", ",".join(map(str, TRACKER))]
    assert main([*argv, "-o", str(out), "--pool", "150", "--index", "spread"]) == 0
    capsys.readouterr()
    q = np.array(json.loads(out.read_text())["joints_deg"])
    assert len(picked) == 1 and len(q) == 12
    assert sorted(map(tuple, np.round(q, 6))) == sorted(map(tuple, np.round(picked[0], 6)))
