"""metrology.robot: built-in models, the arcpose.robot/1 dictionary, names and joint checks."""

from __future__ import annotations

import copy
import json
import math
import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import simdata
from metrology.errors import InputError
from metrology.kinematics import forward, forward_vector
from metrology.robot import (
    RobotModel,
    builtin_model,
    builtin_models,
    check_joints,
    model_from_dict,
    model_to_dict,
    parameter_is_angle,
    parameter_names,
)

# --- built-in models against their published sources, through independent FK -------------------

PUMA_CRAIG = [(0, 0, 0), (-90, 0, 0), (0, 431.8, 149.09), (-90, 20.32, 433.07), (90, 0, 0), (-90, 0, 0)]
UR = {
    # Universal Robots' published nominal standard DH: d, a (mm), alpha (deg).
    "ur5e": ([162.5, 0, 0, 133.3, 99.7, 99.6], [0, -425.0, -392.2, 0, 0, 0], [90, 0, 0, 90, -90, 0]),
    "ur10e": ([180.7, 0, 0, 174.15, 119.85, 116.55], [0, -612.7, -571.55, 0, 0, 0], [90, 0, 0, 90, -90, 0]),
}


def _joints(count=15, seed=0):
    return np.random.default_rng(seed).uniform(-170, 170, (count, 6))


def test_ha06_is_table_3():
    q = _joints()
    sim = simdata.ha06()
    np.testing.assert_allclose(
        forward(builtin_model("ha06"), np.radians(q)), [sim.fk(qi) for qi in q], rtol=0, atol=1e-8
    )


def test_puma560_is_craigs_modified_dh():
    sim = simdata.Robot(
        [{"alpha": a, "a": b, "d": c, "beta": 0.0, "theta": 0.0} for a, b, c in PUMA_CRAIG],
        {"phi": 0.0, "a": 120.0, "d": 80.0},
    )
    q = _joints()
    np.testing.assert_allclose(
        forward(builtin_model("puma560"), np.radians(q)), [sim.fk(qi) for qi in q], rtol=0, atol=1e-8
    )


def _rz(q):
    c, s = math.cos(q), math.sin(q)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _trans(x, y, z):
    t = np.eye(4)
    t[:3, 3] = x, y, z
    return t


@pytest.mark.parametrize("name", sorted(UR))
def test_ur_models_are_the_published_standard_dh(name):
    d, a, alpha = UR[name]
    model = builtin_model(name)
    phi, ta, td = model.tool  # the reflector arm is the project's choice; the arm is the spec
    q = np.radians(_joints(seed=2))
    for qi, t in zip(q, forward(model, q), strict=True):
        ref = np.eye(4)
        for k in range(6):  # standard DH: Rz(q) Tz(d) Tx(a) Rx(alpha)
            ref = ref @ _rz(qi[k]) @ _trans(0, 0, d[k]) @ _trans(a[k], 0, 0) @ _rx(math.radians(alpha[k]))
        ref = ref @ _rz(phi) @ _trans(ta, 0, 0) @ _trans(0, 0, td)
        np.testing.assert_allclose(t, ref, rtol=0, atol=1e-8)


def test_builtins_are_complete_and_unknown_names_fail():
    models = builtin_models()
    assert set(models) == {"ha06", "puma560", "ur5e", "ur10e"}
    for name, m in models.items():
        assert m.name == name
        assert m.links.shape == (6, 5) and m.tool.shape == (3,)
        assert m.limits.shape == (6, 2) and np.all(m.limits[:, 0] < m.limits[:, 1])
        np.testing.assert_array_equal(m.base, np.zeros(6))
    with pytest.raises(KeyError, match="unknown robot"):
        builtin_model("kuka")


# --- parameter names and vector layout ------------------------------------------------------


def _sim_with(sim: simdata.Robot, name: str, delta: float) -> simdata.Robot:
    """Perturb the simdata robot's field that the paper-style name refers to (deg or mm)."""
    sim = copy.deepcopy(sim)
    base = dict(zip(("x", "y", "z"), range(3), strict=True))
    rpy = dict(zip(("roll", "pitch", "yaw"), range(3), strict=True))
    if name.startswith("base_"):
        key = name[5:]
        if key in base:
            xyz = list(sim.base_xyz)
            xyz[base[key]] += delta
            sim.base_xyz = tuple(xyz)
        else:
            r = list(sim.base_rpy)
            r[rpy[key]] += delta
            sim.base_rpy = tuple(r)
    elif name.startswith("tool_"):
        sim.tool[name[5:]] += delta
    else:
        field, idx = re.fullmatch(r"([a-z]+)(\d)", name).groups()
        # alpha_{i-1}, a_{i-1}, beta_{i-1} belong to link i, as do d_i and theta_i.
        link = int(idx) if field in ("alpha", "a", "beta") else int(idx) - 1
        sim.links[link][field] = sim.links[link].get(field, 0.0) + delta
    return sim


def test_parameter_names_address_the_right_parameter(to_vector):
    names = parameter_names(6)
    assert len(names) == len(set(names)) == 6 + 5 * 6 + 3
    is_angle = parameter_is_angle(6)
    sim = simdata.ha06()
    sim.base_xyz, sim.base_rpy = (100.0, -200.0, 300.0), (10.0, 20.0, 30.0)
    p0 = to_vector(sim)
    q = _joints(5, seed=3)
    for j, name in enumerate(names):
        delta = 0.7 if is_angle[j] else 3.0  # deg or mm
        expected = np.array([_sim_with(sim, name, delta).fk(qi) for qi in q])
        p = p0.copy()
        p[j] += math.radians(delta) if is_angle[j] else delta
        np.testing.assert_allclose(forward_vector(p, 6, np.radians(q)), expected, atol=1e-8, err_msg=name)


def test_vector_round_trip():
    m = builtin_model("ur10e")
    p = m.vector() + np.arange(m.vector().size) * 0.01
    m2 = m.with_vector(p)
    np.testing.assert_array_equal(m2.vector(), p)
    assert m2.name == m.name and m2.n_joints == 6
    np.testing.assert_array_equal(m.vector(), builtin_model("ur10e").vector())  # original untouched


# --- arcpose.robot/1 ------------------------------------------------------------------------

deg = st.floats(-180, 180, allow_nan=False)
mm = st.floats(-2000, 2000, allow_nan=False)


@st.composite
def models(draw):
    n = draw(st.integers(1, 8))
    links = np.array([[draw(deg), draw(mm), draw(deg), draw(mm), draw(deg)] for _ in range(n)])
    links[:, [0, 2, 4]] = np.radians(links[:, [0, 2, 4]])
    lims = []
    for _ in range(n):
        lo = draw(st.floats(-360, 359))
        lims.append((lo, draw(st.floats(lo + 0.5, 360))))
    base = np.array([draw(mm), draw(mm), draw(mm), *np.radians([draw(deg), draw(deg), draw(deg)])])
    return RobotModel(
        name=draw(st.text(min_size=1, max_size=12)),
        links=links,
        tool=np.array([math.radians(draw(deg)), draw(mm), draw(mm)]),
        base=base,
        joint_limits=np.radians(lims),
    )


@given(models())
def test_model_dict_round_trip(m):
    d = model_to_dict(m)
    assert d["format"] == "arcpose.robot/1"
    assert len(d["links"]) == len(d["joint_limits_deg"]) == m.n_joints
    back = model_from_dict(json.loads(json.dumps(d)))  # through real JSON text
    assert back.name == m.name
    np.testing.assert_allclose(back.links, m.links, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(back.tool, m.tool, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(back.base, m.base, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(back.limits, m.limits, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(model_from_dict(model_to_dict(back)).vector(), m.vector(), atol=1e-12)


def test_model_dict_units_are_degrees_and_mm():
    d = model_to_dict(builtin_model("ha06"))
    assert d["links"][1] == {"alpha_deg": 90.0, "a_mm": 200.0, "beta_deg": 0.0, "d_mm": 0.0, "theta_deg": 0.0}
    assert d["tool"] == {"phi_deg": 0.0, "a_mm": 200.0, "d_mm": 100.0}
    assert d["joint_limits_deg"][0] == pytest.approx([-170, 170])


def test_model_from_simdata_dict_matches_independent_fk():
    rng = np.random.default_rng(11)
    sim = simdata.perturbed(simdata.ha06(), rng)
    m = model_from_dict(sim.model_dict("mine"))
    assert m.name == "mine"
    q = _joints(8, seed=4)
    np.testing.assert_allclose(forward(m, np.radians(q)), [sim.fk(qi) for qi in q], atol=1e-8)


def test_optional_fields_default():
    d = {
        "format": "arcpose.robot/1",
        "links": [{"alpha_deg": 0, "a_mm": 0, "d_mm": 100}, {"alpha_deg": 90, "a_mm": 50, "d_mm": 0}],
        "tool": {"phi_deg": 0, "a_mm": 10, "d_mm": 20},
    }
    m = model_from_dict(d)
    np.testing.assert_array_equal(m.base, np.zeros(6))
    np.testing.assert_array_equal(m.links[:, [2, 4]], 0.0)
    assert m.joint_limits is None and m.limits.shape == (2, 2)


def _valid():
    # Through JSON: simdata repeats one list object for every joint limit.
    return json.loads(json.dumps(simdata.ha06().model_dict("ha06")))


def _set(path, value):
    def mutate(d):
        *head, last = path
        for k in head:
            d = d[k]
        if value is KeyError:
            del d[last]
        else:
            d[last] = value

    return mutate


BAD = [
    ("format", _set(["format"], "arcpose.robot/2")),
    ("links", _set(["links"], KeyError)),
    ("links", _set(["links"], [])),
    ("links[2]", _set(["links", 2], [0, 1, 2])),
    ("links[1].a_mm", _set(["links", 1, "a_mm"], KeyError)),
    ("links[0].d_mm", _set(["links", 0, "d_mm"], float("nan"))),
    ("links[3].alpha_deg", _set(["links", 3, "alpha_deg"], "90")),
    ("links[0].alpha_deg", _set(["links", 0, "alpha_deg"], True)),
    ("links[4].beta_deg", _set(["links", 4, "beta_deg"], float("inf"))),
    ("links[5].theta_deg", _set(["links", 5, "theta_deg"], None)),
    ("tool", _set(["tool"], KeyError)),
    ("tool.a_mm", _set(["tool", "a_mm"], KeyError)),
    ("tool.phi_deg", _set(["tool", "phi_deg"], float("nan"))),
    ("base", _set(["base"], [0, 0, 0])),
    ("base.xyz_mm", _set(["base", "xyz_mm"], [1, 2])),
    ("base.rpy_deg[1]", _set(["base", "rpy_deg", 1], float("nan"))),
    ("joint_limits_deg", _set(["joint_limits_deg"], [[-1, 1]] * 5)),
    ("joint_limits_deg[2]", _set(["joint_limits_deg", 2], [10, -10])),
    ("joint_limits_deg[1]", _set(["joint_limits_deg", 1], [0])),
    ("joint_limits_deg[4][1]", _set(["joint_limits_deg", 4, 1], "x")),
    ("name", _set(["name"], 5)),
]


@pytest.mark.parametrize("where,mutate", BAD, ids=[f"{w}-{i}" for i, (w, _) in enumerate(BAD)])
def test_model_from_dict_names_the_bad_field(where, mutate):
    d = _valid()
    mutate(d)
    with pytest.raises(InputError) as exc:
        model_from_dict(d)
    assert exc.value.where == where
    assert str(exc.value).startswith(where)
    assert "\n" not in str(exc.value)


def test_model_from_dict_rejects_a_non_object():
    with pytest.raises(InputError) as exc:
        model_from_dict([1, 2])
    assert exc.value.where == ""


# --- joint checks ---------------------------------------------------------------------------


def test_check_joints():
    m = builtin_model("ha06")  # joint 2 limits: -90 .. 150 deg
    ok = np.radians([[0, 0, 0, 0, 0, 0], [170, 150, -150, 180, -135, 360]])
    assert check_joints(m, ok) is None
    check_joints(m, ok[1])  # one vector
    bad = ok.copy()
    bad[1, 1] = math.radians(150.01)
    with pytest.raises(InputError) as exc:
        check_joints(m, bad)
    assert exc.value.where == "joints[1][1]"
    assert "joint 2" in str(exc.value)
    bad = ok.copy()
    bad[0, 4] = np.nan
    with pytest.raises(InputError) as exc:
        check_joints(m, bad, where="sweeps[3].points")
    assert exc.value.where == "sweeps[3].points[0][4]"
    with pytest.raises(InputError) as exc:
        check_joints(m, np.zeros((2, 5)))
    assert exc.value.where == "joints"
