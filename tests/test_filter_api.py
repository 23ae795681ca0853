"""``POST /v1/models/{id}/filter``: the filter use case over the API (a real store, the exports' model records)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from program_sim import calibrated, nominal
from test_filter import URSCRIPT
from test_filter_krl import CONFIG, DAT, SRC

import simdata
from metrology.robot import builtin_model, model_from_dict, model_to_dict


@pytest.fixture
def filter_api(tmp_path):
    from fastapi import FastAPI
    from fastapi.testclient import TestClient

    from service.api import problems
    from service.api.deps import Context
    from service.api.routes import program_filter
    from service.settings import Settings
    from service.store import Store

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'db.sqlite'}", data_dir=tmp_path)
    store = Store(settings.database_url)
    nom = builtin_model("ur10e")
    true = simdata.perturbed(simdata.Robot.from_model_dict(model_to_dict(nom)), np.random.default_rng(3), 0.5, 0.05)
    cal = replace(model_from_dict(true.model_dict("ur10e")), joint_limits=nom.joint_limits, controller=nom.controller)
    ids = {
        "cal": store.add_model(model_to_dict(cal), "calibration", None),
        "bare": store.add_model(model_to_dict(builtin_model("ha06")), "upload", None),
        "nominal": store.add_model(model_to_dict(nom), "upload", None),
        "ha06": store.add_model(model_to_dict(calibrated()[0]), "calibration", None),
    }
    app = FastAPI()
    problems.install(app)
    app.include_router(program_filter.router)
    app.state.ctx = Context(settings, store, None, None, None)
    with TestClient(app) as client:
        yield client, ids
    store.close()


def test_filter_route(filter_api):
    client, ids = filter_api
    r = client.post(f"/v1/models/{ids['cal']}/filter", json={"filename": "p.script", "program": URSCRIPT})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["program"] != URSCRIPT and body["report"]["summary"]["filtered"] == 4
    assert "taught" in body["report"]["warning"]
    # the nominal model gives the program back byte for byte
    r = client.post(f"/v1/models/{ids['nominal']}/filter", json={"filename": "p.script", "program": URSCRIPT})
    assert r.json()["program"] == URSCRIPT
    # refusals: 200, no program, each listed
    bad = URSCRIPT.replace("p[0.650, -0.100, 0.300", "p[1.650, -0.100, 1.300")
    r = client.post(f"/v1/models/{ids['cal']}/filter", json={"filename": "p.script", "program": bad})
    assert r.status_code == 200 and r.json()["program"] is None
    assert r.json()["report"]["refused"][0].startswith("p.script:8:")
    r = client.post(
        f"/v1/models/{ids['cal']}/filter", json={"filename": "p.script", "program": bad, "skip_unreachable": True}
    )
    assert "p[1.650, -0.100, 1.300" in r.json()["program"]


@pytest.mark.parametrize(
    ("model", "body", "fragment"),
    [
        ("cal", {"filename": "p.script", "program": "def p():\n  movel(p[1, 2])\nend\n"}, "p.script:2:"),
        ("cal", {"filename": "p.txt", "program": "neither a robot program nor a target list"}, "filename must end"),
        ("bare", {"filename": "p.script", "program": URSCRIPT}, "controller"),
        ("cal", {"filename": "p.script", "program": URSCRIPT, "to": "poses"}, ""),
        ("cal", {"filename": "p.script", "program": URSCRIPT, "start_joints_deg": [1, 2]}, "start_joints_deg"),
    ],
)
def test_filter_route_rejects_bad_input(filter_api, model, body, fragment):
    client, ids = filter_api
    r = client.post(f"/v1/models/{ids[model]}/filter", json=body)
    assert r.status_code == 422, r.text
    assert fragment in r.text


def test_filter_route_unknown_model(filter_api):
    client, _ = filter_api
    assert client.post("/v1/models/nope/filter", json={"filename": "p.script", "program": URSCRIPT}).status_code == 404


def test_a_program_is_known_by_its_text_when_its_extension_names_no_language(filter_api):
    client, ids = filter_api
    r = client.post(f"/v1/models/{ids['cal']}/filter", json={"filename": "cad.txt", "program": URSCRIPT})
    assert r.status_code == 200 and r.json()["report"]["summary"]["language"] == "urscript"


def test_krl_program_with_its_companions(filter_api):
    """A KRL .src with its .dat and $config.dat: both files come back, the .dat's targets rewritten."""
    client, ids = filter_api
    body = {
        "filename": "weld.src",
        "program": SRC,
        "companions": {"weld.dat": DAT, "$config.dat": CONFIG},
        "controller_model": model_to_dict(nominal()),
        "skip_computed": True,
    }
    r = client.post(f"/v1/models/{ids['ha06']}/filter", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["report"]["summary"]["filtered"] == 5 and set(out["files"]) == {"weld.src", "weld.dat", "$config.dat"}
    assert out["files"]["weld.dat"] != DAT and out["files"]["$config.dat"] == CONFIG
    assert out["program"] == out["files"]["weld.src"] != SRC


def test_a_tracker_frame_is_the_frame_registered_through_the_model(filter_api):
    """``tracker_frames``: a frame measured in {S} filters as ``frames`` with its value in the controller base
    (the calibrated model's), and that value comes back in ``registered_frames``."""
    from scipy.spatial.transform import Rotation
    from test_filter_registration import _in_s

    from metrology.filtering import registered_frame
    from metrology.frames import matrix_rpy
    from service.programs.base import frame_from
    from service.store import Store

    client, ids = filter_api
    store = Store(client.app.state.ctx.settings.database_url, migrate=False)
    model = model_from_dict(store.get_model(ids["cal"])["model"])
    store.close()
    six = {"xyz_mm": [500.0, -300.0, 250.0], "rpy_deg": [3.0, -2.0, 20.0]}
    frame_s = frame_from(six["xyz_mm"], six["rpy_deg"])
    q = np.array([[0.3, -1.2, 1.4, -1.6, -1.4, 0.4], [0.1, -1.0, 1.2, -1.9, -1.6, 0.2]])
    local = np.linalg.inv(frame_s) @ _in_s(model, q)  # reachable targets, in the measured frame
    rows = "id,x_mm,y_mm,z_mm,qw,qx,qy,qz\n"
    for k, t in enumerate(local):
        x, y, z, w = Rotation.from_matrix(t[:3, :3]).as_quat()
        rows += f"P{k},{t[0, 3]:.6f},{t[1, 3]:.6f},{t[2, 3]:.6f},{w:.9f},{x:.9f},{y:.9f},{z:.9f}\n"
    body = {"filename": "t.csv", "program": rows, "start_joints_deg": [0, -60, 70, -100, -80, 20]}
    r = client.post(f"/v1/models/{ids['cal']}/filter", json={**body, "tracker_frames": {"": six}})
    assert r.status_code == 200, r.text
    got = r.json()
    reg = registered_frame(model, frame_s)
    np.testing.assert_allclose(got["registered_frames"][""]["xyz_mm"], reg[:3, 3], atol=1e-9)
    by_hand = {"xyz_mm": reg[:3, 3].tolist(), "rpy_deg": np.degrees(matrix_rpy(reg[:3, :3])).tolist()}
    r2 = client.post(f"/v1/models/{ids['cal']}/filter", json={**body, "frames": {"": by_hand}})
    assert got["program"] is not None, got["report"]["refused"]
    assert r2.status_code == 200 and r2.json()["program"] == got["program"]
    assert (
        got["program"]
        != client.post(f"/v1/models/{ids['cal']}/filter", json={**body, "frames": {"": six}}).json()["program"]
    )
    r3 = client.post(f"/v1/models/{ids['cal']}/filter", json={**body, "frames": {"": six}, "tracker_frames": {"": six}})
    assert r3.status_code == 422 and "tracker_frames" in r3.text
