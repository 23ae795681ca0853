// A job followed live: its state and progress (from /v1/jobs/{id} and its event stream), the
// progress bar and the pause / resume / cancel buttons.

import { api, streamEvents, TERMINAL } from "./api.js";
import { badge, clear, duration, h, jobDuration, problemBox, progressBar } from "./ui.js";

export class JobWatch {
  /** handlers: onJob(job), onEvent(ev), onProgress(progress), onError(exc); replay: follow the
   * stream of a job that is over too (the service replays its events, then ends it). */
  constructor(jobId, handlers = {}) {
    this.id = jobId;
    this.handlers = handlers;
    this.job = null;
    this.state = null;
    this.done = 0;
    this.total = 0;
    this.sweep = null;
    this.point = null;
    this.pointsPerSweep = null;
    this.etaAt = null;
    this.stream = null;
    this.refreshTimer = null;
    this.lastRefresh = 0;
    this.closed = false;
  }

  /** Load the job; follow its events while it is not over. ``live=false``: no stream. */
  async start({ live = true } = {}) {
    await this.refresh();
    if (live && (!TERMINAL.has(this.state) || this.handlers.replay)) {
      this.stream = streamEvents(this.id, {
        onEvent: (ev) => this.handle(ev),
        onEnd: () => this.refresh(),
        onError: (exc) => this.handlers.onError?.(exc),
      });
    }
    return this.job;
  }

  async refresh() {
    if (this.closed) return;
    this.lastRefresh = Date.now();
    const job = await api(`/v1/jobs/${encodeURIComponent(this.id)}`);
    if (this.closed) return;
    this.job = job;
    this.state = job.state;
    this.total = job.progress.configuration.total || this.total;
    this.done = Math.max(this.done, job.progress.configuration.index);
    if (job.progress.point) this.pointsPerSweep = job.progress.point.total || this.pointsPerSweep;
    this.etaAt = job.progress.eta_s !== null && job.progress.eta_s !== undefined ? Date.now() + job.progress.eta_s * 1000 : null;
    this.handlers.onJob?.(job);
    this.emitProgress();
  }

  /** At most one refresh a second, the last one always made. */
  refreshSoon() {
    if (this.refreshTimer) return;
    const wait = Math.max(0, 1000 - (Date.now() - this.lastRefresh));
    this.refreshTimer = setTimeout(() => {
      this.refreshTimer = null;
      this.refresh().catch((exc) => this.handlers.onError?.(exc));
    }, wait);
  }

  handle(ev) {
    const d = ev.data || {};
    if (ev.event === "state") {
      this.state = d.state;
      if (d.total) this.total = d.total;
      if (d.done !== undefined) this.done = Math.max(this.done, d.done);
      this.refreshSoon();
    } else if (ev.event === "point") {
      this.sweep = d.sweep;
      this.point = d.point;
    } else if (ev.event === "checkpoint") {
      this.done = Math.max(this.done, d.done);
      this.total = d.total || this.total;
      this.point = null;
      this.refreshSoon();
    } else if (ev.event === "result") {
      this.refreshSoon();
    }
    this.handlers.onEvent?.(ev);
    this.emitProgress();
  }

  progress() {
    const total = this.total;
    const pps = this.pointsPerSweep || 6;
    const partial = this.point !== null && this.done < total ? Math.min(1, (this.point + 1) / pps) * 0.999 : 0;
    let fraction = total ? Math.min(1, (this.done + partial) / total) : 0;
    if (this.state === "succeeded") fraction = 1;
    const parts = [];
    if (total) parts.push(`${this.done} / ${total} sweeps`);
    if (!TERMINAL.has(this.state)) {
      if (this.done >= total && total && this.state === "running") parts.push("all measured, identifying the model…");
      else if (this.sweep && this.point !== null) parts.push(`${this.sweep} point ${this.point + 1} / ${pps}`);
      const eta = this.etaAt !== null ? (this.etaAt - Date.now()) / 1000 : null;
      if (eta !== null && this.done < total) parts.push(`ETA ${duration(Math.max(0, eta))}`);
      if (this.state === "queued") parts.push("waiting for the cell");
    } else if (this.job) {
      parts.push(`${this.state} after ${duration(jobDuration(this.job))}`);
    }
    return { fraction, label: parts.join(" · "), state: this.state };
  }

  emitProgress() {
    this.handlers.onProgress?.(this.progress());
  }

  close() {
    this.closed = true;
    clearTimeout(this.refreshTimer);
    this.stream?.close();
  }
}

const CAN = {
  pause: new Set(["running"]),
  resume: new Set(["paused", "interrupted"]),
  cancel: new Set(["queued", "running", "pausing", "paused"]),
};

/**
 * Pause / resume / cancel for a job: enabled only with the operate scope and in a state that
 * allows the action. update(state) after each change; onDone(job) after a successful action.
 */
export function jobControls(jobId, scopes, { onDone } = {}) {
  const canOperate = scopes.has("operate");
  const out = h("div.control-msg");
  const buttons = {};
  let state = null;
  let confirmTimer = null;
  const act = async (action) => {
    clear(out);
    try {
      const job = await api(`/v1/jobs/${encodeURIComponent(jobId)}/${action}`, { method: "POST" });
      onDone?.(job);
    } catch (exc) {
      out.append(problemBox(exc, `Could not ${action}`));
    }
  };
  for (const action of ["pause", "resume", "cancel"]) {
    const b = h(`button.btn.ctl-${action}`, { type: "button", "data-action": action }, action[0].toUpperCase() + action.slice(1));
    b.addEventListener("click", () => {
      if (action === "cancel" && !b.classList.contains("confirm")) {
        b.classList.add("confirm");
        b.textContent = "Confirm cancel";
        confirmTimer = setTimeout(() => {
          b.classList.remove("confirm");
          b.textContent = "Cancel";
        }, 5000);
        return;
      }
      clearTimeout(confirmTimer);
      b.classList.remove("confirm");
      b.textContent = action[0].toUpperCase() + action.slice(1);
      act(action);
    });
    buttons[action] = b;
  }
  const hint = canOperate ? null : h("p.hint.readonly", "Controls need a token with the operate scope; this one can only read.");
  const el = h("div.controls", h("div.btn-row", Object.values(buttons)), hint, out);
  const update = (s) => {
    state = s;
    for (const [action, b] of Object.entries(buttons)) {
      b.disabled = !canOperate || !CAN[action].has(state);
      b.title = !canOperate ? "needs a token with the operate scope" : CAN[action].has(state) ? "" : `not possible while the job is ${state}`;
    }
  };
  update(null);
  return { el, update };
}

/** A card with a job's state, live progress bar and controls; returns {el, close}. */
export function liveJobCard(jobId, scopes, { title = "Job", onJob } = {}) {
  const stateEl = h("span.state-slot");
  const bar = progressBar();
  const err = h("div.card-error");
  let watch = null;
  const controls = jobControls(jobId, scopes, { onDone: () => watch?.refresh() });
  const info = h("p.meta");
  const el = h("section.card.job-card", { "data-job": jobId },
    h("div.card-head", h("h2", title, " ", h("a.mono", { href: `#/job/${jobId}` }, jobId.slice(0, 8))), stateEl),
    info, bar.el, controls.el, err);
  let ticker = null;
  watch = new JobWatch(jobId, {
    onJob: (job) => {
      clear(stateEl, badge(job.state));
      controls.update(job.state);
      clear(info, `robot ${job.robot} · by ${job.created_by} · `, job.started_at ? `started ${new Date(job.started_at).toLocaleTimeString()}` : "not started");
      if (job.error) clear(err, h("p.error-text", job.error));
      onJob?.(job);
    },
    onProgress: (p) => {
      bar.update(p);
      if (watch && watch.state && watch.state !== stateEl.firstChild?.dataset?.state) {
        clear(stateEl, badge(watch.state));
        controls.update(watch.state);
      }
    },
    onError: (exc) => clear(err, problemBox(exc, "Live updates")),
  });
  watch.start().catch((exc) => clear(err, problemBox(exc, "Job")));
  ticker = setInterval(() => watch.emitProgress(), 1000);
  return {
    el,
    watch,
    close() {
      clearInterval(ticker);
      watch.close();
    },
  };
}
