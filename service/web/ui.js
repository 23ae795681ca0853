// Small DOM helpers shared by the pages. Everything from the service goes in as text, never HTML.

/** h("div.card#id", {attrs}, ...children): an element; strings become text nodes. */
export function h(spec, attrs = {}, ...children) {
  if (attrs === null || typeof attrs !== "object" || attrs instanceof Node || Array.isArray(attrs)) {
    children.unshift(attrs);
    attrs = {};
  }
  const [, tag, rest] = spec.match(/^([a-z0-9]+)(.*)$/i) || [null, "div", spec];
  const el = document.createElement(tag);
  for (const part of rest.match(/[.#][^.#]+/g) || []) {
    if (part[0] === ".") el.classList.add(part.slice(1));
    else el.id = part.slice(1);
  }
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(el.dataset, v);
    else if (k === "text") el.textContent = v;
    else el.setAttribute(k, v === true ? "" : String(v));
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const c of children.flat(Infinity)) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
}

export function clear(el, ...children) {
  el.replaceChildren();
  append(el, children);
  return el;
}

export const num = (v, digits = 3) => (v === null || v === undefined || !Number.isFinite(v) ? "–" : v.toFixed(digits));

/** A number in a compact form that keeps small errors readable (0.00123, 12.3, 2400). */
export function sig(v, digits = 4) {
  if (v === null || v === undefined || !Number.isFinite(v)) return "–";
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a >= 1e5 || a < 1e-4) return v.toExponential(digits - 1);
  return Number(v.toPrecision(digits)).toString();
}

export function duration(seconds) {
  if (seconds === null || seconds === undefined || !Number.isFinite(seconds)) return "–";
  const s = Math.max(0, Math.round(seconds));
  const hh = Math.floor(s / 3600), mm = Math.floor((s % 3600) / 60), ss = s % 60;
  return hh ? `${hh}:${String(mm).padStart(2, "0")}:${String(ss).padStart(2, "0")}` : `${mm}:${String(ss).padStart(2, "0")}`;
}

export function jobDuration(job) {
  if (!job.started_at) return null;
  const end = job.finished_at ? Date.parse(job.finished_at) : Date.now();
  return (end - Date.parse(job.started_at)) / 1000;
}

export function when(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  return d.toLocaleString(undefined, { year: "numeric", month: "2-digit", day: "2-digit", hour: "2-digit", minute: "2-digit", second: "2-digit" });
}

export const shortId = (id) => (id ? id.slice(0, 8) : "–");

export function badge(state) {
  return h(`span.badge.state-${String(state).replace(/[^a-z_]/gi, "")}`, { "data-state": state }, String(state).replace(/_/g, " "));
}

/** A readable box for an ApiError (problem+json) or any other error. */
export function problemBox(err, context) {
  const p = err && err.problem ? err.problem : { title: "Error", detail: String(err && err.message ? err.message : err) };
  const status = err && err.status ? ` (${err.status})` : "";
  const box = h("div.problem", { role: "alert" },
    h("strong.problem-title", `${context ? context + ": " : ""}${p.title || "Error"}${status}`),
    p.detail ? h("p.problem-detail", p.detail) : null,
    p.where ? h("p.problem-where", "Where: ", h("code", p.where)) : null,
  );
  if (Array.isArray(p.errors) && p.errors.length) {
    box.append(h("ul.problem-errors", p.errors.map((e) =>
      h("li", h("code", Array.isArray(e.loc) ? e.loc.join(".") : String(e.loc || "")), " ", e.msg || JSON.stringify(e)))));
  }
  if (err && err.status === 401) box.append(h("p.hint", "Enter a token with the Token button (top right)."));
  if (err && err.status === 403) box.append(h("p.hint", "This token lacks the scope this needs; enter another with the Token button."));
  return box;
}

/** headers: strings; "=label" is a numeric (right-aligned) column. */
export function table(headers, rows, cls = "") {
  return h(`div.table-wrap${cls ? "." + cls : ""}`, h("table",
    h("thead", h("tr", headers.map((c) => (String(c).startsWith("=") ? h("th.num", c.slice(1)) : h("th", c))))),
    h("tbody", rows)));
}

/** A progress bar; update({fraction, label}). */
export function progressBar() {
  const fill = h("div.bar-fill");
  const text = h("span.bar-text", "0 %");
  const bar = h("div.bar", { role: "progressbar", "aria-valuemin": 0, "aria-valuemax": 100, "aria-valuenow": 0, "data-percent": 0 }, fill, text);
  const label = h("div.bar-label", "");
  const el = h("div.progress", bar, label);
  return {
    el,
    update({ fraction, label: lab, state }) {
      const pct = Math.max(0, Math.min(100, Math.floor((fraction || 0) * 100 + 1e-9)));
      fill.style.width = `${pct}%`;
      text.textContent = `${pct} %`;
      bar.setAttribute("aria-valuenow", pct);
      bar.dataset.percent = pct;
      if (state) bar.dataset.state = state;
      if (lab !== undefined) label.textContent = lab;
    },
  };
}

export function fileText(input) {
  const f = input.files && input.files[0];
  if (!f) return Promise.resolve(null);
  return f.text();
}

/** JSON that may carry NaN or Infinity (as Python writes them): those become null, flagged later. */
export function parseLenientJson(text) {
  const cleaned = text.replace(/(^|[\[,:\s])(-?Infinity|NaN)(?=[\s,\]}]|$)/g, "$1null");
  return JSON.parse(cleaned);
}
