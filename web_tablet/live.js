// Live view of one session on the dashboard: camera, state, advice, decisions, returns, trust.
import { ReconnectingSocket, actionLabel, el, imageSrc, wsUrl } from "/static/common.js";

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

/** Whether an advice event says it was correct; undefined when it does not say. */
function correctness(payload) {
  for (const key of ["correct", "advice_correct", "is_correct", "optimal"]) {
    if (typeof payload?.[key] === "boolean") return payload[key];
  }
  return undefined;
}

/**
 * The right actions of the sorting task (Sec. IV-B) in a state named "WEIGHT/POSITION", from
 * the protocol's correct_box ({HIGH: 1, LOW: 2}); null when the state cannot be judged.
 */
export function sortingOptimal(stateName, correctBox) {
  const [weight, where] = String(stateName || "").split("/");
  if (!where || !correctBox) return null;
  if (weight === "EMPTY") return where === "AT-OBJECT" ? ["GRASP"] : ["GO-TO-OBJECT"];
  const box = correctBox[weight];
  if (box === undefined) return null;
  return where === `AT-BOX-${box}` ? ["DROP"] : [`GO-TO-BOX-${box}`];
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

export class LiveView {
  constructor(sessionId, token, { conn, protocol = null }) {
    this.sessionId = sessionId;
    /** The session's protocol file (GET /api/protocols detail): judges advice correctness. */
    this.protocol = protocol;
    this.requestState = new Map(); // request_id -> state_id
    this.lastSeq = 0;
    this.count = 0;
    this.stateNames = new Map();
    this.optionNames = new Map();
    this.advice = new Map(); // request_id -> advice payload
    this.returns = []; // [{episode, return}]
    this.trust = []; // [{episode, trust: [...]}]
    this.rows = [];
    this.pending = false;
    this.conn = conn;
    $("live").hidden = false;
    $("live-title").textContent = sessionId;
    this.resetView();
    this.socket = new ReconnectingSocket(
      () => wsUrl(`/ws/sessions/${encodeURIComponent(sessionId)}?token=${encodeURIComponent(token)}`),
      {
        onopen: () => conn("online", "Live"),
        onmessage: (f) => this.onFrame(f),
        onclose: (ev, retry) => conn(retry === null ? "dead" : "offline",
          retry === null ? `Closed (${ev?.code ?? "?"})` : `Reconnecting in ${Math.ceil(retry / 1000)} s`),
        giveUp: (ev) => ev.code === 1008 || (ev.code >= 4000 && ev.code < 4999),
      }, { pingMs: 15000 });
  }

  close() {
    this.socket.close();
    this.conn("idle", "Not watching");
  }

  resetView() {
    for (const id of ["live-where", "live-state", "live-options", "live-advice", "live-decision",
      "live-trust"]) $(id).textContent = "\u2013";
    $("live-count").textContent = "0";
    $("live-camera").hidden = true;
    $("live-camera-placeholder").hidden = false;
    $("decisions").replaceChildren();
    this.drawReturns();
    this.drawTrust();
  }

  setStatus(status) {
    const s = $("live-status");
    s.textContent = status || "";
    s.dataset.status = status || "";
  }

  name(action) {
    return actionLabel(this.optionNames.get(action) ?? `action ${action}`);
  }

  onFrame(f) {
    if (f.type === "error") {
      this.conn("dead", `Error: ${f.detail}`);
      return;
    }
    if (f.type === "camera") {
      this.on_camera(f);
      return;
    }
    if (f.type === "status") {
      this.setStatus(f.status);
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
    const p = f.payload || {};
    const handler = this[`on_${f.topic}`];
    if (handler) handler.call(this, p);
  }

  on_control(p) {
    const status = { start: "running", pause: "paused", resume: "running", stop: "stopped" }[p.command];
    if (status) this.setStatus(status);
  }

  on_camera(p) {
    if (!p.data_b64) return; // stored frames carry metadata only
    const img = $("live-camera");
    img.src = imageSrc(p);
    img.hidden = false;
    $("live-camera-placeholder").hidden = true;
  }

  on_state(p) {
    if (p.state_name) this.stateNames.set(p.state_id, p.state_name);
    (p.actions || []).forEach((a, i) => p.action_names?.[i] && this.optionNames.set(a, p.action_names[i]));
    $("live-where").textContent = `${p.episode} / ${p.step}${p.phase ? ` (${p.phase})` : ""}`;
    $("live-state").textContent = p.state_name ?? `s${p.state_id}`;
  }

  on_advice_request(p) {
    this.requestState.set(p.request_id, p.state_id);
    (p.options || []).forEach((a, i) => p.option_names?.[i] && this.optionNames.set(a, p.option_names[i]));
    $("live-options").textContent = (p.options || []).map((a) => this.name(a)).join(", ");
    $("live-advice").textContent = "waiting for the participant\u2026";
  }

  /** Whether advice was right: the event's own verdict, else the protocol's correct box. */
  judge(p) {
    const said = correctness(p);
    if (said !== undefined) return said;
    return this.judgeAction(this.requestState.get(p.request_id), p.action);
  }

  /** Whether advising ``action`` in state ``stateId`` is right by the protocol (sorting). */
  judgeAction(stateId, action) {
    if (this.protocol?.task !== "sorting" || stateId === undefined) return undefined;
    const right = sortingOptimal(this.stateNames.get(stateId), this.protocol.correct_box);
    const name = this.optionNames.get(action);
    return right && name ? right.includes(name) : undefined;
  }

  on_advice(p) {
    const ok = this.judge(p);
    p = { ...p, correct: ok };
    this.advice.set(p.request_id, p);
    const box = $("live-advice");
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

  on_action(p) {
    const reason = decisionReason(p);
    const dec = $("live-decision");
    dec.replaceChildren(this.name(p.action), " \u2013 ",
      el("span", { class: `decision-${reason.key}` }, reason.text));
    dec.dataset.reason = reason.key;
    $("live-trust").textContent = `t_h ${fmt(p.t_h)} \u00b7 t_q ${fmt(p.t_q)} \u00b7 beta ${fmt(p.beta)}` +
      (p.p_reject !== null && p.p_reject !== undefined ? ` \u00b7 p_reject ${fmt(p.p_reject)}` : "");
    const advice = p.request_id ? this.advice.get(p.request_id) : undefined;
    const advised = p.advised_action ?? advice?.action;
    const ok = (advice ? correctness(advice) : undefined) ??
      (advised !== undefined && advised !== null ? this.judgeAction(p.state_id, advised) : undefined);
    const row = el("tr", { dataset: { reason: reason.key } },
      el("td", {}, `${p.episode}/${p.step}`),
      el("td", { class: "mono" }, this.stateNames.get(p.state_id) ?? `s${p.state_id}`),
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
    const ret = p.return ?? p.return_;
    if (typeof ret !== "number") return;
    this.returns = this.returns.filter((r) => r.episode !== p.episode);
    this.returns.push({ episode: p.episode, value: ret });
    this.returns.sort((a, b) => a.episode - b.episode);
    this.schedule();
  }

  on_trust(p) {
    this.trust = this.trust.filter((t) => t.episode !== p.episode);
    this.trust.push({ episode: p.episode, trust: p.trust || [] });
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
      fill: "#5d6678" }, `episode (0\u2013${maxEp})`));
    if (data.length) {
      root.append(svg("polyline", { points: data.map((d) => `${x(d.episode)},${y(d.value)}`).join(" "),
        fill: "none", stroke: "#1f6feb", "stroke-width": 2 }));
      for (const d of data) {
        root.append(svg("circle", { cx: x(d.episode), cy: y(d.value), r: 3.5, fill: "#1f6feb" },
          svg("title", {}, `episode ${d.episode}: ${d.value}`)));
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
    const label = (s) => this.stateNames.get(s) ?? `s${s}`;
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
        }, svg("title", {}, `${label(s)}, after episode ${c.episode}: ` +
          (known ? `t_h = ${t.toFixed(2)}` : "no advice yet"))));
      });
    }
    const first = cols[0].episode, last = cols[cols.length - 1].episode;
    const legend = el("p", { class: "muted legend" }, `Columns: after episodes ${first}\u2013${last}. `,
      el("span", { class: "swatch", style: `background:${trustColour(0)}` }), " t_h = 0 ",
      el("span", { class: "swatch", style: `background:${trustColour(0.5)}` }), " 0.5 ",
      el("span", { class: "swatch", style: `background:${trustColour(1)}` }), " 1 ",
      el("span", { class: "swatch", style: "background:#eef1f5" }), " no advice yet");
    box.replaceChildren(root, legend);
  }
}
