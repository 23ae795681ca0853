"""The offline CLI: happy paths end to end, and every bad-input case of DESIGN.md."""

from __future__ import annotations

import copy
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import simdata
from service.console import main

ROBOT = simdata.ha06()


@pytest.fixture(scope="module")
def truth() -> simdata.Robot:
    return simdata.perturbed(ROBOT, np.random.default_rng(7))


@pytest.fixture(scope="module")
def docs(truth) -> tuple[dict, dict]:
    rng = np.random.default_rng(8)
    cal = simdata.sweeps_document(truth, simdata.configurations(rng, 40), rng, prefix="Q1")
    val = simdata.sweeps_document(truth, simdata.configurations(rng, 20), rng, prefix="Q2")
    return cal, val


def _write(path: Path, obj) -> Path:
    path.write_text(json.dumps(obj))
    return path


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_calibrate_writes_model_and_report(tmp_path, capsys, docs, truth):
    cal, val = docs
    s, v = _write(tmp_path / "s.json", cal), _write(tmp_path / "v.json", val)
    model, report = tmp_path / "model.json", tmp_path / "report.json"
    code, out, err = _run(
        capsys,
        "calibrate",
        str(s),
        "--robot",
        "ha06",
        "--validate",
        str(v),
        "-o",
        str(model),
        "--report",
        str(report),
    )
    assert code == 0, err
    assert "validation (n=20)" in out and "position mean [mm]" in out
    rep = json.loads(report.read_text())
    assert rep["format"] == "arcpose.report/1"
    assert len(rep["parameters"]) == 27
    assert {d["name"] for d in rep["dropped"]} == {"alpha0", "a0", "d1", "theta1", "d3", "d6", "theta6"}
    after = rep["statistics"]["validation"]["after"]["position_mm"]["mean"]
    before = rep["statistics"]["validation"]["before"]["position_mm"]["mean"]
    assert after < 0.03 and before > 20 * after
    # The calibrated model predicts the true robot at new configurations to the noise floor.
    m = json.loads(model.read_text())
    assert m["format"] == "arcpose.robot/1" and len(m["links"]) == 6
    q = simdata.configurations(np.random.default_rng(9), 5)
    joints = _write(tmp_path / "j.json", {"format": "arcpose.joints/1", "joints_deg": q.tolist()})
    code, out, err = _run(capsys, "predict", str(model), str(joints))
    assert code == 0, err
    poses = json.loads(out)["poses"]
    for qi, p in zip(q, poses, strict=True):
        assert np.linalg.norm(np.array(p["position_mm"]) - truth.fk(qi)[:3, 3]) < 0.05
        assert "covariance" not in p


def test_fit_both_methods(tmp_path, capsys, docs):
    s = _write(tmp_path / "s.json", docs[0])
    for method in ("ml", "paper"):
        out_path = tmp_path / f"{method}.json"
        code, out, err = _run(capsys, "fit", str(s), "-o", str(out_path), "--method", method)
        assert code == 0, err
        poses = json.loads(out_path.read_text())["poses"]
        assert len(poses) == 40 and poses[0]["id"] == "Q1-001"
        r = np.array(poses[0]["rotation"])
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-9)
        assert (poses[0]["covariance"] is None) == (method == "paper")


def _bad_cases() -> dict[str, tuple]:
    """name -> (mutation of a sweeps document, expected fragments of the one-line message)."""

    def nan(d):
        d["sweeps"][3]["points"][2]["xyz_mm"][1] = float("nan")

    def missing(d):
        del d["sweeps"][1]["points"][4]["joints_deg"]

    def few(d):
        d["sweeps"][2]["points"] = d["sweeps"][2]["points"][:2]

    def off_circle(d):
        d["sweeps"][5]["points"][3]["xyz_mm"][0] += 3.0

    def last_still(d):
        for p in d["sweeps"][0]["points"]:
            p["joints_deg"][5] = d["sweeps"][0]["points"][0]["joints_deg"][5]

    def other_moves(d):
        d["sweeps"][4]["points"][5]["joints_deg"][2] += 0.5

    def dup(d):
        d["sweeps"][6]["id"] = d["sweeps"][0]["id"]

    def inf(d):
        d["sweeps"][2]["points"][0]["joints_deg"][0] = float("inf")

    def wrong_len(d):
        d["sweeps"][1]["points"][1]["xyz_mm"] = [1.0, 2.0]

    def five_joints(d):
        for s in d["sweeps"]:
            for p in s["points"]:
                p["joints_deg"] = p["joints_deg"][1:]

    def fmt(d):
        d["format"] = "arcpose.poses/1"

    return {
        "nan": (nan, ["sweeps[3] (Q1-004).points[2].xyz_mm[1]", "nan"]),
        "inf": (inf, ["sweeps[2] (Q1-003).points[0].joints_deg[0]", "inf"]),
        "missing": (missing, ["sweeps[1] (Q1-002).points[4].joints_deg", "missing field"]),
        "few": (few, ["sweeps[2] (Q1-003).points", "at least 3"]),
        "off_circle": (off_circle, ["sweeps[5] (Q1-006).points", "circle"]),
        "last_still": (last_still, ["sweeps[0] (Q1-001).points[1].joints_deg[5]", "last joint"]),
        "other_moves": (other_moves, ["sweeps[4] (Q1-005).points[5].joints_deg[2]", "joint 3 moved"]),
        "dup": (dup, ["sweeps[6] (Q1-001).id", "duplicate"]),
        "wrong_len": (wrong_len, ["sweeps[1] (Q1-002).points[1].xyz_mm", "3 numbers"]),
        "five_joints": (five_joints, ["joints_deg", "has 5 joints"]),
        "fmt": (fmt, ["format", "arcpose.sweeps/1"]),
    }


# fit has no robot, so it cannot compare the joint count.
@pytest.mark.parametrize(
    "command,case",
    [(c, k) for c in ("fit", "calibrate") for k in sorted(_bad_cases()) if (c, k) != ("fit", "five_joints")],
)
def test_bad_input_exits_2_names_place_writes_nothing(tmp_path, capsys, docs, case, command):
    mutate, fragments = _bad_cases()[case]
    bad = copy.deepcopy(docs[0])
    mutate(bad)
    s = tmp_path / "bad.json"
    s.write_text(json.dumps(bad))  # json writes NaN/Infinity literals, as a careless tool would
    outputs = [tmp_path / "out.json", tmp_path / "report.json"]
    argv = [command, str(s), "-o", str(outputs[0])]
    if command == "calibrate":
        argv += ["--robot", "ha06", "--report", str(outputs[1])]
    code, out, err = _run(capsys, *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert str(s) in lines[0]
    for frag in fragments:
        assert frag in lines[0], lines[0]
    assert not any(p.exists() for p in outputs)
    assert list(tmp_path.iterdir()) == [s]


def test_bad_validation_file_is_named(tmp_path, capsys, docs):
    bad = copy.deepcopy(docs[1])
    bad["sweeps"][2]["points"][1]["xyz_mm"][2] = float("nan")
    s, v = _write(tmp_path / "s.json", docs[0]), tmp_path / "v.json"
    v.write_text(json.dumps(bad))
    code, _, err = _run(
        capsys,
        "calibrate",
        str(s),
        "--robot",
        "ha06",
        "--validate",
        str(v),
        "--report",
        str(tmp_path / "r.json"),
    )
    assert code == 2 and str(v) in err and "sweeps[2] (Q2-003).points[1].xyz_mm[2]" in err
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("text,fragment", [("{not json", "invalid JSON"), (None, "no such file")])
def test_unreadable_files(tmp_path, capsys, text, fragment):
    s = tmp_path / "s.json"
    if text is not None:
        s.write_text(text)
    code, _, err = _run(capsys, "fit", str(s))
    assert code == 2 and fragment in err and len(err.strip().splitlines()) == 1


def test_bad_robot_model_file(tmp_path, capsys, docs):
    model = simdata.ha06().model_dict()
    model["links"][2]["a_mm"] = "560"
    m, s = _write(tmp_path / "m.json", model), _write(tmp_path / "s.json", docs[0])
    code, _, err = _run(capsys, "calibrate", str(s), "--robot", str(m))
    assert code == 2 and f"{m}: links[2].a_mm: must be a number" in err
    code, _, err = _run(capsys, "calibrate", str(s), "--robot", "no-such-robot")
    assert code == 2 and "not a built-in robot" in err


def test_predict_rejects_out_of_limit_and_nan_joints(tmp_path, capsys):
    for row, frag in (
        ([0, 0, 0, 0, 200, 0], "joints_deg[1][4]"),
        ([0, 0, math.nan, 0, 0, 0], "joints_deg[1][2]"),
    ):
        j = tmp_path / "j.json"
        j.write_text(json.dumps({"format": "arcpose.joints/1", "joints_deg": [[0] * 6, row]}))
        out = tmp_path / "p.json"
        code, _, err = _run(capsys, "predict", "ha06", str(j), "-o", str(out))
        assert code == 2 and frag in err and not out.exists()


def test_encoder_noise_never_trips_the_checks(tmp_path, capsys, docs):
    noisy = copy.deepcopy(docs[0])
    rng = np.random.default_rng(3)
    for s in noisy["sweeps"]:
        for p in s["points"]:
            p["joints_deg"] = [v + rng.normal(0, 0.001) for v in p["joints_deg"]]
    s = _write(tmp_path / "s.json", noisy)
    code, _, err = _run(capsys, "calibrate", str(s), "--robot", "ha06")
    assert code == 0, err


def test_console_script_runs_the_example(tmp_path):
    exe = shutil.which("arcpose", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("the arcpose console script is not installed in this environment")
    subprocess.run([exe, "example", "-o", str(tmp_path)], check=True, capture_output=True)
    res = subprocess.run(
        [
            exe,
            "calibrate",
            str(tmp_path / "ha06_sweeps.json"),
            "--robot",
            "ha06",
            "--validate",
            str(tmp_path / "ha06_validation.json"),
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    assert "validation (n=56)" in res.stdout


def test_calibrate_needs_eight_sweeps_and_copes_with_few(tmp_path, capsys, docs):
    few = copy.deepcopy(docs[0])
    few["sweeps"] = few["sweeps"][:5]
    s = _write(tmp_path / "few.json", few)
    code, _, err = _run(capsys, "calibrate", str(s), "--robot", "ha06", "--report", str(tmp_path / "r.json"))
    assert code == 2 and "sweeps: has 5 sweeps; a calibration needs at least 8" in err
    assert not (tmp_path / "r.json").exists()
    eight = copy.deepcopy(docs[0])
    eight["sweeps"] = eight["sweeps"][:8]  # too few to cross-validate: auto keeps the geometric model
    code, out, err = _run(capsys, "calibrate", str(_write(tmp_path / "eight.json", eight)), "--robot", "ha06")
    assert code == 0, err
    assert "-> geometric" in out


def test_fit_models_the_held_joints_of_a_robot_it_knows(tmp_path, capsys, truth):
    rng = np.random.default_rng(21)
    doc = simdata.sweeps_document(
        truth, simdata.configurations(rng, 30), rng, joints=simdata.realistic_joints(rng), sigma_mm_per_m=0.0025
    )
    assert doc["robot"] == "ha06"
    named = _write(tmp_path / "named.json", doc)
    anon = _write(tmp_path / "anon.json", {**doc, "robot": None})
    jitter = {}
    for path, extra in ((named, ()), (anon, ()), (anon, ("--robot", "ha06"))):
        out = tmp_path / "poses.json"
        code, _, err = _run(capsys, "fit", str(path), "-o", str(out), *extra)
        assert code == 0, err
        jitter[(path.name, extra)] = json.loads(out.read_text())["fit"]["held_joint_jitter_deg"]
    # asked for with --robot: the term is fitted (realistic joints jitter by about 0.0005 deg); else not
    assert 1e-4 < jitter[("anon.json", ("--robot", "ha06"))] < 5e-3
    assert jitter[("named.json", ())] == jitter[("anon.json", ())] == 0.0
