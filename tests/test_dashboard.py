"""The dashboard in a real browser: Debian's headless Chromium (/usr/bin/chromium), driven by
Playwright, against a real ``arcpose serve`` subprocess on a free port with the simulated cell, a
temporary SQLite database and data folder, and two tokens (read + operate, and read only).

Without Chromium or Playwright the tests are skipped, except in CI (``CI`` set), where they fail.
Screenshots of every page are taken (written to docs/screenshots/ with ARCPOSE_SCREENSHOTS=1).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]
# Screenshots go to docs/screenshots/ when ARCPOSE_SCREENSHOTS=1 (to refresh the README's), else to a
# temporary folder, so a test run leaves the working tree clean.
SHOTS = (
    ROOT / "docs" / "screenshots"
    if os.environ.get("ARCPOSE_SCREENSHOTS")
    else Path(tempfile.mkdtemp(prefix="arcpose-shots-"))
)
EXAMPLES = ROOT / "service" / "examples"
CHROMIUM = os.environ.get("ARCPOSE_CHROMIUM", "/usr/bin/chromium")
OPERATE = "operate-token-for-the-dashboard-test"
READ = "read-only-token-for-the-dashboard-test"
# The probe flags of this machine's Chromium: no sandbox as root, no GPU, no calls home (the
# network is closed); WebGL through SwiftShader for the 3-D view. Playwright gives each launch a
# new empty profile (--user-data-dir) itself.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]
TIMEOUT_MS = 20_000


def _missing() -> str | None:
    if not Path(CHROMIUM).is_file():
        return f"{CHROMIUM} not found (apt-get install chromium chromium-driver; .ci/run does)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[test]')"
    return None


@pytest.fixture(scope="module")
def browser():
    reason = _missing()
    if reason is not None:
        if os.environ.get("CI"):
            pytest.fail(f"the dashboard tests need a browser in CI: {reason}")
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory, browser):
    """``arcpose serve`` with the sim at 40x real time, so a job takes a few seconds."""
    tmp = tmp_path_factory.mktemp("dashboard")
    port = _free_port()
    config = tmp / "cell.toml"
    config.write_text(
        f"""
cell = "cell-1"
robot_model = "ha06"
database_url = "sqlite:///{(tmp / "arcpose.sqlite").as_posix()}"
data_dir = "{(tmp / "data").as_posix()}"
host = "127.0.0.1"
port = {port}

[sim]
seed = 3
real_time_factor = 80.0

[[tokens]]
name = "ops"
token = "{OPERATE}"
scopes = ["read", "operate"]

[[tokens]]
name = "viewer"
token = "{READ}"
scopes = ["read"]
"""
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARCPOSE_")}
    log = open(tmp / "server.log", "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from service.console import main; sys.exit(main(sys.argv[1:]))",
            "serve",
            "--config",
            str(config),
            "--log-level",
            "warning",
        ],
        cwd=tmp,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its group: the API and the cell's worker
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(f"{url}/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                log.flush()
                pytest.fail(f"arcpose serve did not start:\n{(tmp / 'server.log').read_text()[-3000:]}")
            time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        log.close()


def _api(server: str, path: str, token: str = OPERATE):
    r = httpx.get(f"{server}{path}", headers={"Authorization": f"Bearer {token}"}, timeout=10)
    r.raise_for_status()
    return r.json()


def _page(browser, server, token, width=1280, height=800):
    """A new tab (its own session storage) with ``token`` entered in the token dialog."""
    ctx = browser.new_context(viewport={"width": width, "height": height}, accept_downloads=True)
    ctx.set_default_timeout(TIMEOUT_MS)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(server + "/")
    page.wait_for_selector("#token-dialog[open]")
    page.fill("#token-input", token)
    page.click("#token-dialog button[value=save]")
    page.wait_for_selector("#who[data-level=ok], #who[data-level=read]")
    page.js_errors = errors
    return page


def _shot(page, name: str, full_page: bool = False) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=full_page)


@pytest.fixture(scope="module")
def job(browser, server):
    """A job started from the New job page with the operate token, watched on the Cell page to
    100 %, with a pause and resume on the way; meanwhile a read-only tab sees the buttons disabled."""
    page = _page(browser, server, OPERATE)
    assert "read, operate" in page.inner_text("#who")
    page.goto(server + "/#/new")
    page.wait_for_selector("#robot option[value=ha06]", state="attached")
    page.fill("#configurations-count", "8")
    page.fill("#configurations-pool", "40")
    page.fill("#validation-count", "3")
    page.click("details.advanced summary")
    page.fill("#settle", "0")
    _shot(page, "new-job")
    page.click("#submit-job")
    page.wait_for_url("**/#/job/*")
    job_id = page.url.rsplit("/", 1)[1]

    page.goto(server + "/#/cell")
    card = page.locator(f".job-card[data-job='{job_id}']")
    card.wait_for()
    bar = card.locator(".bar")
    seen = set()
    pause = card.locator("button[data-action=pause]")
    deadline = time.monotonic() + 30
    while not pause.is_enabled():  # running, and this token may operate
        assert time.monotonic() < deadline, "the pause button never enabled"
        seen.add(int(bar.get_attribute("data-percent")))
        time.sleep(0.05)
    page.wait_for_function("() => +document.querySelector('.job-card .bar').dataset.percent > 0", timeout=TIMEOUT_MS)
    pause.click()
    card.locator(".badge[data-state=paused]").wait_for()
    seen.add(int(bar.get_attribute("data-percent")))
    _shot(page, "cell")

    # A read-only token sees the same paused job with every control disabled.
    viewer = _page(browser, server, READ)
    assert viewer.inner_text("#who").strip().endswith("read")
    viewer.goto(server + "/#/cell")
    vcard = viewer.locator(f".job-card[data-job='{job_id}']")
    vcard.locator(".badge[data-state=paused]").wait_for()
    for action in ("pause", "resume", "cancel"):
        assert vcard.locator(f"button[data-action={action}]").is_disabled(), action
    assert vcard.locator(".hint.readonly").is_visible()
    viewer.goto(server + f"/#/job/{job_id}")
    viewer.locator(".badge[data-state=paused]").first.wait_for()
    assert viewer.locator("button[data-action=resume]").is_disabled()
    viewer.goto(server + "/#/new")
    viewer.wait_for_selector("#submit-job")
    assert viewer.locator("#submit-job").is_disabled()
    viewer.context.close()

    # The operator's resume and cancel are enabled while paused; resume, then watch to 100 %.
    assert card.locator("button[data-action=cancel]").is_enabled()
    card.locator("button[data-action=resume]").click()
    while True:
        pct = int(bar.get_attribute("data-percent"))
        seen.add(pct)
        if pct == 100 and bar.get_attribute("data-state") == "succeeded":
            break
        assert time.monotonic() < deadline + 40, f"progress stuck at {pct} %"
        time.sleep(0.05)
    assert card.locator(".bar-text").inner_text() == "100 %"
    assert any(0 < p < 100 for p in seen), f"no progress seen between 0 and 100 %: {sorted(seen)}"
    assert not page.js_errors, page.js_errors
    page.context.close()
    return job_id


def test_cell_job_progress_reaches_100(job, server):
    got = _api(server, f"/v1/jobs/{job}")
    assert got["state"] == "succeeded"
    assert got["progress"]["configuration"] == {"index": 11, "total": 11}


def test_job_page_charts_have_data(browser, server, job):
    page = _page(browser, server, OPERATE)
    page.goto(server + f"/#/job/{job}")
    page.wait_for_selector("[data-figure='14'] .main-svg")
    # The live view holds every measured point: 11 sweeps x 6 points, in 3-D (WebGL canvas).
    view = page.locator("#points-view")
    page.wait_for_function("() => document.querySelector('#points-view').dataset.points === '66'")
    assert view.get_attribute("data-mode") == "3d"
    assert view.locator("canvas").count() >= 1
    page.evaluate("() => window.scrollTo(0, 0)")
    _shot(page, "job")
    # Figs. 6-14 each have plotted markers (SVG paths), and their data are finite numbers.
    for n in range(6, 15):
        fig = page.locator(f"[data-figure='{n}']")
        assert fig.locator("g.trace path.point").count() >= 3, f"Fig. {n} has no points"
        ys = page.evaluate(
            f"() => document.querySelector(\"[data-figure='{n}']\").data.flatMap(t => t.y).filter(v => v !== null)"
        )
        assert len(ys) >= 3 and all(isinstance(v, (int, float)) for v in ys), n
    # The per-pose errors reproduce the report's Table 4 (before and after, both sets).
    gap = float(page.get_attribute("[data-testid=figures-check]", "data-gap-mm"))
    assert gap < 1e-6, gap
    report = _api(server, f"/v1/jobs/{job}/result")["report"]
    table4 = page.inner_text("[data-testid=table4]")
    assert f"{report['statistics']['calibration']['after']['position_mm']['mean']:.4g}" in table4
    assert page.locator(".parameters tbody tr").count() == len(report["parameters"])
    assert page.locator(".poses tbody tr").count() == 11
    assert page.locator(".poses tbody tr[data-quality=ok]").count() >= 1
    # The joint-error report: a chart per joint; the last joint's shows the steps its sweeps measured.
    assert page.locator("[data-testid=joint-errors] [data-joint]").count() == len(report["joint_errors"]["joints"])
    last = page.locator("[data-testid=joint-errors] [data-joint='6']")
    last.locator(".main-svg").first.wait_for()
    steps = len(report["joint_errors"]["measured"]["q_deg"])
    assert (
        steps == 6 * report["statistics"]["calibration"]["after"]["n"]
        and int(last.get_attribute("data-points")) >= steps
    )
    # Downloads go through the API with the token.
    with page.expect_download() as dl:
        page.click("button.download[data-file='report.json']")
    assert json.loads(Path(dl.value.path()).read_text())["format"] == "arcpose.report/1"
    page.add_style_tag(content="header.top { position: static; }")  # not pasted over element shots
    page.locator(".figures-card").screenshot(path=str(SHOTS / "job-figures.png"))
    page.locator(".table4-card").screenshot(path=str(SHOTS / "job-table4.png"))
    # Tablet width: one column, nothing wider than the screen.
    page.set_viewport_size({"width": 800, "height": 1280})
    page.evaluate("() => window.scrollTo(0, 0)")
    page.wait_for_timeout(400)
    assert page.evaluate("() => document.documentElement.scrollWidth") <= 800
    _shot(page, "job-tablet")
    assert not page.js_errors, page.js_errors
    page.context.close()


def test_jobs_page_lists_and_filters(browser, server, job):
    page = _page(browser, server, READ)
    page.goto(server + "/#/jobs")
    row = page.locator(f"tr[data-job='{job}']")
    row.wait_for()
    assert row.get_attribute("data-state") == "succeeded"
    assert "11 / 11" in row.inner_text()
    _shot(page, "jobs")
    page.select_option("#state-filter", "failed")
    page.wait_for_url("**/#/jobs?state=failed")
    page.wait_for_selector(".jobs-list .empty")
    assert page.locator(f"tr[data-job='{job}']").count() == 0
    page.select_option("#state-filter", "succeeded")
    page.locator(f"tr[data-job='{job}']").wait_for()
    page.context.close()


def test_bad_plans_are_explained(browser, server, job):
    page = _page(browser, server, OPERATE)
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" and r.url.endswith("/v1/jobs") else None)
    page.goto(server + "/#/new")
    page.wait_for_selector("#robot option[value=ha06]", state="attached")
    before = _api(server, "/v1/jobs?limit=1")["total"]

    # Out-of-limit and NaN joints are caught in the browser, against the robot's limits.
    page.check("input[name=configurations-kind][value=joints]")
    page.fill(
        "#configurations-joints",
        '{"format": "arcpose.joints/1", "joints_deg": '
        "[[0, 10, 20, 0, 200, 0], [0, 10, 20, 0, 30, NaN], [0, 10, 20, 0, 30, 300], [-169, 10, 20, 0, 30, 0]]}",
    )
    page.check("input[name=validation-kind][value=none]")
    page.click("#submit-job")
    box = page.locator("#plan-messages .problem.client")
    box.wait_for()
    text = box.inner_text()
    assert "row 1, joint 5" in text and "200° is outside its limits [-135, 135]°" in text
    assert "row 2, joint 6" in text and "not a finite number" in text
    assert "row 3, joint 6" in text and "point 5 takes it to 380°" in text
    # no room for the 2 deg unidirectional approach from below, 1 deg above joint 1's limit
    assert "row 4, joint 1" in text and "-169° leaves no room for its 2° approach from below" in text
    assert not posts

    # What the browser does not check, the service answers: its problem+json is shown.
    page.check("input[name=configurations-kind][value=planned]")
    page.fill("#configurations-count", "2")
    page.click("#submit-job")
    box = page.locator("#plan-messages .problem:not(.client)")
    box.wait_for()
    assert "(422)" in box.locator(".problem-title").inner_text()
    assert "greater than or equal to 3" in box.inner_text()
    assert "configurations.planned.count" in box.inner_text()

    page.fill("#configurations-count", "8")
    page.select_option("#robot", "puma560")
    page.click("#submit-job")
    page.wait_for_function(
        "() => (document.querySelector('#plan-messages .problem') || {}).innerText?.includes('(409)')"
    )
    assert "this cell's robot is 'ha06', not 'puma560'" in page.inner_text("#plan-messages")
    _shot(page, "new-job-error")
    assert len(posts) == 2
    assert _api(server, "/v1/jobs?limit=1")["total"] == before
    assert not page.js_errors, page.js_errors
    page.context.close()


def test_offline_fit_and_calibration(browser, server):
    page = _page(browser, server, READ)
    page.goto(server + "/#/offline")
    page.set_input_files("#sweeps-file", str(EXAMPLES / "ha06_sweeps.json"))
    page.set_input_files("#validation-file", str(EXAMPLES / "ha06_validation.json"))
    page.click("#calibrate-btn")
    page.wait_for_selector("[data-figure='14'] .main-svg", timeout=40_000)
    assert "model stored as" in page.inner_text("#offline-messages")
    n_cal = len(json.loads((EXAMPLES / "ha06_sweeps.json").read_text())["sweeps"])
    assert page.locator("[data-figure='6'] g.trace").first.locator("path.point").count() == n_cal
    gap = float(page.get_attribute("[data-testid=figures-check]", "data-gap-mm"))
    assert gap < 1e-6, gap
    assert page.locator(".poses tbody tr").count() >= n_cal
    # The default joint-aware fit says what it found about the last joint.
    assert "Last joint: error map of" in page.inner_text("#fit-model")
    _shot(page, "offline")
    # A file that is not a sweeps document is refused in the browser.
    page.set_input_files("#sweeps-file", str(EXAMPLES / "ha06_joints.json"))
    page.click("#fit-btn")
    page.wait_for_selector("#offline-messages .problem")
    assert 'expected "arcpose.sweeps/1"' in page.inner_text("#offline-messages")
    assert not page.js_errors, page.js_errors
    page.context.close()


def test_cell_page_plots_the_drift_check_history(browser, server, job):
    """A drift check queued through the API against the job's model shows on the Cell page as a
    trend chart of the worst pose error against the threshold."""
    model_id = _api(server, f"/v1/jobs/{job}", READ)["model_id"]
    body = {
        "robot": "ha06",
        "kind": "check",
        "model_id": model_id,
        "settle_s": 0,
        "configurations": {"planned": {"count": 4}},
    }
    r = httpx.post(f"{server}/v1/jobs", json=body, headers={"Authorization": f"Bearer {OPERATE}"}, timeout=10)
    assert r.status_code == 202, r.text
    check_id = r.json()["id"]
    deadline = time.monotonic() + 60
    while _api(server, f"/v1/jobs/{check_id}", READ)["state"] not in ("succeeded", "failed"):
        assert time.monotonic() < deadline, "the check never finished"
        time.sleep(0.2)
    assert _api(server, f"/v1/jobs/{check_id}", READ)["state"] == "succeeded"
    page = _page(browser, server, READ)
    page.goto(server + "/#/cell")
    page.wait_for_selector(".checks .check-chart .main-svg", timeout=TIMEOUT_MS)
    assert page.locator(".checks .badge").first.inner_text().strip() in ("still-good", "recalibrate")
    assert int(page.get_attribute(".checks .check-chart", "data-points")) >= 2
    assert not page.js_errors, page.js_errors
    page.context.close()


def test_kin_js_applies_joint_error_maps(browser, server):
    """The dashboard's in-browser kinematics (kin.js) adds a model's joint-error maps as metrology does:
    its pose for a model with maps matches metrology.kinematics.forward, and differs from the chain alone."""
    import numpy as np

    from metrology.joint_errors import JointErrorMap, JointErrors
    from metrology.kinematics import forward
    from metrology.robot import builtin_model, model_to_dict

    maps = JointErrors(
        (
            JointErrorMap(2, (1, 3), np.radians([0.01, -0.004, 0.002, 0.006])),
            JointErrorMap(6, (2,), np.radians([0.03, -0.02])),
        )
    )
    model = builtin_model("ha06").with_joint_errors(maps)
    q = np.radians([[10.0, -20.0, 35.0, 50.0, -40.0, 120.0], [-60.0, 30.0, -10.0, 5.0, 70.0, -200.0]])
    page = _page(browser, server, READ)
    got = page.evaluate(
        """async ([model, qs]) => {
          const k = await import('./kin.js');
          return qs.map((q) => k.forward(k.modelVector(model), k.actualAngles(model, q)).p);
        }""",
        [model_to_dict(model), q.tolist()],
    )
    want = forward(model, q)[:, :3, 3]
    rigid = forward(model.geometry(), q)[:, :3, 3]
    assert np.abs(np.array(got) - want).max() < 1e-9
    assert np.abs(rigid - want).max() > 0.05  # the maps move {E} by tens of um: the test can tell
    page.context.close()


def test_iso9283_job_page_shows_the_result_table_and_plots(browser, server, job):
    body = {"kind": "iso9283", "frame": "alignment", "cycles": 2, "vap": {"enabled": False}, "settle_s": 0}
    r = httpx.post(f"{server}/v1/jobs", json=body, headers={"Authorization": f"Bearer {OPERATE}"}, timeout=30)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    deadline = time.monotonic() + 120
    while _api(server, f"/v1/jobs/{job_id}")["state"] not in ("succeeded", "failed", "cancelled"):
        assert time.monotonic() < deadline
        time.sleep(0.2)
    assert _api(server, f"/v1/jobs/{job_id}")["state"] == "succeeded"
    page = _page(browser, server, READ)
    page.goto(server + f"/#/job/{job_id}")
    page.wait_for_selector(".iso-card .iso-result tbody tr")
    rows = page.inner_text(".iso-card .iso-result")
    report = _api(server, f"/v1/jobs/{job_id}/iso9283")["report"]
    assert "AP_p" in rows and f"{report['poses']['P1']['AP_p_um']['value']:.1f}" in rows
    page.wait_for_function("() => document.querySelectorAll('.iso-figures img').length === 5")
    assert page.locator("button.download[data-file='iso9283.json']").count() == 1
    _shot(page, "job-iso9283", full_page=True)
    assert not page.js_errors, page.js_errors
    page.context.close()
