// Jobs: a list with state, robot, counts and duration, filtered by state, paginated.

import { api, STATES, TERMINAL } from "./api.js";
import { badge, clear, duration, h, jobDuration, problemBox, shortId, table, when } from "./ui.js";

const PAGE = 25;

export async function render(root, { query }) {
  const state = query.get("state") || "";
  const offset = Math.max(0, Number(query.get("offset")) || 0);
  const select = h("select#state-filter", { "aria-label": "state" },
    h("option", { value: "" }, "all states"),
    STATES.map((s) => h("option", { value: s, selected: s === state }, s)));
  select.addEventListener("change", () => {
    location.hash = select.value ? `#/jobs?state=${select.value}` : "#/jobs";
  });
  const list = h("div.jobs-list");
  const pager = h("div.pager");
  root.append(
    h("div.page-head", h("h1", "Jobs"), h("label.filter", "State ", select), h("a.btn.primary", { href: "#/new" }, "New job")),
    list, pager);

  const load = async () => {
    try {
      const q = new URLSearchParams({ limit: PAGE, offset });
      if (state) q.set("state", state);
      const page = await api(`/v1/jobs?${q}`);
      const rows = page.items.map((j) => h("tr", { "data-job": j.id, "data-state": j.state },
        h("td", h("a.mono", { href: `#/job/${j.id}` }, shortId(j.id))),
        h("td", badge(j.state)),
        h("td", j.robot),
        h("td.num", `${j.progress.configuration.index} / ${j.progress.configuration.total || "–"}`),
        h("td.num", duration(jobDuration(j))),
        h("td", when(j.created_at)),
        h("td", j.created_by),
        h("td", j.model_id ? h("span.mono", { title: j.model_id }, shortId(j.model_id)) : "–"),
        h("td.error-cell", j.error || "")));
      clear(list, page.items.length
        ? table(["job", "state", "robot", "=sweeps", "=duration", "created", "by", "model", "error"], rows, "jobs")
        : h("p.empty", state ? `No ${state} jobs.` : "No jobs yet."));
      clear(pager);
      if (page.total > PAGE) {
        const link = (off, label) => {
          const q2 = new URLSearchParams();
          if (state) q2.set("state", state);
          if (off) q2.set("offset", off);
          return h("a.btn", { href: `#/jobs${q2.toString() ? "?" + q2 : ""}` }, label);
        };
        pager.append(
          offset > 0 ? link(Math.max(0, offset - PAGE), "← newer") : null,
          h("span.meta", ` ${offset + 1}–${Math.min(offset + PAGE, page.total)} of ${page.total} `),
          offset + PAGE < page.total ? link(offset + PAGE, "older →") : null);
      } else {
        pager.append(h("span.meta", `${page.total} job${page.total === 1 ? "" : "s"}`));
      }
      return page.items.some((j) => !TERMINAL.has(j.state));
    } catch (exc) {
      clear(list, problemBox(exc, "Jobs"));
      return false;
    }
  };
  await load();
  const timer = setInterval(load, 3000);
  return () => clearInterval(timer);
}
