// The /v1 API from the browser: the bearer token (session storage), problem+json errors,
// scope probing, and Server-Sent Events over fetch (EventSource cannot send a bearer token).

const TOKEN_KEY = "arcpose.token";
export const TERMINAL = new Set(["succeeded", "failed", "cancelled", "interrupted"]);
export const STATES = ["queued", "running", "pausing", "paused", "cancelling", "cancelled", "failed", "succeeded", "interrupted"];

export function getToken() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

export function setToken(token) {
  if (token) sessionStorage.setItem(TOKEN_KEY, token.trim());
  else sessionStorage.removeItem(TOKEN_KEY);
  scopesCache = null;
}

function authHeaders() {
  const t = getToken();
  return t ? { Authorization: `Bearer ${t}` } : {};
}

/** An RFC 9457 problem (or any non-2xx answer) from the API. */
export class ApiError extends Error {
  constructor(status, problem, path) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
    this.path = path;
  }
}

/** Call the API; JSON in and out. Throws ApiError with the problem+json body on failure. */
export async function api(path, { method = "GET", body, headers = {}, raw = false, signal } = {}) {
  const init = { method, headers: { Accept: "application/json, application/problem+json", ...authHeaders(), ...headers }, signal };
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = typeof body === "string" ? body : JSON.stringify(body);
  }
  let resp;
  try {
    resp = await fetch(path, init);
  } catch (exc) {
    if (exc.name === "AbortError") throw exc;
    throw new ApiError(0, { title: "No answer from the service", detail: String(exc.message || exc) }, path);
  }
  if (!resp.ok) {
    let problem;
    const text = await resp.text();
    try {
      problem = JSON.parse(text);
    } catch {
      problem = { title: resp.statusText || "Error", detail: text.slice(0, 500) };
    }
    if (typeof problem !== "object" || problem === null) problem = { detail: String(problem) };
    problem.status = problem.status || resp.status;
    throw new ApiError(resp.status, problem, path);
  }
  if (raw) return resp;
  if (resp.status === 204) return null;
  return resp.json();
}

/** A file of the API (e.g. a report file) saved through the browser, with the token. */
export async function download(path, filename) {
  const resp = await api(path, { raw: true });
  const blob = await resp.blob();
  const url = URL.createObjectURL(blob);
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

/** Save a JSON value as a file. */
export function saveJson(value, filename) {
  const url = URL.createObjectURL(new Blob([JSON.stringify(value, null, 1)], { type: "application/json" }));
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

// -- scopes -------------------------------------------------------------------------------
// The API has no "who am I" route, so the dashboard asks harmless questions whose answers
// differ by scope; the service checks the token before it looks at the job:
//   read:    GET  /v1/cell                      200 with read, 403 without, 401 bad token
//   operate: POST /v1/jobs/<nil uuid>/pause     404 (no such job) with operate, 403 without
//   admin:   GET  /v1/audit?limit=1             200 with admin, 403 without
// Nothing is changed by any of them. With no tokens configured (loopback sim) all are open.
const PROBE_JOB = "00000000-0000-0000-0000-000000000000";
let scopesCache = null;

export function probeScopes(force = false) {
  if (!scopesCache || force) scopesCache = doProbe();
  return scopesCache;
}

async function status(path, method = "GET") {
  try {
    await api(path, { method });
    return 200;
  } catch (exc) {
    if (exc instanceof ApiError) return exc.status;
    throw exc;
  }
}

async function doProbe() {
  const token = getToken();
  const read = await status("/v1/cell");
  if (read === 401) return { token: !!token, valid: !token ? null : false, open: false, scopes: new Set(), error: read };
  if (read !== 200 && read !== 403) return { token: !!token, valid: null, open: false, scopes: new Set(), error: read };
  const [operate, admin] = await Promise.all([status(`/v1/jobs/${PROBE_JOB}/pause`, "POST"), status("/v1/audit?limit=1")]);
  const scopes = new Set();
  if (read === 200) scopes.add("read");
  if (operate === 404 || operate === 409) scopes.add("operate");
  if (admin === 200) scopes.add("admin");
  return { token: !!token, valid: true, open: !token && read === 200, scopes };
}

// -- Server-Sent Events over fetch ----------------------------------------------------------

/**
 * Follow /v1/jobs/{id}/events. ``onEvent({id, event, data})`` for each event. Reconnects with
 * Last-Event-ID after a dropped connection until the job is over or ``close()`` is called.
 */
export function streamEvents(jobId, { onEvent, onEnd, onError, after = 0 } = {}) {
  let last = after;
  let closed = false;
  let over = false;
  let controller = null;
  let retry = 500;

  async function connect() {
    controller = new AbortController();
    const headers = { Accept: "text/event-stream", ...authHeaders() };
    if (last) headers["Last-Event-ID"] = String(last);
    try {
      const resp = await fetch(`/v1/jobs/${encodeURIComponent(jobId)}/events`, { headers, signal: controller.signal });
      if (!resp.ok) {
        let problem;
        try {
          problem = await resp.json();
        } catch {
          problem = { title: resp.statusText };
        }
        throw new ApiError(resp.status, problem, "events");
      }
      retry = 500;
      const reader = resp.body.pipeThrough(new TextDecoderStream()).getReader();
      let buf = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buf += value.replace(/\r\n?/g, "\n");
        let cut;
        while ((cut = buf.indexOf("\n\n")) >= 0) {
          const block = buf.slice(0, cut);
          buf = buf.slice(cut + 2);
          const ev = parseBlock(block);
          if (!ev) continue;
          if (ev.id) last = Number(ev.id);
          if (ev.event === "state" && ev.data && TERMINAL.has(ev.data.state)) over = true;
          if (ev.event === "result") over = true;
          onEvent?.(ev);
        }
      }
      // The service ends the stream when the job is over.
      over = true;
    } catch (exc) {
      if (closed || exc.name === "AbortError") return;
      if (exc instanceof ApiError && exc.status >= 400 && exc.status < 500) {
        onError?.(exc);
        return;
      }
      onError?.(exc);
    }
    if (closed) return;
    if (over) {
      onEnd?.();
      return;
    }
    setTimeout(connect, retry);
    retry = Math.min(retry * 2, 8000);
  }

  connect();
  return {
    close() {
      closed = true;
      controller?.abort();
    },
    get lastId() {
      return last;
    },
  };
}

function parseBlock(block) {
  const ev = { id: null, event: "message", data: "" };
  const data = [];
  for (const line of block.split("\n")) {
    if (!line || line.startsWith(":")) continue;
    const i = line.indexOf(":");
    const field = i < 0 ? line : line.slice(0, i);
    const value = i < 0 ? "" : line.slice(i + 1).replace(/^ /, "");
    if (field === "id") ev.id = value;
    else if (field === "event") ev.event = value;
    else if (field === "data") data.push(value);
  }
  if (!data.length) return null;
  try {
    ev.data = JSON.parse(data.join("\n"));
  } catch {
    ev.data = data.join("\n");
  }
  return ev;
}
