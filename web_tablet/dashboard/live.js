// Live view of one session on the dashboard: camera, state, advice, decisions, returns, trust.
import { ReconnectingSocket, el, showImage, wsUrl } from "/static/common.js";
import { RULES } from "/pages/rules.js";

const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";
const MAX_ROWS = 300;
const MAX_TRUST_COLUMNS = 40;

function svg(tag, attrs = {}, ...children) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  for (const c of children) node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return node;
}

function fmt(x, digits = 2) {
  return typeof x === "number" && Number.isFinite(x) ? x.toFixed(digits) : "\u2013";
}

/** Episodes and steps are stored from 0 and shown from 1, as on the tablet ("Object 1"). */
export function shown(n) {
  return typeof n === "number" && Number.isFinite(n) ? n + 1 : "\u2013";
}

/** The learner's reason for a decision (Action.source / rejected / advice_timed_out). */
export function decisionReason(a) {
  if (a.rejected) return { key: "rejected", text: "rejected the advice" };
  if (a.source === "advice") return { key: "followed", text: "followed the advice" };
  if (a.source === "advice_module") return { key: "advice_module", text: "advice module H" };
  return { key: "policy", text: a.advice_timed_out ? "own policy (advice timed out)" : "own policy" };
}

/** Colour of a trust value in [0, 1]: red (0) through amber to green (1). */
function trustColour(t) {
  const x = Math.max(0, Math.min(1, t));
  const hue = 120 * x;
  return `hsl(${hue.toFixed(0)}, 65%, ${(52 - 8 * x).toFixed(0)}%)`;
}

/** Why the services held a session (``Hold.reason``, docs/PROTOCOL.md). */
const HOLD_WHY = {
  no_recorder: "no recorder was alive",
  unacknowledged: "the recorder did not acknowledge what was sent",
};
/** How long a refused-frame error stays on the live view (it also clears at the next event). */
const ERROR_SHOWN_MS = 10000;

export class LiveView {
  /** ``conn(kind, text)`` shows the socket's state; ``onStatus(status)`` hears each status the
   *  server sends (so the page's sessions table can follow at once, not at its next poll). */
  constructor(sessionId, token, { conn, onStatus }) {
    this.sessionId = sessionId;
    this.lastSeq = 0;
    this.count = 0;
    this.stateNames = new Map(); // from the server's session frame, then from state events
    this.optionNames = new Map();
    this.labels = { actions: {}, states: {} }; // the server's words per name (session frame)
    this.activeStatuses = []; // the server's ACTIVE_STATUSES (session frame)
    this.plan = new Map(); // episode -> {advice, run_name, object_id} (session frame)
    this.advice = new Map(); // request_id -> advice payload
    this.returns = []; // [{episode, return}]
    this.trust = []; // [{episode, trust: [...]}]
    this.holds = []; // [{since_ms, until_ms, reason, services: Set}], overlapping ones merged
    this.pending = false;
    this.errorTimer = null;
    this.conn = conn;
    this.onStatus = onStatus;
    $("live").hidden = false;
    $("live-title").textContent = sessionId;
    this.resetView();
    this.socket = new ReconnectingSocket(
      () => wsUrl(`/ws/sessions/${encodeURIComponent(sessionId)}`),
      {
        firstFrame: () => ({ type: "auth", token }),
        onopen: () => {
          conn("online", "Live");
          this.serverLost(false);
        },
        onmessage: (f) => this.onFrame(f),
        onclose: (ev, retry) => {
          conn(retry === null ? "dead" : "offline",
            retry === null ? `Closed (${ev?.code ?? "?"})` : `Reconnecting in ${Math.ceil(retry / 1000)} s`);
          if (retry !== null) this.serverLost(true);
        },
        giveUp: (ev) => RULES.give_up_close_codes.includes(ev.code), // a refusal
      }, { pingMs: 15000 });
  }

  close() {
    this.socket.close();
    this.showError("");
    this.serverLost(false);
    this.conn("idle", "Not watching");
  }

  resetView() {
    for (const id of ["live-where", "live-state", "live-options", "live-advice", "live-decision",
      "live-trust"]) $(id).textContent = "\u2013";
    for (const id of ["timing-bound", "timing-offset", "timing-drift", "timing-dropped",
      "timing-onset"]) $(id).textContent = "\u2013";
    $("timing-warning").hidden = true;
    $("live-count").textContent = "0";
    $("live-camera").hidden = true;
    $("live-camera-placeholder").hidden = false;
    $("decisions").replaceChildren();
    $("live-holds").replaceChildren();
    this.showError("");
    this.drawReturns();
    this.drawTrust();
  }

  setStatus(status) {
    const s = $("live-status");
    s.textContent = status || "";
    s.dataset.status = status || "";
  }

  /** The socket lost its server (not a refusal): while the recorder is down with it the
   * learner and robot_sim hold a running session, so the banner says so. */
  serverLost(lost) {
    const status = $("live-status").dataset.status;
    $("live-server-lost").hidden = !lost || !this.activeStatuses.includes(status);
  }

  /** A hold the services recorded (a recorder gap): one line per hold, the services that held
   * at the same time (the learner and robot_sim) in one. Idempotent: a hold both in the
   * session frame and in the replayed events shows once. */
  on_hold(p) {
    if (typeof p.since_ms !== "number" || typeof p.until_ms !== "number") return;
    let h = this.holds.find((x) => x.reason === p.reason && p.since_ms <= x.until_ms &&
      x.since_ms <= p.until_ms);
    if (!h) {
      h = { reason: p.reason, since_ms: p.since_ms, until_ms: p.until_ms, services: new Set() };
      this.holds.push(h);
    }
    h.until_ms = Math.max(h.until_ms, p.until_ms);
    h.since_ms = Math.min(h.since_ms, p.since_ms);
    h.services.add(p.service);
    const clock = (ms) => new Date(ms).toLocaleTimeString([], { hour12: false });
    const items = [...this.holds].sort((a, b) => a.since_ms - b.since_ms).map((x) =>
      el("li", { dataset: { reason: x.reason } },
        `held ${clock(x.since_ms)}\u2013${clock(x.until_ms)} ` +
        `(${fmt((x.until_ms - x.since_ms) / 1000, 1)} s): ${HOLD_WHY[x.reason] ?? x.reason}` +
        ` \u2013 ${[...x.services].sort().join(", ")}`));
    $("live-holds").replaceChildren(...items);
  }

  /** A refused frame, shown for a while with its code; "" clears it. */
  showError(text) {
    if (this.errorTimer) clearTimeout(this.errorTimer);
    this.errorTimer = null;
    $("live-error").textContent = text;
    if (text) this.errorTimer = setTimeout(() => this.showError(""), ERROR_SHOWN_MS);
  }

  /** An action in the server's words ("Go to the blue box", as on the tablet); its name where
   *  the server has no words for it, ``action <id>`` while its name is not known. */
  name(action) {
    const name = this.optionNames.get(action);
    return name === undefined ? `action ${action}` : this.labels.actions[name] ?? name;
  }

  /** A state in the server's words ("HIGH, at the light box"), as the options name the
   *  boxes; its name where the server has none (a gridworld cell), ``s<id>`` if unknown. */
  stateLabel(stateId) {
    const name = this.stateNames.get(stateId);
    return name === undefined ? `s${stateId}` : this.labels.states[name] ?? name;
  }

  onFrame(f) {
    if (f.type === "error") {
      // The dashboard sends only pings: a refusal is the server's word on one frame (its code
      // decides; too_big also closes the socket, which reconnects by itself).
      this.showError(`The server refused a frame (${f.code}): ${f.detail}`);
      return;
    }
    if (f.type === "session") {
      this.onSession(f);
      return;
    }
    if (f.type === "camera") {
      this.on_camera(f);
      return;
    }
    if (f.type === "timing") {
      this.onTiming(f);
      return;
    }
    if (f.type === "status") {
      this.setStatus(f.status);
      if (f.status) this.onStatus?.(f.status);
      return;
    }
    if (f.type !== "event") return;
    if (typeof f.seq === "number") {
      if (f.seq <= this.lastSeq) return; // replayed after a reconnect
      this.lastSeq = f.seq;
    }
    this.count += 1;
    $("live-count").textContent = String(this.count);
    $("live").dataset.lastSeq = String(this.lastSeq);
    const p = f.payload;
    const handler = this[`on_${f.topic}`];
    if (handler) handler.call(this, p, f);
  }

  /** The server's names and plan of the session (first frame after the status). */
  onSession(f) {
    f.state_names.forEach((n, s) => this.stateNames.set(s, n));
    f.action_names.forEach((n, a) => this.optionNames.set(a, n));
    this.labels = f.labels;
    this.activeStatuses = f.active_statuses;
    for (const e of f.episodes) this.plan.set(e.episode, e);
    for (const h of f.holds) this.on_hold(h); // every hold, older than the replay too
    this.setStatus(f.status);
    this.onStatus?.(f.status);
    this.schedule();
  }

  /** The timing card: the server's summary of every advice's timing (services/timing). */
  onTiming(t) {
    const ms = (x) => (typeof x !== "number" ? "\u2013"
      : `${x.toFixed(Math.abs(x) < 1 ? 3 : Math.abs(x) < 10 ? 2 : 1)} ms`);
    const card = $("live-timing");
    card.dataset.timed = String(t.n_timed);
    $("timing-bound").textContent = t.n_timed
      ? `median ${ms(t.rt_bound_median_ms)}, p95 ${ms(t.rt_bound_p95_ms)} ` +
        `(${t.n_timed} of ${t.n_advice} advice timed)`
      : (t.n_advice ? `no timing from the tablet (${t.n_advice} advice)` : "no advice yet");
    $("timing-offset").textContent = typeof t.clock_offset_ms === "number"
      ? `${ms(t.clock_offset_ms)} \u00b1 ${ms(t.clock_offset_bound_ms)}` : "\u2013";
    $("timing-drift").textContent = typeof t.clock_drift_ppm === "number"
      ? `${t.clock_drift_ppm.toFixed(1)} ppm` : "not measured yet (needs 30 s)";
    $("timing-dropped").textContent = typeof t.frames_dropped_total === "number"
      ? `${t.frames_dropped_total} in all, at most ${t.frames_dropped_max} around one onset`
      : "\u2013";
    $("timing-onset").textContent = t.n_advice
      ? `paint ${t.n_paint_onset}, frame ${t.n_timed - t.n_paint_onset} of ${t.n_timed}` : "\u2013";
    const warn = $("timing-warning");
    warn.hidden = !t.warn;
    warn.textContent = t.warn
      ? `${t.n_over_warn} of ${t.n_timed} advice have an RT bound above the protocol's ` +
        `${t.warn_ms} ms (advice.rt_bound_warn_ms): their RTs are less certain than that.`
      : "";
  }

  on_camera(p) {
    if (!p.blob) return; // stored frames carry metadata only; live ones their image
    const img = $("live-camera");
    showImage(img, p);
    img.dataset.episode = String(p.episode);
    img.dataset.step = String(p.step);
    img.hidden = false;
    $("live-camera-placeholder").hidden = true;
  }

  on_state(p) {
    if (p.state_name) this.stateNames.set(p.state_id, p.state_name);
    p.action_names.forEach((n, i) => this.optionNames.set(p.actions[i], n)); // names: or none
    const planned = this.plan.get(p.episode);
    const run = planned?.run_name ?? p.phase;
    $("live-where").textContent = `Episode ${shown(p.episode)}, step ${shown(p.step)}` +
      (run ? ` (${run})` : "");
    $("live-where").dataset.episode = String(p.episode);
    $("live-state").textContent = this.stateLabel(p.state_id);
    if (planned && !planned.advice) {
      // The robot plays alone from here: the last advice and its options are history.
      $("live-options").textContent = "\u2013";
      $("live-advice").textContent = "no advice in this episode (the robot acts alone)";
      $("live-advice").dataset.phase = "alone";
    }
  }

  on_advice_request(p) {
    p.option_names.forEach((n, i) => this.optionNames.set(p.options[i], n)); // or none
    $("live-options").textContent = p.options.map((a) => this.name(a)).join(", ");
    $("live-advice").textContent = "waiting for the participant\u2026";
    $("live-advice").dataset.phase = "waiting";
  }

  /** The server's verdict on an advice (the task's optimal action), or undefined. */
  static verdict(frame) {
    return typeof frame?.advice_correct === "boolean" ? frame.advice_correct : undefined;
  }

  on_advice(p, f) {
    const ok = LiveView.verdict(f);
    this.advice.set(p.request_id, { ...p, correct: ok });
    const box = $("live-advice");
    box.dataset.phase = "given";
    box.replaceChildren(this.name(p.action), ` after ${fmt(p.response_time_ms / 1000, 2)} s `);
    if (ok !== undefined) {
      box.append(el("span", { class: ok ? "verdict-correct" : "verdict-wrong" },
        ok ? "(correct)" : "(wrong)"));
    }
  }

  on_certainty(p) {
    const a = this.advice.get(p.request_id);
    if (a) a.b_i = p.b_i;
  }

  on_action(p, f) {
    const reason = decisionReason(p);
    const dec = $("live-decision");
    dec.replaceChildren(this.name(p.action), " \u2013 ",
      el("span", { class: `decision-${reason.key}` }, reason.text));
    dec.dataset.reason = reason.key;
    $("live-trust").textContent = `t_h ${fmt(p.t_h)} \u00b7 t_q ${fmt(p.t_q)} \u00b7 beta ${fmt(p.beta)}` +
      (p.p_reject !== null && p.p_reject !== undefined ? ` \u00b7 p_reject ${fmt(p.p_reject)}` : "");
    const advice = p.request_id ? this.advice.get(p.request_id) : undefined;
    const advised = p.advised_action ?? advice?.action;
    const ok = LiveView.verdict(f) ?? advice?.correct;
    const row = el("tr", { dataset: { reason: reason.key, episode: String(p.episode) } },
      el("td", {}, `${shown(p.episode)}/${shown(p.step)}`),
      el("td", { class: "mono" }, this.stateLabel(p.state_id)),
      el("td", {}, advised !== undefined && advised !== null ? this.name(advised) : "\u2013"),
      el("td", {}, ok === undefined ? "\u2013" : el("span",
        { class: ok ? "verdict-correct" : "verdict-wrong" }, ok ? "yes" : "no")),
      el("td", {}, this.name(p.action)),
      el("td", {}, el("span", { class: `decision-${reason.key}` }, reason.text)),
      el("td", {}, fmt(p.t_h)),
      el("td", {}, fmt(p.p_reject)));
    const body = $("decisions");
    body.prepend(row);
    while (body.children.length > MAX_ROWS) body.lastElementChild.remove();
  }

  on_episode(p) {
    const ret = p.return;
    if (typeof ret !== "number") return;
    this.returns = this.returns.filter((r) => r.episode !== p.episode);
    this.returns.push({ episode: p.episode, value: ret });
    this.returns.sort((a, b) => a.episode - b.episode);
    this.schedule();
  }

  on_trust(p) {
    this.trust = this.trust.filter((t) => t.episode !== p.episode);
    this.trust.push({ episode: p.episode, trust: p.trust });
    this.trust.sort((a, b) => a.episode - b.episode);
    this.schedule();
  }

  schedule() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      this.drawReturns();
      this.drawTrust();
    });
  }

  /** Episode returns R_xi as a line plot (inline SVG). */
  drawReturns() {
    const W = 460, H = 190, L = 40, R = 10, T = 10, B = 28;
    const data = this.returns;
    const box = $("returns-plot");
    const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, width: "100%", role: "img",
      "aria-label": "Episode returns", "data-points": data.length });
    const lo = Math.min(0, ...data.map((d) => d.value));
    const hi = Math.max(10, ...data.map((d) => d.value));
    const maxEp = Math.max(1, ...data.map((d) => d.episode));
    const x = (e) => L + (W - L - R) * (e / maxEp);
    const y = (v) => T + (H - T - B) * (1 - (v - lo) / (hi - lo || 1));
    root.append(svg("rect", { x: L, y: T, width: W - L - R, height: H - T - B, fill: "#fafbfc",
      stroke: "#d9dde5" }));
    for (const v of [lo, 0, hi]) {
      root.append(svg("line", { x1: L, x2: W - R, y1: y(v), y2: y(v), stroke: v === 0 ? "#9aa3b2" : "#e3e6ec" }));
      root.append(svg("text", { x: L - 6, y: y(v) + 4, "text-anchor": "end", "font-size": 11,
        fill: "#5d6678" }, String(Math.round(v))));
    }
    root.append(svg("text", { x: (L + W - R) / 2, y: H - 6, "text-anchor": "middle", "font-size": 11,
      fill: "#5d6678" }, data.length ? `episode (1\u2013${shown(maxEp)})` : "episode"));
    if (data.length) {
      root.append(svg("polyline", { points: data.map((d) => `${x(d.episode)},${y(d.value)}`).join(" "),
        fill: "none", stroke: "#1f6feb", "stroke-width": 2 }));
      for (const d of data) {
        root.append(svg("circle", { cx: x(d.episode), cy: y(d.value), r: 3.5, fill: "#1f6feb" },
          svg("title", {}, `episode ${shown(d.episode)}: ${d.value}`)));
      }
    } else {
      root.append(svg("text", { x: (L + W) / 2, y: H / 2, "text-anchor": "middle", fill: "#5d6678",
        "font-size": 12 }, "no episode finished yet"));
    }
    box.replaceChildren(root);
  }

  /** Trust t_h(s, argmax_a H) per state (rows) after each episode (columns), Eq. (10). */
  drawTrust() {
    const box = $("trust-map");
    const cols = this.trust.slice(-MAX_TRUST_COLUMNS);
    const nStates = Math.max(0, ...cols.map((c) => c.trust.length));
    if (!cols.length || !nStates) {
      box.replaceChildren(el("p", { class: "muted" }, "no trust table yet (sent after each episode)"));
      return;
    }
    const label = (s) => this.stateLabel(s);
    const L = 8 + 7 * Math.max(...Array.from({ length: nStates }, (_, s) => label(s).length));
    const cw = Math.max(10, Math.min(24, Math.floor((470 - L) / cols.length)));
    const ch = 16, T = 4, B = 4;
    const W = Math.max(L + cw * cols.length + 4, 330), H = T + ch * nStates + B;
    const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, width: W, height: H, role: "img",
      style: "max-width: 100%; height: auto",
      "aria-label": "Trust per state", "data-states": nStates, "data-episodes": cols.length });
    for (let s = 0; s < nStates; s += 1) {
      root.append(svg("text", { x: L - 6, y: T + ch * s + 12, "text-anchor": "end", "font-size": 10,
        fill: "#1d2330", class: "mono" }, label(s)));
      cols.forEach((c, j) => {
        const t = c.trust[s];
        const known = typeof t === "number";
        root.append(svg("rect", {
          x: L + cw * j, y: T + ch * s, width: cw - 1, height: ch - 1,
          fill: known ? trustColour(t) : "#eef1f5", "data-t-h": known ? t.toFixed(3) : "",
        }, svg("title", {}, `${label(s)}, after episode ${shown(c.episode)}: ` +
          (known ? `t_h = ${t.toFixed(2)}` : "no advice yet"))));
      });
    }
    const first = cols[0].episode, last = cols[cols.length - 1].episode;
    const legend = el("p", { class: "muted legend" }, `Columns: after episodes ${shown(first)}\u2013${shown(last)}. `,
      el("span", { class: "swatch", style: `background:${trustColour(0)}` }), " t_h = 0 ",
      el("span", { class: "swatch", style: `background:${trustColour(0.5)}` }), " 0.5 ",
      el("span", { class: "swatch", style: `background:${trustColour(1)}` }), " 1 ",
      el("span", { class: "swatch", style: "background:#eef1f5" }), " no advice yet");
    box.replaceChildren(root, legend);
  }
}
