"""The Filter page in a real browser (Debian's headless Chromium through Playwright, against a real
``arcpose serve``; the fixtures of tests/test_dashboard.py): a UR10e calibrated on the service, a URScript
program pasted, the per-target table, the filtered text, refusals and a malformed program's file:line:column."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from test_dashboard import OPERATE, _api, _page, _shot, browser, server  # noqa: F401 - fixtures
from test_filter import URSCRIPT

import simdata
from metrology.robot import builtin_model, model_to_dict


@pytest.fixture(scope="module")
def ur_model(server):  # noqa: F811 - the fixture imported above
    rng = np.random.default_rng(4)
    true = simdata.perturbed(simdata.Robot.from_model_dict(model_to_dict(builtin_model("ur10e"))), rng, 0.5, 0.05)
    doc = simdata.sweeps_document(true, simdata.configurations(rng, 24, span_deg=70), rng, name="ur10e")
    r = httpx.post(f"{server}/v1/calibrations", json=doc, headers={"Authorization": f"Bearer {OPERATE}"}, timeout=120)
    assert r.status_code == 201, r.text
    assert "controller" in r.json()["model"]
    return r.json()["model_id"]


@pytest.fixture(scope="module")
def filter_page(browser, server):  # noqa: F811
    """One tab for the page's tests (a new tab costs seconds: the dashboard's scripts load anew)."""
    page = _page(browser, server, OPERATE)
    yield page
    page.context.close()


def _filter(page, server, model_id, program, name="cad.script"):  # noqa: F811
    page.goto(server + "/#/filter")
    page.wait_for_selector(f"#filter-model option[value='{model_id}']", state="attached")
    page.select_option("#filter-model", model_id)
    page.fill("#filter-filename", name)
    page.fill("#filter-program", program)
    page.click("#filter-go")


def test_filter_page(filter_page, server, ur_model):  # noqa: F811
    page = filter_page
    _filter(page, server, ur_model, URSCRIPT)
    page.wait_for_selector("#filter-output")
    assert "Targets taught on the robot are already right" in page.inner_text("#filter-warning")
    summary = page.inner_text("#filter-summary")
    assert "4 of 5 targets filtered" in summary and "1 joint targets kept" in summary
    rows = page.locator(".filter-table tbody tr")
    assert rows.count() == 5
    assert page.locator(".filter-table tbody tr.status-filtered").count() == 4
    out = page.inner_text("#filter-output")
    assert out != URSCRIPT and "# generated offline from CAD" in out and "Approach = p[0.600, -0.200" not in out
    _shot(page, "filter", full_page=True)
    # refused: nothing written, each target named with its line
    _filter(page, server, ur_model, URSCRIPT.replace("p[0.650, -0.100, 0.300", "p[1.650, -0.100, 1.300"))
    page.wait_for_selector("#filter-refused")
    assert "cad.script:8:" in page.inner_text("#filter-refused")
    assert page.locator("#filter-output").count() == 0
    # malformed: the service's file:line:column
    _filter(page, server, ur_model, "def p():\n  movel(p[0.1, 0.2])\nend\n")
    page.wait_for_selector("#filter-out .problem")
    assert "cad.script:2:10: expected 6 numbers" in page.inner_text("#filter-out .problem")
    # checked in the browser before sending
    _filter(page, server, ur_model, URSCRIPT, name="cad.txt")
    page.wait_for_selector("#filter-out .problem.client")
    assert "must end in" in page.inner_text("#filter-out .problem.client")
    assert not page.js_errors, page.js_errors


KRL_SRC = """DEF cad( )
PTP {A1 0, A2 -90, A3 90, A4 -90, A5 -90, A6 0}
PTP XP1
LIN XP2 C_DIS
END
"""
KRL_DAT = """DEFDAT cad
DECL E6POS XP1={X -746.882,Y -308.532,Z 568.293,A 80.0,B 0.0,C -180.0,S 5,T 26}
DECL E6POS XP2={X -616.742,Y -580.537,Z 355.895,A 79.5675,B 7.6443,C 173.5336,S 5,T 26}
ENDDAT
"""


def test_filter_page_krl_with_its_dat(filter_page, server, ur_model):  # noqa: F811
    """A KRL .src with its .dat chosen as a further file: the .dat comes back rewritten, offered for download."""
    page = filter_page
    page.goto(server + "/#/filter")
    page.wait_for_selector(f"#filter-model option[value='{ur_model}']", state="attached")
    page.select_option("#filter-model", ur_model)
    page.fill("#filter-filename", "cad.src")
    page.fill("#filter-program", KRL_SRC)
    page.set_input_files(
        "#filter-companions", files=[{"name": "cad.dat", "mimeType": "text/plain", "buffer": KRL_DAT.encode()}]
    )
    page.wait_for_function("document.querySelector('#filter-companion-names').textContent === 'cad.dat'")
    page.click("#filter-go")
    page.wait_for_selector(".filter-output-companion")
    assert "2 of 3 targets filtered" in page.inner_text("#filter-summary")
    dat = page.inner_text(".filter-output-companion")
    assert dat.startswith("DEFDAT cad") and "X -746.882," not in dat and "S 5,T 26}" in dat
    assert page.inner_text("#filter-output") == KRL_SRC
    assert not page.js_errors, page.js_errors


def test_filter_page_tracker_frame(filter_page, server, ur_model):  # noqa: F811
    """A user frame measured with the tracker: typed on the page, sent as ``tracker_frames``, and its value in the
    controller base (the answer's ``registered_frames``) shown; the targets filter as in the API's own answer."""
    from scipy.spatial.transform import Rotation
    from test_filter_registration import _in_s

    from metrology.filtering import registered_frame
    from metrology.robot import model_from_dict
    from service.programs.base import frame_from

    model = model_from_dict(_api(server, f"/v1/models/{ur_model}")["model"])
    six = [500.0, -300.0, 250.0, 3.0, -2.0, 20.0]
    frame_s = frame_from(six[:3], six[3:])
    q = np.array([[0.3, -1.2, 1.4, -1.6, -1.4, 0.4], [0.1, -1.0, 1.2, -1.9, -1.6, 0.2]])
    rows = "id,x_mm,y_mm,z_mm,qw,qx,qy,qz\n"
    for k, t in enumerate(np.linalg.inv(frame_s) @ _in_s(model, q)):  # reachable targets in the measured frame
        x, y, z, w = Rotation.from_matrix(t[:3, :3]).as_quat()
        rows += f"P{k},{t[0, 3]:.6f},{t[1, 3]:.6f},{t[2, 3]:.6f},{w:.9f},{x:.9f},{y:.9f},{z:.9f}\n"
    page = filter_page
    _filter(page, server, ur_model, rows, name="cad.csv")  # a frame that is not six numbers: not sent
    page.fill("#filter-tracker-frames", "500,-300,250,3,-2")
    page.click("#filter-go")
    page.wait_for_selector("#filter-out .problem.client")
    assert "tracker frames, line 1" in page.inner_text("#filter-out .problem.client")
    page.fill("#filter-tracker-frames", "# measured\n" + ",".join(str(v) for v in six))
    page.fill("#filter-start", "0,-60,70,-100,-80,20")
    page.click("#filter-go")
    page.wait_for_selector("#filter-output")
    cells = page.locator("#filter-registered tbody tr[data-frame=''] td.num").all_inner_texts()
    reg = registered_frame(model, frame_s)
    np.testing.assert_allclose([float(c) for c in cells[:3]], reg[:3, 3], atol=1e-4)
    body = {"filename": "cad.csv", "program": rows, "start_joints_deg": [0, -60, 70, -100, -80, 20]}
    r = httpx.post(
        f"{server}/v1/models/{ur_model}/filter",
        json={**body, "tracker_frames": {"": {"xyz_mm": six[:3], "rpy_deg": six[3:]}}},
        headers={"Authorization": f"Bearer {OPERATE}"},
        timeout=30,
    )
    assert r.status_code == 200 and r.json()["program"] is not None, r.text
    assert page.inner_text("#filter-output") == r.json()["program"]
    assert "2 of 2 targets filtered" in page.inner_text("#filter-summary")
    assert not page.js_errors, page.js_errors
