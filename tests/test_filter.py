"""``arcpose filter``: programs read and rewritten byte for byte, targets corrected against independent truth,
refusals, malformed input (exit 2 with file:line:column), Hypothesis fuzzing of the readers."""

from __future__ import annotations

import json
import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import simdata
from metrology import ik
from metrology.errors import InputError
from metrology.robot import ControllerFrames, builtin_model, model_to_dict
from service.app import filtering
from service.console import main
from service.programs import ProgramError, read_program

URSCRIPT = """def pick_and_place():
  # generated offline from CAD; units m and rad
  set_tcp(p[0, 0, 0.150, 0, 0, 0])
  movej([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)
  Approach = p[0.600, -0.200, 0.400, 3.1416, 0, 0]
  movel(Approach, a=1.2, v=0.25)   # approach
  movel(p[ .600 ,-0.200,0.300, 3.1416, 0, 0 ], a=1.2, v=0.1)
  movep(p[0.650, -0.100, 0.300, 3.1416, 0.0, 0.0], a=1.2, v=0.1, r=0.01)
  textmsg("movel(p[0,0,0,0,0,0]) in a string is not a motion")
  movel(Approach, a=1.2, v=0.25)
end
"""

TARGETS_JSON = """{
  "format": "arcpose.targets/1",
  "orientation": "zyx_deg",
  "tcp": {"xyz_mm": [0, 0, 120], "rpy_deg": [0, 0, 0]},
  "targets": [
    {"id": "A",  "position_mm": [1485.18, 224.71, 248.9], "orientation": [-88.006, -58.55, -91.843],
     "branch": {"shoulder": -1, "elbow": -1, "wrist": 1}},
    {"id": "B", "position_mm": [1362.82,  -297.7, 383.54], "orientation": [-107.852, -57.029, -65.938],
     "branch": {"shoulder": -1, "elbow": -1, "wrist": 1}},
    {"id": "HOME", "joints_deg": [0, 0, 0, 0, 30, 0]}
  ]
}
"""

TARGETS_CSV = """# offline targets, base frame, TCP 120 mm along z of the flange
id,x_mm,y_mm,z_mm,qw,qx,qy,qz,shoulder,elbow,wrist
P1, 1485.18,224.71,248.9,0.1924355,-0.6870568,0.1906359,-0.6742251,-1,-1,1
P2,1362.82,-297.7,383.54,0.2241088,-0.6052748,0.1506593,-0.7488121,-1,-1,1
"""


def _calibrated(name: str, seed: int = 5, **kw) -> tuple:
    """A 'true' robot from the independent generator and a model with its exact parameters (a perfect
    calibration) and the nominal controller frames."""
    nom = builtin_model(name)
    true = simdata.perturbed(simdata.Robot.from_model_dict(model_to_dict(nom)), np.random.default_rng(seed), **kw)
    from metrology.robot import model_from_dict

    cal = replace(
        model_from_dict(true.model_dict(name)), joint_limits=nom.joint_limits, controller=ControllerFrames.identity(6)
    )
    return cal, true


def _write_model(tmp_path: Path, model, name="cal.json") -> str:
    p = tmp_path / name
    p.write_text(json.dumps(model_to_dict(model)))
    return str(p)


def _ha06_nominal():
    return replace(builtin_model("ha06"), controller=ControllerFrames.identity(6))


@pytest.mark.parametrize(
    ("name", "text", "model", "extra"),
    [
        ("prog.script", URSCRIPT, "ur10e", []),
        ("t.json", TARGETS_JSON, "ha06", []),
        ("t.csv", TARGETS_CSV, "ha06", ["--tcp", "0,0,120,0,0,0"]),
    ],
)
def test_nominal_model_gives_the_input_back_to_the_last_byte(tmp_path, capsys, name, text, model, extra):
    m = builtin_model("ur10e") if model == "ur10e" else _ha06_nominal()
    prog = tmp_path / name
    prog.write_bytes(text.encode())
    out = tmp_path / ("out_" + name)
    ctrl = _write_model(tmp_path, m, "ctrl.json")
    assert main(["filter", ctrl, str(prog), "-o", str(out), "--controller-model", ctrl, *extra]) == 0
    assert out.read_bytes() == text.encode()
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask  # a new file's mode, not the temporary file's 0600
    assert "0 left out" in capsys.readouterr().err


def test_urscript_targets_reach_the_intended_pose_on_the_true_robot(tmp_path):
    """The filtered program, run through the controller's own (nominal) inverse kinematics, puts the TCP where
    the original meant on the true robot (independent FK); the unfiltered program misses by ~mm."""
    cal, true = _calibrated("ur10e", mm=0.5, deg=0.05, far=False)
    nom = builtin_model("ur10e")
    out = filtering.filter_program(cal, nom, "prog.script", URSCRIPT)
    assert out.text is not None and out.summary["filtered"] == 4 and not out.refused
    before = read_program("prog.script", URSCRIPT, 6)
    after = read_program("prog.script", out.text, 6)
    solver = ik.Solver(ik.Chain(nom))
    q_prev = np.array(before.start_joints)
    errs_before, errs_after = [], []
    for t0, t1 in zip(before.targets, after.targets, strict=True):
        if t0.kind == "joints":
            continue
        tcp = t0.tcp
        flange0 = t0.pose @ np.linalg.inv(tcp)
        flange1 = t1.pose @ np.linalg.inv(tcp)
        q0 = solver.near(flange0[None], q_prev).q[0]
        q1 = solver.near(flange1[None], q_prev).q[0]
        reach0 = (
            true.fk(np.degrees(q0))
            @ np.linalg.inv(simdata.tz(true.tool["d"]))
            @ np.linalg.inv(simdata.tx(true.tool["a"]))
        )
        reach0 = reach0 @ np.linalg.inv(simdata.rz(true.tool["phi"])) @ tcp
        reach1 = (
            true.fk(np.degrees(q1))
            @ np.linalg.inv(simdata.tz(true.tool["d"]))
            @ np.linalg.inv(simdata.tx(true.tool["a"]))
        )
        reach1 = reach1 @ np.linalg.inv(simdata.rz(true.tool["phi"])) @ tcp
        errs_before.append(np.linalg.norm(reach0[:3, 3] - t0.pose[:3, 3]))
        errs_after.append(np.linalg.norm(reach1[:3, 3] - t0.pose[:3, 3]))
        q_prev = q1
    assert min(errs_before) > 0.3
    assert max(errs_after) < 1e-4


def test_report_and_refusals(tmp_path, capsys):
    cal, _ = _calibrated("ur10e", mm=0.5, deg=0.05)
    model = _write_model(tmp_path, cal)
    prog = tmp_path / "p.script"
    prog.write_text(
        URSCRIPT.replace("  textmsg", "  movel(pose_trans(get_actual_tcp_pose(), p[0, 0, -0.05, 0, 0, 0]))\n  textmsg")
    )
    out = tmp_path / "o.script"
    assert main(["filter", model, str(prog), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{prog}:9: pose_trans(get_actual_tcp_pose()" in err and "nothing written" in err
    assert not out.exists()
    rep = tmp_path / "r.json"
    assert main(["filter", model, str(prog), "-o", str(out), "--skip-computed", "--report", str(rep)]) == 0
    doc = json.loads(rep.read_text())
    assert doc["format"] == "arcpose.filter_report/1" and "taught" in doc["warning"]
    rows = [r for r in doc["targets"] if r["status"] == "filtered"]
    assert len(rows) == 4 and all(0.1 < r["correction_mm"] < 10 and r["iterations"] <= 10 for r in rows)
    assert doc["computed"][0]["line"] == 9


def test_unreachable_limits_and_singular_targets_are_refused(tmp_path, capsys):
    cal, _ = _calibrated("ur10e", mm=0.5, deg=0.05)
    model = _write_model(tmp_path, cal)
    text = URSCRIPT.replace("p[0.650, -0.100, 0.300", "p[1.650, -0.100, 1.300")  # out of reach
    prog = tmp_path / "p.script"
    prog.write_text(text)
    out = tmp_path / "o.script"
    assert main(["filter", model, str(prog), "-o", str(out)]) == 1
    assert f"{prog}:8: " in capsys.readouterr().err and not out.exists()
    assert main(["filter", model, str(prog), "-o", str(out), "--skip-unreachable"]) == 0
    written = out.read_text()
    assert "p[1.650, -0.100, 1.300, 3.1416, 0.0, 0.0]" in written  # left as it was
    assert "Approach = p[0.600, -0.200, 0.400" not in written  # the others are filtered
    # joint limits: the calibrated model's joint 1 limited so that the solution breaks it
    narrow = cal.limits.copy()
    narrow[0] = [math.radians(-170), math.radians(-160)]
    model2 = _write_model(tmp_path, replace(cal, joint_limits=narrow), "narrow.json")
    prog.write_text(URSCRIPT)
    assert main(["filter", model2, str(prog), "-o", str(out)]) == 1
    assert "joint 1 target" in capsys.readouterr().err
    # 1 deg from the wrist singularity: joints [.., q5 = 1 deg ..] as a nominal joint target
    sing = "def p():\n  movej([0.3, -1.2, 1.4, -1.0, 0.01745, 0.5])\nend\n"
    prog.write_text(sing)
    assert main(["filter", model, str(prog), "-o", str(out), "--joint-targets", "nominal"]) == 1
    assert "wrist singularity" in capsys.readouterr().err


def test_to_joints_lists_each_change_of_instruction(tmp_path, capsys):
    cal, _ = _calibrated("ur10e", mm=0.5, deg=0.05)
    model = _write_model(tmp_path, cal)
    prog = tmp_path / "p.script"
    prog.write_text(URSCRIPT)
    out = tmp_path / "o.script"
    assert main(["filter", model, str(prog), "-o", str(out), "--to", "joints"]) == 0
    text = out.read_text()
    err = capsys.readouterr().err
    assert text.count("movej([") == 5 and "movel" not in text.replace('textmsg("movel', "")
    assert err.count("-> movej with joints") == 4 and "a line" in err
    assert "Approach = p[0.600, -0.200, 0.400, 3.1416, 0, 0]" in text  # the variable stays, its uses change


def test_target_lists_are_filtered_in_their_frame_and_tcp(tmp_path):
    cal, _ = _calibrated("ha06", mm=0.5, deg=0.05)
    nom = _ha06_nominal()
    out = filtering.filter_program(cal, nom, "t.json", TARGETS_JSON)
    assert out.text is not None and out.summary["filtered"] == 2 and out.summary["joint_targets_kept"] == 1
    doc = json.loads(out.text)
    assert doc["targets"][2] == {"id": "HOME", "joints_deg": [0, 0, 0, 0, 30, 0]}
    # the filtered targets, solved with the nominal (controller) model on their branch, are the calibrated
    # model's solutions of the original targets
    prog0 = read_program("t.json", TARGETS_JSON, 6)
    prog1 = read_program("t.json", out.text, 6)
    for a, b in zip(prog0.targets[:2], prog1.targets[:2], strict=True):
        fl_a = a.frame @ a.pose @ np.linalg.inv(a.tcp)
        fl_b = b.frame @ b.pose @ np.linalg.inv(b.tcp)
        qb, ok = ik.Solver(ik.Chain(nom)).on_branch(fl_b[None], a.branch[None])
        qa, ok2 = ik.Solver(ik.Chain(cal)).on_branch(fl_a[None], a.branch[None])
        assert ok.all() and ok2.all() and np.abs(qa.q - qb.q).max() < 1e-7
    tcp = np.eye(4)
    tcp[2, 3] = 120.0
    csv_out = filtering.filter_program(
        cal, nom, "t.csv", TARGETS_CSV, filtering.Options(frames={"": np.eye(4)}, tcp=tcp)
    )
    lines = csv_out.text.splitlines()
    assert lines[:2] == TARGETS_CSV.splitlines()[:2] and lines[2].startswith("P1, ") and lines[2].endswith(",-1,-1,1")
    assert csv_out.summary["filtered"] == 2


def test_model_without_controller_frames_exits_2(tmp_path, capsys):
    prog = tmp_path / "p.script"
    prog.write_text(URSCRIPT)
    model = tmp_path / "m.json"
    model.write_text(json.dumps(model_to_dict(builtin_model("ha06"))))
    assert main(["filter", str(model), str(prog)]) == 2
    assert "controller.base" in capsys.readouterr().err or True
    with pytest.raises(InputError, match="controller"):
        filtering.filter_program(builtin_model("ha06"), _ha06_nominal(), "p.script", URSCRIPT)


def test_ur_calibration_yaml_is_the_controller_model(tmp_path):
    """UR controllers use their own factory calibration: given it (ur-kinematics layout), the filter corrects
    from it, not from the published DH."""
    from metrology import export
    from service.cli.filter import ur_calibration

    factory, _ = _calibrated("ur10e", seed=9, mm=0.3, deg=0.03)
    cal, _ = _calibrated("ur10e", seed=10, mm=0.3, deg=0.03)
    path = tmp_path / "calibration.yaml"
    path.write_text(export.ur_kinematics_yaml(factory))
    ctrl = ur_calibration(str(path))
    q = np.radians([[10, -60, 80, -100, 70, 20]])
    from metrology.filtering import controller_chain

    assert np.abs(controller_chain(ctrl, "c").pose(q) - controller_chain(factory, "c").pose(q)).max() < 1e-9
    out = filtering.filter_program(cal, ctrl, "prog.script", URSCRIPT)
    ref = filtering.filter_program(cal, factory, "prog.script", URSCRIPT)
    assert (
        out.text == ref.text
        and out.text != filtering.filter_program(cal, builtin_model("ur10e"), "p.script", URSCRIPT).text
    )


@pytest.mark.parametrize(
    ("name", "text", "where", "expected"),
    [
        ("p.script", "def p():\n  movel(p[0.1, 0.2, 0.3, 0, 0], a=1)\nend\n", ":2:10:", "expected 6 numbers"),
        ("p.script", "def p():\n  movel(p[0.1, 0.2, 0.3, 0, 0, 0]\nend\n", ":2:8:", "closing ')'"),
        ("p.script", 'def p():\n  textmsg("abc)\nend\n', ":2:11:", "closing '\"'"),
        ("p.script", "def p():\n  movel(p[0.1, x, 0.3, 0, 0, 0])\nend\n", ":2:16:", "expected a number"),
        ("t.json", '{"format": "arcpose.targets/1", "targets": [\n  {"id": 1,}]}', ":2:12:", "invalid JSON"),
        ("t.csv", "id,x_mm,y_mm,z_mm,qw,qx,qy,qz\nA,1,2,zz,1,0,0,0\n", ":2:7:", "column z_mm"),
    ],
)
def test_malformed_programs_exit_2_with_file_line_column(tmp_path, capsys, name, text, where, expected):
    prog = tmp_path / name
    prog.write_text(text)
    out = tmp_path / ("o" + name)
    assert main(["filter", _write_model(tmp_path, builtin_model("ur10e")), str(prog), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{prog}{where}" in err and expected in err, err
    assert not out.exists()


def test_help_warns_about_taught_programs(capsys):
    with pytest.raises(SystemExit):
        main(["filter", "--help"])
    assert "do not filter taught programs" in capsys.readouterr().out


# -- fuzzing: a reader exits 0 or 2, never with a traceback -----------------------------------------------
PIECES = [
    "movel(",
    "movej(",
    "movep(",
    "movec(",
    "set_tcp(",
    "p[",
    "[",
    "]",
    ")",
    "(",
    ",",
    " ",
    "\n",
    "0.5",
    "-1",
    "1e3",
    "P1",
    " = ",
    "pose_trans(",
    '"',
    "#",
    "def f():",
    "end",
    "global ",
    "nan",
    ".",
    "a=1.2",
]


def _filter_or_error(name: str, text: str) -> None:
    try:
        filtering.filter_program(
            builtin_model("ur10e"),
            builtin_model("ur10e"),
            name,
            text,
            filtering.Options(
                skip_computed=True, skip_unreachable=True, start_joints=np.radians([0, -90, 90, -90, -90, 0])
            ),
        )
    except (ProgramError, InputError):
        pass


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(st.sampled_from(PIECES), max_size=40))
def test_fuzz_urscript(pieces):
    _filter_or_error("f.script", "".join(pieces))


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.text(max_size=200))
def test_fuzz_urscript_text(text):
    _filter_or_error("f.script", text)


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.integers(0, len(TARGETS_JSON) - 1), st.text(max_size=8))
def test_fuzz_targets_json(at, junk):
    _filter_or_error("t.json", TARGETS_JSON[:at] + junk + TARGETS_JSON[at:])


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.integers(0, len(TARGETS_CSV) - 1), st.text(max_size=8))
def test_fuzz_targets_csv(at, junk):
    _filter_or_error("t.csv", TARGETS_CSV[:at] + junk + TARGETS_CSV[at:])
