// New job: robot, planned or uploaded configurations, validation set, sweep. The plan is checked
// in the browser against the robot's joint limits (from /v1/robots/{name}) and for NaN before it
// is sent; the service checks it again, and its problem+json answer is shown as it comes.

import { api } from "./api.js";
import { clear, fileText, h, parseLenientJson, problemBox } from "./ui.js";

function uuid4() {
  const b = crypto.getRandomValues(new Uint8Array(16));
  b[6] = (b[6] & 0x0f) | 0x40;
  b[8] = (b[8] & 0x3f) | 0x80;
  const x = [...b].map((v) => v.toString(16).padStart(2, "0")).join("");
  return `${x.slice(0, 8)}-${x.slice(8, 12)}-${x.slice(12, 16)}-${x.slice(16, 20)}-${x.slice(20)}`;
}

/** One set's fieldset: none (validation only), planned or joints (file or pasted JSON). */
function setFields(name, { optional }) {
  const id = (s) => `${name}-${s}`;
  const radio = (value, label, checked) => h("label.radio", h("input", { type: "radio", name: id("kind"), value, checked }), ` ${label}`);
  const count = h("input", { id: id("count"), type: "number", min: 3, max: 2000, step: 1, value: 56 });
  const seed = h("input", { id: id("seed"), type: "number", step: 1, value: optional ? 1 : 0 });
  const index = h("select", { id: id("index") }, ["O1", "O3", "O4", "I", "spread"].map((v) => h("option", { value: v }, v)));
  const pool = h("input", { id: id("pool"), type: "number", min: 10, max: 20000, step: 1, value: 600 });
  const file = h("input", { id: id("file"), type: "file", accept: ".json,application/json" });
  const text = h("textarea", { id: id("joints"), rows: 5, spellcheck: "false",
    placeholder: '{"format": "arcpose.joints/1", "joints_deg": [[0, 10, 20, 0, 30, 0], ...]}\nor a plain list of rows' });
  file.addEventListener("change", async () => {
    const t = await fileText(file);
    if (t !== null) text.value = t;
  });
  const planned = h("div.sub.planned", h("label", "count ", count), h("label", "seed ", seed),
    h("label", { title: "observability index the planner maximises" }, "index ", index),
    h("label", { title: "random candidate configurations the planner chooses from" }, "candidates ", pool));
  const joints = h("div.sub.joints", h("label", "joints file ", file), h("label.block", "first point of each sweep, degrees", text));
  const el = h("fieldset", { id: `${name}-set` },
    h("legend", optional ? "Validation set" : "Calibration configurations"),
    h("div.radios", optional ? radio("none", "none", false) : null, radio("planned", "planned by the service", true), radio("joints", "joints file", false)),
    planned, joints);
  const kind = () => el.querySelector(`input[name=${id("kind")}]:checked`).value;
  const sync = () => {
    planned.hidden = kind() !== "planned";
    joints.hidden = kind() !== "joints";
  };
  el.addEventListener("change", sync);
  sync();
  return {
    el,
    /** [value for the request (or undefined), problems]. */
    read(where, robot, sweep) {
      const k = kind();
      if (k === "none") return [undefined, []];
      if (k === "planned") {
        const c = Number(count.value);
        if (!Number.isFinite(c) || count.value.trim() === "") return [undefined, [{ where: `${where}.planned.count`, msg: "is not a number" }]];
        return [{ planned: { count: c, seed: Number(seed.value) || 0, index: index.value, pool: Number(pool.value) || 600 } }, []];
      }
      return readJoints(text.value, where, robot, sweep);
    },
  };
}

/** Parse and check a joints document: rows of finite angles within the limits, whole sweeps included, and
 * room for the unidirectional approach (each joint pre_travel_deg short of its target: joints 1..n-1 from
 * below, the last joint from the side its sweep moves away from; docs/joints.md). */
export function readJoints(textValue, where, robot, sweep) {
  const problems = [];
  if (!textValue.trim()) return [undefined, [{ where: `${where}.joints_deg`, msg: "no joints given: choose a file or paste rows" }]];
  let doc;
  try {
    doc = parseLenientJson(textValue);
  } catch (exc) {
    return [undefined, [{ where: `${where}.joints_deg`, msg: `is not JSON (${exc.message})` }]];
  }
  const rows = Array.isArray(doc) ? doc : doc && doc.joints_deg;
  if (!Array.isArray(doc) && doc && doc.format && doc.format !== "arcpose.joints/1") {
    problems.push({ where, msg: `format is ${JSON.stringify(doc.format)}, expected "arcpose.joints/1"` });
  }
  if (!Array.isArray(rows) || !rows.length) return [undefined, [...problems, { where: `${where}.joints_deg`, msg: "needs a non-empty list of joint rows" }]];
  const n = robot.links.length;
  const limits = robot.joint_limits_deg;
  const offsets = Array.from({ length: sweep.points }, (_, k) => k * sweep.step_deg * sweep.direction);
  rows.forEach((row, i) => {
    const at = `${where} row ${i + 1}`;
    if (!Array.isArray(row) || row.length !== n) {
      problems.push({ where: at, msg: `needs ${n} joint angles, has ${Array.isArray(row) ? row.length : "none"}` });
      return;
    }
    row.forEach((v, j) => {
      if (typeof v !== "number" || !Number.isFinite(v)) {
        problems.push({ where: `${at}, joint ${j + 1}`, msg: `is not a finite number (${v === null ? "NaN or infinity" : JSON.stringify(v)})` });
        return;
      }
      const [lo, hi] = limits[j];
      const pre = Number.isFinite(sweep.pre_travel_deg) ? sweep.pre_travel_deg : 0;
      const sign = j < n - 1 ? 1 : sweep.direction;
      const from = v - sign * pre;
      if (pre > 0 && v >= lo && v <= hi && (from < lo || from > hi)) {
        problems.push({ where: `${at}, joint ${j + 1}`, msg: `${v}° leaves no room for its ${pre}° approach from ${sign > 0 ? "below" : "above"} (limits [${lo}, ${hi}]°)` });
        return;
      }
      if (j < n - 1 || !Number.isFinite(sweep.step_deg)) {
        if (v < lo || v > hi) problems.push({ where: `${at}, joint ${j + 1}`, msg: `${v}° is outside its limits [${lo}, ${hi}]°` });
        return;
      }
      const bad = offsets.findIndex((o) => v + o < lo || v + o > hi);
      if (bad === 0) problems.push({ where: `${at}, joint ${j + 1}`, msg: `${v}° is outside its limits [${lo}, ${hi}]°` });
      else if (bad > 0) {
        problems.push({ where: `${at}, joint ${j + 1}`, msg: `the sweep's point ${bad + 1} takes it to ${+(v + offsets[bad]).toFixed(3)}°, outside its limits [${lo}, ${hi}]°` });
      }
    });
  });
  return [rows, problems];
}

export async function render(root, { scopes }) {
  const canOperate = scopes.has("operate");
  const robotSelect = h("select#robot", { "aria-label": "robot" });
  const limitsInfo = h("p.meta.limits");
  const cal = setFields("configurations", { optional: false });
  const val = setFields("validation", { optional: true });
  const points = h("input#sweep-points", { type: "number", min: 3, max: 72, step: 1, value: 6 });
  const step = h("input#sweep-step", { type: "number", min: 0.5, max: 120, step: "any", value: 20 });
  const direction = h("select#sweep-direction", h("option", { value: "1" }, "+ (positive)"), h("option", { value: "-1" }, "− (negative)"));
  const preTravel = h("input#sweep-pre-travel", { type: "number", min: 0, max: 30, step: "any", value: 2, title: "each joint comes this far from its fixed side into every sweep (0: off)" });
  const settle = h("input#settle", { type: "number", min: 0, max: 60, step: "any", value: 0.2 });
  const speed = h("input#speed", { type: "number", min: 1, max: 360, step: "any", value: 30 });
  const ident = h("select#identification", h("option", { value: "points" }, "raw points"), h("option", { value: "poses" }, "fitted poses"));
  const messages = h("div#plan-messages", { "aria-live": "polite" });
  const submit = h("button.btn.primary#submit-job", { type: "submit", disabled: !canOperate }, "Start job");
  const check = h("button.btn#check-plan", { type: "button" }, "Check plan");
  const form = h("form.new-job", { novalidate: true },
    h("fieldset", h("legend", "Robot"), h("label", "model ", robotSelect), limitsInfo),
    cal.el,
    val.el,
    h("fieldset", h("legend", "Sweep (last joint)"),
      h("div.sub", h("label", "points ", points), h("label", "step deg ", step), h("label", "direction ", direction),
        h("label", "approach deg ", preTravel))),
    h("details.advanced", h("summary", "Timing and identification"),
      h("div.sub", h("label", "settle s ", settle), h("label", "speed deg/s ", speed), h("label", "identify from ", ident))),
    h("div.btn-row", check, submit,
      canOperate ? null : h("span.hint.readonly", "Starting a job needs a token with the operate scope.")),
    messages);
  root.append(h("h1", "New job"), form);

  let idempotencyKey = uuid4();
  const robots = {};
  let cellRobot = null;
  try {
    const list = await api("/v1/robots");
    for (const r of list.items) {
      robotSelect.append(h("option", { value: r.name, selected: r.cell }, r.cell ? `${r.name} (this cell)` : r.name));
      if (r.cell) cellRobot = r.name;
    }
  } catch (exc) {
    clear(messages, problemBox(exc, "Robots"));
    return null;
  }
  const robotDoc = async () => {
    const name = robotSelect.value;
    if (!robots[name]) robots[name] = await api(`/v1/robots/${encodeURIComponent(name)}`);
    return robots[name];
  };
  const showLimits = async () => {
    try {
      const r = await robotDoc();
      clear(limitsInfo, `joint limits (deg): ${r.joint_limits_deg.map((l, i) => `J${i + 1} [${l[0]}, ${l[1]}]`).join(" · ")}`,
        robotSelect.value !== cellRobot ? h("span.warn-text", ` — this cell's robot is ${cellRobot}; the service will refuse another`) : "");
    } catch (exc) {
      clear(limitsInfo, problemBox(exc, "Robot"));
    }
  };
  robotSelect.addEventListener("change", showLimits);
  await showLimits();
  form.addEventListener("input", () => {
    idempotencyKey = uuid4();
  });

  const build = async () => {
    const robot = await robotDoc();
    const sweep = { points: Number(points.value), step_deg: Number(step.value), direction: Number(direction.value), pre_travel_deg: Number(preTravel.value) };
    const problems = [];
    for (const [k, v] of Object.entries({ "sweep.points": points, "sweep.step_deg": step, "sweep.pre_travel_deg": preTravel, settle_s: settle, speed_deg_s: speed })) {
      if (v.value.trim() === "" || !Number.isFinite(Number(v.value))) problems.push({ where: k, msg: "is not a number" });
    }
    const [configurations, p1] = cal.read("configurations", robot, sweep);
    const [validation, p2] = val.read("validation", robot, sweep);
    problems.push(...p1, ...p2);
    const body = { robot: robotSelect.value, configurations, sweep, settle_s: Number(settle.value), speed_deg_s: Number(speed.value), identification: ident.value };
    if (configurations && configurations.length) body.configurations = { joints_deg: configurations };
    if (validation) body.validation = Array.isArray(validation) ? { joints_deg: validation } : validation;
    return { body, problems };
  };

  const showProblems = (problems) => {
    clear(messages, h("div.problem.client", { role: "alert" },
      h("strong.problem-title", `The plan has ${problems.length} problem${problems.length === 1 ? "" : "s"} (checked in the browser; nothing was sent)`),
      h("ul.problem-errors", problems.slice(0, 30).map((p) => h("li", h("code", p.where), " ", p.msg))),
      problems.length > 30 ? h("p", `… and ${problems.length - 30} more`) : null));
    messages.scrollIntoView({ block: "nearest" });
  };

  check.addEventListener("click", async () => {
    const { body, problems } = await build();
    if (problems.length) return showProblems(problems);
    const n = body.configurations.joints_deg ? body.configurations.joints_deg.length : body.configurations.planned.count;
    const m = body.validation ? (body.validation.joints_deg ? body.validation.joints_deg.length : body.validation.planned.count) : 0;
    clear(messages, h("div.ok-box", `Looks good: ${n} calibration${m ? ` + ${m} validation` : ""} sweeps of ${body.sweep.points} points, each approached over ${body.sweep.pre_travel_deg}° from a fixed side, within the joint limits of ${body.robot}.`));
  });

  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const { body, problems } = await build();
    if (problems.length) return showProblems(problems);
    submit.disabled = true;
    clear(messages, h("p.meta", "Submitting…"));
    try {
      const job = await api("/v1/jobs", { method: "POST", body, headers: { "Idempotency-Key": idempotencyKey } });
      idempotencyKey = uuid4();
      location.hash = `#/job/${job.id}`;
    } catch (exc) {
      clear(messages, problemBox(exc, "The service refused the job"));
      messages.scrollIntoView({ block: "nearest" });
    } finally {
      submit.disabled = !canOperate;
    }
  });
  return null;
}
