// The dashboard's Studies view: enrolment against target per condition (a small chart), each
// visit's step and status, and the one button that continues a visit at its station (after a
// break, or a run that was interrupted). The server says which commands a visit allows
// (``commands``); this page never decides that itself. REST: docs/STUDY_SERVER.md "Studies".
import { el } from "/static/common.js";

const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";
const BUTTON = { continue: "Continue", abandon: "Abandon", withdraw: "Withdraw" };
const CONFIRM = {
  abandon: (v) => `Abandon the visit of ${v.participant_code}? Its records are kept; its ` +
    "slot is freed.",
  withdraw: (v) => `Withdraw ${v.participant_code} from the study? The slot is freed (the ` +
    "records are kept; `lunaa participant delete` deletes them).",
};

function svg(tag, attrs = {}, ...children) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  for (const c of children) node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return node;
}

/** Enrolment of each condition against its target: completed, then under way (counted by the
 *  assignment rule), a tick at the target and one at the cap. */
export function enrolmentChart(conditions) {
  const rowH = 26, L = 150, R = 150, W = 640, T = 6;
  const H = T + rowH * conditions.length + 22;
  const most = Math.max(1, ...conditions.map((c) => Math.max(c.target, c.cap ?? 0,
    c.completed + c.active)));
  const x = (n) => L + (W - L - R) * (n / most);
  const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, width: W, role: "img",
    "aria-label": "Enrolment against target per condition", "data-conditions": conditions.length });
  conditions.forEach((c, i) => {
    const y = T + rowH * i;
    const done = c.completed, under = c.active;
    const words = `${c.name}: ${done} completed, ${under} under way, target ${c.target}` +
      (c.cap ? `, cap ${c.cap}` : "");
    const g = svg("g", { "data-condition": c.name, "data-completed": done, "data-active": under,
      "data-target": c.target }, svg("title", {}, words));
    g.append(svg("text", { x: L - 8, y: y + 16, "text-anchor": "end", "font-size": 12,
      fill: "#1d2330" }, c.name));
    g.append(svg("rect", { x: L, y: y + 4, width: x(most) - L, height: 16, fill: "#eef1f5" }));
    g.append(svg("rect", { x: L, y: y + 4, width: x(done) - L, height: 16, fill: "#1a7f37" }));
    g.append(svg("rect", { x: x(done), y: y + 4, width: x(done + under) - x(done), height: 16,
      fill: "#8cc7a0" }));
    g.append(svg("line", { x1: x(c.target), x2: x(c.target), y1: y + 1, y2: y + 23,
      stroke: "#1d2330", "stroke-width": 2 }));
    if (c.cap) {
      g.append(svg("line", { x1: x(c.cap), x2: x(c.cap), y1: y + 1, y2: y + 23,
        stroke: "#c62828", "stroke-width": 2, "stroke-dasharray": "3 2" }));
    }
    g.append(svg("text", { x: W - R + 8, y: y + 16, "font-size": 12, fill: "#1d2330" },
      `${done} + ${under} of ${c.target}`));
    root.append(g);
  });
  root.append(svg("text", { x: L, y: H - 6, "font-size": 11, fill: "#5d6678" },
    "dark: completed \u00b7 light: under way (counted) \u00b7 black tick: target" +
    (conditions.some((c) => c.cap) ? " \u00b7 red tick: cap" : "")));
  return root;
}

export class StudiesView {
  /** ``api(method, path, body)`` is the dashboard's (token, errors); ``stations()`` its list. */
  constructor(api, stations, reason) {
    this.api = api;
    this.stations = stations;
    this.reason = reason;
    this.studies = [];
    this.visits = [];
    this.inFlight = new Set();
    this.picked = new Map(); // visit id -> the station picked for its Continue
    this.folding = new Map(); // study -> open/closed as the experimenter left it
    $("study-select").addEventListener("change", () => this.refresh());
    $("study-details-summary").addEventListener("click", () => {
      this.folding.set(this.name, !$("study-details").open); // toggled after this handler
    });
    $("enrol-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      this.enrol();
    });
  }

  get name() {
    return $("study-select").value;
  }

  error(text) {
    $("study-error").textContent = text;
  }

  async refresh() {
    let studies;
    try {
      studies = await this.api("GET", "/api/studies");
    } catch (err) {
      if (err.status === 404) { // a server without studies
        $("studies").hidden = true;
        return;
      }
      this.error(`Studies: ${this.reason(err)}`);
      return;
    }
    this.studies = Array.isArray(studies) ? studies : [];
    $("studies").hidden = this.studies.length === 0;
    const select = $("study-select");
    const keep = select.value;
    select.replaceChildren(...this.studies.map((s) => el("option", { value: s.name },
      s.title && s.title !== s.name ? `${s.name} \u2013 ${s.title}` : s.name)));
    if (this.studies.some((s) => s.name === keep)) select.value = keep;
    const study = this.studies.find((s) => s.name === select.value);
    if (!study) return;
    try {
      this.visits = await this.api("GET", `/api/studies/${encodeURIComponent(study.name)}/visits`);
    } catch (err) {
      this.error(`Visits: ${this.reason(err)}`);
      return;
    }
    if (study.name !== this.name) return; // another study was picked meanwhile
    this.error("");
    this.render(study);
  }

  render(study) {
    if (study.error) { // a lab file that does not validate: say why, list nothing
      $("study-summary").textContent = `${study.name}: ${study.error}`;
      $("study-chart").replaceChildren();
      $("visits").replaceChildren();
      return;
    }
    const v = study.visits; // every visit status, 0 where none
    $("study-summary").textContent = `Version ${study.version} \u00b7 ethics reference ` +
      `${study.ethics_reference || "\u2013"} \u00b7 rule ${study.rule} \u00b7 visits: ` +
      `${v.completed} completed, ${v.enrolled + v.in_progress} under way, ` +
      `${v.refused} refused, ${v.abandoned} abandoned, ${v.withdrawn} withdrawn`;
    $("study-chart").replaceChildren(enrolmentChart(study.conditions));
    const stations = this.stations();
    $("enrol-station-label").hidden = stations.length === 0;
    const select = $("enrol-station");
    const keep = select.value;
    select.replaceChildren(...stations.map((s) => el("option", { value: s.name }, s.name)));
    if (stations.some((s) => s.name === keep)) select.value = keep;
    // The newest visit first, as the sessions.
    const visits = [...this.visits].reverse();
    const waiting = visits.filter((x) => x.commands.includes("continue")).length;
    $("study-details-summary").textContent = `Enrolment and visits: ${visits.length} ` +
      `visit${visits.length === 1 ? "" : "s"}` + (waiting ? `, ${waiting} waiting for you` : "");
    // Open once the study has visits (or one waits), unless the experimenter folded it.
    $("study-details").open = waiting > 0 || (this.folding.get(study.name) ?? visits.length > 0);
    $("visits").replaceChildren(...visits.map((visit) => this.row(visit)));
  }

  row(visit) {
    const steps = visit.steps;
    const session = visit.session;
    const current = visit.step;
    const stepText = current ? `${visit.step_index + 1}/${steps.length} ${current.title || current.id}` +
      ` (${visit.step_state})` : visit.status;
    return el("tr", { dataset: { visitId: String(visit.id), status: visit.status,
      stepState: visit.step_state } },
      el("td", { class: "mono" }, visit.participant_code ?? "(deleted)",
        visit.participant_kind === "simulated" ? el("span", { class: "badge-simulated" },
          " simulated") : null),
      el("td", {}, visit.condition),
      el("td", { class: "mono nowrap" }, visit.station ?? ""),
      el("td", {}, el("span", { class: "status", dataset: { status: visit.status } },
        visit.status)),
      el("td", {}, el("div", {}, stepText),
        el("ol", { class: "visit-steps", "aria-label": "Steps" }, steps.map((s) =>
          el("li", { dataset: { state: s.state } }, s.title || s.id))),
        session ? el("div", { class: "muted" }, `session ${session.id}: ${session.status}`) : null),
      el("td", {}, el("span", { class: "mono join-code select-all", title: visit.visit_url },
        visit.visit_url)),
      el("td", {}, el("div", { class: "actions-cell" }, this.stationPicker(visit),
        visit.commands.map((c) =>
        el("button", { type: "button", class: c === "continue" ? "primary" : (c === "abandon" ||
          c === "withdraw" ? "danger" : ""), dataset: { visitCommand: c },
        disabled: this.inFlight.has(`${visit.id}/${c}`),
        title: c === "continue" ? `Continue at ${visit.station ?? "its station"}` : "",
        onclick: () => this.command(visit, c) }, BUTTON[c] ?? c)))));
  }

  /** With stations, where Continue goes on: the visit's own station first (another one moves
   *  the visit there, if it is free). */
  stationPicker(visit) {
    const stations = this.stations();
    if (!stations.length || !visit.commands.includes("continue")) return null;
    const names = stations.map((s) => s.name);
    if (visit.station && !names.includes(visit.station)) names.unshift(visit.station);
    const chosen = this.picked.get(visit.id) ?? visit.station; // kept across the 3-s refresh
    return el("select", { dataset: { visitStation: String(visit.id) },
      "aria-label": `Station to continue the visit of ${visit.participant_code} at`,
      onchange: (ev) => this.picked.set(visit.id, ev.currentTarget.value) },
    names.map((n) => el("option", { value: n, selected: n === chosen || undefined }, n)));
  }

  async command(visit, command) {
    const key = `${visit.id}/${command}`;
    if (this.inFlight.has(key)) return;
    if (CONFIRM[command] && !window.confirm(CONFIRM[command](visit))) return;
    this.inFlight.add(key);
    try {
      const body = {};
      const picked = document.querySelector(`select[data-visit-station="${visit.id}"]`)?.value;
      if (command === "continue" && picked && picked !== visit.station) body.station = picked;
      await this.api("POST", `/api/visits/${visit.id}/${command}`, body);
      this.picked.delete(visit.id);
      this.error("");
    } catch (err) {
      this.error(`${BUTTON[command] ?? command} failed: ${this.reason(err)}`);
    } finally {
      this.inFlight.delete(key);
    }
    await this.refresh();
  }

  async enrol() {
    const code = $("enrol-code").value.trim();
    const body = { code };
    if (this.stations().length) body.station = $("enrol-station").value || null;
    try {
      await this.api("POST", `/api/studies/${encodeURIComponent(this.name)}/visits`, body);
      $("enrol-code").value = "";
      this.error("");
    } catch (err) {
      this.error(`Enrol failed: ${this.reason(err)}`);
    }
    await this.refresh();
  }
}
