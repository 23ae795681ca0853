// Cell: the devices and their states, the robot model, and the current (or latest) job live.

import { api } from "./api.js";
import { liveJobCard } from "./live.js";
import { linesChart } from "./charts.js";
import { badge, clear, h, num, problemBox, table } from "./ui.js";

export async function render(root, { scopes }) {
  const devices = h("div.cards.devices");
  const jobSlot = h("div.job-slot");
  const model = h("section.card.model");
  const err = h("div");
  const checks = h("section.card.checks");
  root.append(h("h1", "Cell ", h("span.cell-name")), err, devices, jobSlot, checks, model);
  let checksShown = -1;

  // The drift-check history of this cell (GET /v1/checks): worst pose error against the threshold.
  const showChecks = async () => {
    const page = await api("/v1/checks?limit=100");
    if (page.items.length === checksShown) return;
    checksShown = page.items.length;
    const items = page.items.slice().reverse();
    if (!items.length) {
      clear(checks, h("h2", "Drift checks"), h("p", "No drift check yet. Queue one as a job of kind \"check\" with a stored model_id, or run arcpose check."));
      return;
    }
    const last = items[items.length - 1];
    const chart = h("div.check-chart");
    clear(checks, h("div.card-head", h("h2", "Drift checks"), badge(last.verdict)),
      h("p", `${items.length} checks; the latest worst pose error ${num(last.max_error_mm * 1000, 1)} um against ${num(last.threshold_mm * 1000, 0)} um`),
      chart);
    linesChart(chart, {
      title: "worst pose error per drift check",
      ids: items.map((c) => (c.checked_at || c.job_id).slice(0, 16)),
      series: [
        { name: "worst error", y: items.map((c) => c.max_error_mm), color: "#1f77b4" },
        { name: "threshold", y: items.map((c) => c.threshold_mm), color: "#d62728" },
      ],
      yTitle: "mm",
      zeroLine: false,
    });
  };
  let card = null;
  let shownJob = null;
  let modelShown = false;

  const showJob = (jobId, label) => {
    if (jobId === shownJob && card) return;
    card?.close();
    shownJob = jobId;
    if (!jobId) {
      card = null;
      clear(jobSlot, h("section.card.job-card.empty", h("h2", "No job yet"),
        h("p", "Nothing has run on this cell. ", h("a", { href: "#/new" }, "Start a measuring job"), ".")));
      return;
    }
    card = liveJobCard(jobId, scopes, { title: label });
    clear(jobSlot, card.el);
  };

  const poll = async () => {
    try {
      const cell = await api("/v1/cell");
      clear(err);
      root.querySelector(".cell-name").textContent = cell.name;
      clear(devices,
        deviceCard("Robot", cell.robot, `model ${cell.model.name}, ${cell.model.links.length} joints`),
        deviceCard("Tracker", cell.tracker, cell.tracker_at_mm ? `at ${cell.tracker_at_mm.map((v) => num(v, 0)).join(", ")} mm (robot base frame)` : "position not configured"));
      if (!modelShown) {
        modelShown = true;
        clear(model, h("h2", `Robot model ${cell.model.name}`), limitsTable(cell.model));
      }
      await showChecks();
      if (cell.current_job) {
        showJob(cell.current_job, "Current job");
      } else if (!card || !shownJob) {
        const latest = await api("/v1/jobs?limit=1");
        showJob(latest.items[0]?.id || null, "Latest job");
      } else if (card && shownJob && card.watch.state && ["succeeded", "failed", "cancelled", "interrupted"].includes(card.watch.state)) {
        // The job shown is over; a newer one (queued elsewhere) takes its place.
        const latest = await api("/v1/jobs?limit=1");
        if (latest.items[0] && latest.items[0].id !== shownJob) showJob(latest.items[0].id, "Latest job");
      }
    } catch (exc) {
      clear(err, problemBox(exc, "Cell"));
    }
  };
  await poll();
  const timer = setInterval(poll, 2000);
  return () => {
    clearInterval(timer);
    card?.close();
  };
}

function deviceCard(name, dev, detail) {
  return h("section.card.device", { "data-device": name.toLowerCase() },
    h("div.card-head", h("h2", name), badge(dev.state)),
    h("p.meta", `driver ${dev.driver}`),
    h("p.meta", detail));
}

function limitsTable(model) {
  const rows = model.links.map((l, i) => h("tr",
    h("td", `J${i + 1}`),
    h("td.num", num(l.alpha_deg, 2)), h("td.num", num(l.a_mm, 2)), h("td.num", num(l.d_mm, 2)), h("td.num", num(l.theta_deg, 2)),
    h("td.num", num(model.joint_limits_deg[i][0], 1)), h("td.num", num(model.joint_limits_deg[i][1], 1))));
  return table(["joint", "=α deg", "=a mm", "=d mm", "=θ deg", "=min deg", "=max deg"], rows, "compact");
}
