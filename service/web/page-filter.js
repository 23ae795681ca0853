// Filter: an offline program's targets rewritten for a stored calibrated model (POST /v1/models/{id}/filter).
// Not for taught programs: their joints were recorded on the robot, which already returns to them.

import { api } from "./api.js";
import { clear, fileText, h, problemBox, sig, table } from "./ui.js";

const LANGS = [[".script", "URScript"], [".mod", "ABB RAPID"], [".modx", "ABB RAPID"], [".prg", "ABB RAPID"],
  [".src", "KUKA KRL (with its .dat)"], [".json", "arcpose.targets/1"], [".csv", "CSV target list"]];

function download(text, filename) {
  const a = h("a", { href: URL.createObjectURL(new Blob([text], { type: "text/plain" })), download: filename });
  document.body.append(a);
  a.click();
  a.remove();
}

/** The tracker frames field: one frame a line, NAME=x,y,z,roll,pitch,yaw (mm, deg, in the tracker's frame {S}),
 * as `arcpose filter --tracker-frame`; a line without a name is the frame of a CSV or JSON target list. */
function parseFrames(text, problems) {
  const frames = {};
  text.split("\n").forEach((raw, i) => {
    const line = raw.trim();
    if (!line || line.startsWith("#")) return;
    const at = line.lastIndexOf("=");
    const name = at < 0 ? "" : line.slice(0, at).trim();
    const vals = (at < 0 ? line : line.slice(at + 1)).split(",").map((v) => (v.trim() === "" ? NaN : Number(v)));
    if (vals.length !== 6 || vals.some((v) => !Number.isFinite(v))) {
      problems.push(`tracker frames, line ${i + 1}: expected NAME=x,y,z,roll,pitch,yaw (six numbers, mm and deg), got "${line}"`);
    } else if (name in frames) {
      problems.push(`tracker frames, line ${i + 1}: frame "${name}" is given twice`);
    } else {
      frames[name] = { xyz_mm: vals.slice(0, 3), rpy_deg: vals.slice(3) };
    }
  });
  return frames;
}

function registeredView(registered) {
  const names = Object.keys(registered || {});
  if (!names.length) return null;
  return h("div#filter-registered",
    h("h3", "Tracker frames in the controller base"),
    h("p.hint", "Each frame measured in {S}, brought into the controller base through the calibrated model. ",
      "The controller's definition of the frame (pose_trans frame, wobjdata, BASE_DATA) must hold these values."),
    table(["frame", "=x mm", "=y mm", "=z mm", "=roll deg", "=pitch deg", "=yaw deg"],
      names.map((n) => h("tr", { dataset: { frame: n } }, h("td.mono", n || "(the list's frame)"),
        [...registered[n].xyz_mm, ...registered[n].rpy_deg].map((v) => h("td.num", v.toFixed(4))))),
      "filter-registered-table"));
}

function resultView(body, filename, companions) {
  const rep = body.report;
  const s = rep.summary;
  const rows = rep.targets.map((t) => h(`tr.status-${t.status.replace(/ /g, "-")}`,
    h("td.num", t.line), h("td.mono", t.instruction), h("td.mono", t.label), h("td", t.status),
    h("td.num", t.correction_mm === undefined ? "" : sig(t.correction_mm, 4)),
    h("td.num", t.correction_deg === undefined ? "" : sig(t.correction_deg, 4)),
    h("td.num", t.iterations === undefined ? "" : t.iterations),
    h("td.mono", t.branch ? Object.entries(t.branch).map(([k, v]) => `${k[0]}${v > 0 ? "+" : "-"}`).join(" ") : ""),
    h("td.num", t.singularity_deg ? sig(Math.min(...Object.values(t.singularity_deg)), 3) : ""),
    h("td", t.reason || "")));
  const out = h("div#filter-result",
    h("p.meta#filter-summary",
      `${s.filtered} of ${s.targets} targets filtered, ${s.unchanged} unchanged, ${s.joint_targets_kept} joint targets kept, `,
      `${s.refused} refused, ${s.computed} computed at run time; mean correction ${sig(s.correction_mm_mean, 4)} mm, `,
      `max ${sig(s.correction_mm_max, 4)} mm (${s.mode} mode).`),
    table(["=line", "instruction", "target", "status", "=correction mm", "=correction deg", "=iterations", "branch", "=singularity deg", "reason"],
      rows, "filter-table"),
    registeredView(body.registered_frames));
  if (rep.computed.length) {
    out.append(h("h3", "Computed at run time (not filtered)"),
      h("ul#filter-computed", rep.computed.map((c) => h("li", h("code", `${filename}:${c.line}`), " ", h("code", c.text), ` (${c.reason})`))));
  }
  if (rep.instruction_changes.length) {
    out.append(h("h3", "Changes of instruction (they change the path)"), h("ul#filter-changes", rep.instruction_changes.map((c) => h("li", c))));
  }
  if (body.program === null) {
    out.append(h("div.problem#filter-refused", { role: "alert" },
      h("strong.problem-title", "Refused: nothing written"),
      h("ul.problem-errors", rep.refused.map((r) => h("li", r))),
      h("p.hint", "Fix the targets, or allow skipping them (unreachable, computed) to write the program with those left as they were.")));
  } else {
    const name = filename.replace(/(\.[^.]+)$/, "_filtered$1");
    out.append(h("h3", "Filtered program"),
      h("div.btn-row", h("button.btn#filter-download", { type: "button", onclick: () => download(body.program, name) }, `Download ${name}`)),
      h("pre.program#filter-output", body.program));
    // the program's other files (a KRL .dat) that the filter rewrote
    for (const [other, text] of Object.entries(body.files || {})) {
      if (other === filename || text === companions[other]) continue;
      const oname = other.replace(/(\.[^.]+)$/, "_filtered$1");
      out.append(h("h3", `Filtered ${other}`),
        h("div.btn-row", h("button.btn.filter-download-companion", { type: "button", onclick: () => download(text, oname) }, `Download ${oname}`)),
        h("pre.program.filter-output-companion", text));
    }
  }
  return out;
}

export async function render(root) {
  const models = await api("/v1/models?limit=100");
  const modelSel = h("select#filter-model", models.items.map((m) =>
    h("option", { value: m.id }, `${m.name} · ${m.source} · ${(m.created_at || "").slice(0, 19)} · ${m.id.slice(0, 8)}`)));
  const nameIn = h("input#filter-filename", { type: "text", value: "program.script", size: 24 });
  const fileIn = h("input#filter-file", { type: "file", accept: LANGS.map(([e]) => e).join(",") });
  const compIn = h("input#filter-companions", { type: "file", multiple: true, accept: ".dat" });
  const companions = {};
  const compList = h("span.meta#filter-companion-names", "none");
  const textIn = h("textarea#filter-program", { rows: 14, cols: 90, spellcheck: "false", placeholder: "def program():\n  movel(p[0.5, -0.2, 0.4, 3.14, 0, 0])\nend" });
  const toSel = h("select#filter-to", h("option", { value: "cartesian" }, "poses (every instruction keeps its kind)"), h("option", { value: "joints" }, "joints (movel becomes movej, MoveL MoveAbsJ, LIN a PTP to axis values)"));
  const jointsSel = h("select#filter-joint-targets", h("option", { value: "keep" }, "keep them"), h("option", { value: "nominal" }, "filter them (computed from the nominal model)"));
  const startIn = h("input#filter-start", { type: "text", size: 40, placeholder: "joints before the program (UR: picks the branch), deg, comma-separated" });
  const framesIn = h("textarea#filter-tracker-frames", { rows: 3, cols: 60, spellcheck: "false",
    placeholder: "fixture=1200.5,-340.2,410.0,0.1,-0.2,90\n(one a line; no name: a CSV or JSON list's frame)" });
  const skipComputed = h("input#filter-skip-computed", { type: "checkbox" });
  const skipUnreachable = h("input#filter-skip-unreachable", { type: "checkbox" });
  const go = h("button.btn.primary#filter-go", { type: "submit" }, "Filter");
  const out = h("div#filter-out", { "aria-live": "polite" });
  fileIn.addEventListener("change", async () => {
    const text = await fileText(fileIn);
    if (text !== null) {
      textIn.value = text;
      nameIn.value = fileIn.files[0].name;
    }
  });
  compIn.addEventListener("change", async () => {
    for (const key of Object.keys(companions)) delete companions[key];
    for (const f of compIn.files) companions[f.name] = await f.text();
    compList.textContent = Object.keys(companions).join(", ") || "none";
  });
  const submit = async (e) => {
    e.preventDefault();
    const filename = nameIn.value.trim();
    const problems = [];
    if (!models.items.length) problems.push("no stored model: calibrate first (Offline page or a job)");
    if (!LANGS.some(([ext]) => filename.toLowerCase().endsWith(ext))) problems.push(`the file name must end in ${LANGS.map(([x]) => x).join(", ")}`);
    if (!textIn.value.trim()) problems.push("paste a program or choose a file");
    let start = null;
    if (startIn.value.trim()) {
      start = startIn.value.split(",").map((v) => Number(v.trim()));
      if (start.some((v) => !Number.isFinite(v))) problems.push("start joints must be numbers (deg), comma-separated");
    }
    const trackerFrames = parseFrames(framesIn.value, problems);
    if (problems.length) {
      clear(out, h("div.problem.client", { role: "alert" }, h("strong.problem-title", "Not sent"), h("ul.problem-errors", problems.map((p) => h("li", p)))));
      return;
    }
    go.disabled = true;
    clear(out, h("p.meta", "Filtering…"));
    try {
      const body = await api(`/v1/models/${encodeURIComponent(modelSel.value)}/filter`, {
        method: "POST",
        body: {
          filename, program: textIn.value, to: toSel.value, joint_targets: jointsSel.value,
          skip_computed: skipComputed.checked, skip_unreachable: skipUnreachable.checked,
          ...(start ? { start_joints_deg: start } : {}),
          ...(Object.keys(trackerFrames).length ? { tracker_frames: trackerFrames } : {}),
          ...(Object.keys(companions).length ? { companions: { ...companions } } : {}),
        },
      });
      clear(out, resultView(body, filename, companions));
    } catch (exc) {
      clear(out, problemBox(exc, "Filtering failed"));
    } finally {
      go.disabled = false;
    }
  };
  root.append(
    h("h1", "Filter a program"),
    h("p.warning#filter-warning", h("strong", "Only for programs generated offline. "),
      "Targets taught on the robot are already right: the controller returns to the joints it recorded, and filtering them would move the tool away from where it was taught."),
    h("p.meta", "Each target is rewritten so that the controller, with its own kinematics, puts the tool where the target meant with the calibrated model. ",
      "URScript, ABB RAPID, KUKA KRL (the .src, with its .dat and $config.dat as further files), arcpose.targets/1 (JSON) and CSV target lists; ",
      "every byte that is not a filtered number stays as it was."),
    h("form.filter", { onsubmit: submit },
      h("fieldset", h("legend", "Model and program"),
        h("label", "calibrated model ", modelSel),
        h("label", "program file ", fileIn),
        h("label", "file name (its extension picks the language) ", nameIn),
        h("label", "further files (KRL: the .dat, $config.dat) ", compIn, " ", compList),
        textIn),
      h("fieldset", h("legend", "Options"),
        h("label", "write ", toSel),
        h("label", "joint targets ", jointsSel),
        h("label", "start joints ", startIn),
        h("label.block", "user frames measured with the tracker (x,y,z mm, roll,pitch,yaw deg in {S}; registered through the calibrated model) ", framesIn),
        h("label", skipComputed, " write the program with targets computed at run time left unfiltered"),
        h("label", skipUnreachable, " write the program with refused targets left as they were")),
      h("div.btn-row", go)),
    out);
}
