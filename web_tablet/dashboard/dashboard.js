// Experimenter dashboard: token, participants, sessions, controls, exports; live view in live.js.
import { el } from "/static/common.js";
import { LiveView } from "/static/dashboard/live.js";
import { StudiesView } from "/static/dashboard/studies.js";

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = "lunaa.experimenter_token";
const REFRESH_MS = 3000;
/** How long an error message stays on screen (a later success clears it sooner). */
const ERROR_SHOWN_MS = 10000;

let token = sessionStorage.getItem(TOKEN_KEY);
let participants = [];
let sessions = [];
let stations = [];
let learners = null; // instances of the live learners (null: not known yet)
let protocols = [];
let live = null;
let plays = []; // the running plays (GET /api/plays)
let studiesView = null; // the Studies view (studies.js), once logged in
let refreshTimer = null;
let refreshFailed = false;
const errorTimers = new Map();

/** Show ``text`` in the error line ``id`` for a while; "" clears it at once. */
function flash(id, text) {
  clearTimeout(errorTimers.get(id));
  errorTimers.delete(id);
  $(id).textContent = text;
  if (text) errorTimers.set(id, setTimeout(() => flash(id, ""), ERROR_SHOWN_MS));
}

/** A REST error: ``code`` is the server's machine-readable reason (services/study_server/
 * errors.py ApiErrorCode), which the page decides on; the message is for the experimenter. */
class ApiError extends Error {
  constructor(status, code, detail) {
    super(detail);
    this.status = status;
    this.code = code;
  }
}

/** Text of a FastAPI error body: {"detail": "...", "code"} or {"detail": [{loc, msg}, ...]}. */
function detailOf(body, fallback) {
  const d = body?.detail;
  if (typeof d === "string") return d;
  if (Array.isArray(d)) return d.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; ");
  return fallback;
}

async function api(method, path, body) {
  const res = await fetch(path, {
    method,
    headers: {
      Authorization: `Bearer ${token}`,
      ...(body !== undefined ? { "Content-Type": "application/json" } : {}),
    },
    body: body !== undefined ? JSON.stringify(body) : undefined,
  });
  const text = await res.text();
  let data = null;
  try {
    data = text ? JSON.parse(text) : null;
  } catch {
    data = text;
  }
  if (!res.ok) {
    const code = data?.code ?? "error";
    if (code === "unauthorized") showLogin("The token was not accepted.");
    throw new ApiError(res.status, code, detailOf(data, `${res.status} ${res.statusText}`));
  }
  return data;
}

/** What went wrong, in words: the server's message, or (the request never got an answer:
 *  fetch's bare "Failed to fetch") that the server cannot be reached. */
function reason(err) {
  return err instanceof ApiError ? err.message
    : "the study server cannot be reached (the network or the server is down)";
}

/** A session command's button (the server's ``commands``: start, pause, resume, stop). */
const COMMAND = { start: "Start", pause: "Pause", resume: "Resume", stop: "Stop" };

// --- login -----------------------------------------------------------------------------------

function showLogin(message) {
  token = null;
  sessionStorage.removeItem(TOKEN_KEY);
  if (refreshTimer) clearInterval(refreshTimer);
  refreshTimer = null;
  live?.close();
  live = null;
  $("app").hidden = true;
  $("live").hidden = true;
  $("logout").hidden = true;
  $("login").hidden = false;
  $("login-error").textContent = message || "";
  $("token").focus();
}

async function enter(candidate) {
  token = candidate;
  try {
    await api("GET", "/api/participants");
  } catch (err) {
    showLogin(err.code === "unauthorized" ? "The token was not accepted."
      : `Cannot reach the server: ${reason(err)}`);
    return;
  }
  sessionStorage.setItem(TOKEN_KEY, token);
  $("login").hidden = true;
  $("app").hidden = false;
  $("logout").hidden = false;
  studiesView ??= new StudiesView(api, () => stations, reason);
  await Promise.all([loadProtocols(), loadVariants(), refresh()]);
  refreshTimer = setInterval(refresh, REFRESH_MS);
}

/** A dashboard opened while a session runs (a new tab, a reload) watches it at once. */
function watchRunning() {
  if (live) return;
  const active = sessions.filter((s) => s.active);
  const latest = active.sort((a, b) => String(b.started_at ?? "").localeCompare(
    String(a.started_at ?? "")))[0];
  if (latest) watch(latest.id);
}

// --- lists -----------------------------------------------------------------------------------

async function loadProtocols() {
  try {
    protocols = await api("GET", "/api/protocols");
  } catch (err) {
    flash("session-error", `Protocols: ${err.message}`);
    protocols = [];
  }
  const select = $("session-protocol");
  select.replaceChildren(...protocols.map((p) => el("option", { value: p.name },
    p.title === p.name ? p.name : `${p.name} \u2013 ${p.title}`)));
  showProtocolInstructions();
}

/** The learner's variants, from the server, as the variant field's suggestions. */
async function loadVariants() {
  let names = [];
  try {
    names = await api("GET", "/api/variants");
  } catch (err) {
    flash("session-error", `Variants: ${err.message}`);
  }
  $("variants").replaceChildren(...names.map((v) => el("option", { value: v })));
}

function showProtocolInstructions() {
  const p = protocols.find((x) => x.name === $("session-protocol").value);
  const text = p ? p.instructions || p.description : "";
  $("protocol-instructions").textContent = text ? `Tablet instructions: ${text}` : "";
  const rules = p
    ? [p.feedback ? "feedback after each episode" : "no feedback",
       p.may_reject ? "the robot may reject advice" : "advice never rejected"].join(", ") : "";
  // the select cuts most titles at its width: the chosen one in full under it
  $("protocol-title").textContent = p ? p.title : "";
  $("session-protocol").title = p ? p.title : "";  // and as the select's tooltip
  $("protocol-rules").textContent = rules;
  $("session-variant").placeholder = p ? p.default_variant : "protocol default";
}

async function refresh() {
  try {
    const [ps, ss, st, ls, pl] = await Promise.all([api("GET", "/api/participants"),
      api("GET", "/api/sessions"), api("GET", "/api/stations"), api("GET", "/api/learners"),
      api("GET", "/api/plays")]);
    participants = ps;
    plays = pl;
    sessions = newestFirst(ss);
    stations = st;
    learners = new Set(ls.map((l) => l.instance));
  } catch (err) {
    if (token) {
      flash("sessions-error", `Refresh failed: ${reason(err)}; this page tries again every ` +
        `${REFRESH_MS / 1000} s.`);
      refreshFailed = true;
    }
    return;
  }
  if (refreshFailed) flash("sessions-error", ""); // back: the old failure is not left up
  refreshFailed = false;
  renderParticipants();
  renderStations();
  renderSessions();
  renderPlays();
  studiesView?.refresh();
  watchRunning(); // also one started elsewhere (another tab, the CLI) while nothing is watched
}

/** Sessions as the table lists them: the newest first (the API gives the oldest first). */
function newestFirst(list) {
  const at = (s) => Date.parse(s.created_at);
  return list.map((s, i) => [s, i]).sort(([a, i], [b, j]) => at(b) - at(a) || j - i)
    .map(([s]) => s); // the same second: the later in the API's list first
}

/** A badge for participants of ``lunaa simulate`` (kind "simulated"); nothing for people. */
function kindBadge(kind) {
  return kind === "simulated" ? el("span", { class: "badge-simulated", title:
    "written by lunaa simulate, not a person" }, "simulated") : null;
}

function renderParticipants() {
  $("participants").replaceChildren(...participants.map((p) =>
    el("tr", { dataset: { participantId: String(p.id), kind: p.kind } },
      el("td", {}, p.id), el("td", { class: "mono" }, p.code, " ", kindBadge(p.kind)),
      el("td", { class: "muted" }, shortTime(p.created_at)))));
  const select = $("session-participant");
  const keep = select.value;
  select.replaceChildren(...participants.map((p) => el("option", { value: p.id },
    p.kind === "simulated" ? `${p.code} (simulated)` : p.code)));
  if (keep && participants.some((p) => String(p.id) === keep)) select.value = keep;
}

/** The stations (booths) with their live robot and face feed, free or busy; the new-session
 * form offers the free ones only (the server refuses a busy one too). */
function renderStations() {
  const none = stations.length === 0;
  $("stations-none").hidden = !none;
  $("stations-table").hidden = none;
  const live = (s, service) => (s.services[service] ?? []).join(", ") ||
    el("span", { class: "error" }, "none");
  $("stations").replaceChildren(...stations.map((s) => el("tr", {
    dataset: { station: s.name, busy: String(Boolean(s.busy)) } },
    el("td", { class: "mono" }, s.name), el("td", { class: "mono" }, live(s, "robot_sim")),
    el("td", { class: "mono" }, (s.services.cue_fusion ?? []).join(", ") || "none"),
    el("td", { class: "mono" }, s.busy ? `busy: ${s.session_id}` : "free"))));
  $("session-station-label").hidden = none;
  const select = $("session-station");
  const keep = select.value;
  select.required = !none;
  select.replaceChildren(...stations.map((s) => el("option", {
    value: s.name, disabled: !s.ready, title: s.reason },
    s.ready ? s.name : `${s.name} (${s.short_reason})`)));
  const free = stations.filter((s) => s.ready).map((s) => s.name);
  select.value = free.includes(keep) ? keep : (free[0] ?? "");
}

function shortTime(value) {
  if (!value) return "";
  const d = new Date(value);
  return Number.isNaN(d.getTime()) ? String(value) : d.toLocaleString();
}

/** The session's learner died: it stalls until the experimenter pauses and resumes it. */
function learnerGone(s) {
  return learners !== null && s.learner && s.active &&
    !learners.has(s.learner);
}

/** Commands whose request is in flight, "sessionId/command": their buttons stay disabled. */
const inFlight = new Set();
function renderSessions() {
  const codes = new Map(participants.map((p) => [p.id, p.code]));
  $("sessions").replaceChildren(...sessions.map((s) => {
    const commands = s.commands; // the server says what the status allows
    const tablet = s.tablet_url;
    return el("tr", { class: live?.sessionId === s.id ? "selected" : "",
      dataset: { sessionId: s.id, participantKind: s.participant_kind } },
      el("td", { class: "mono" }, el("button", {
        type: "button", class: "watch", title: "Watch live", onclick: () => watch(s.id),
      }, s.id)),
      el("td", {}, codes.get(s.participant_id) ?? s.participant_id, " ",
        kindBadge(s.participant_kind)),
      el("td", {}, s.protocol),
      el("td", {}, `${s.variant} / ${s.seed}`),
      el("td", { class: "mono nowrap" }, s.station ?? ""),
      el("td", {}, el("span", { class: "status", dataset: { status: s.status } }, s.status),
        learnerGone(s) ? el("span", { class: "learner-gone", title: `learner ${s.learner} is ` +
          "gone; a resume gives the session to another learner (its tables start empty)" },
        s.status === "paused" ? "learner gone: resume" : "learner gone: pause, then resume")
          : null),
      // The join code as text, not a link: the first device to open the link holds the
      // session's tablet, so a click here took it from the participant's tablet.
      el("td", {}, tablet ? el("span", { class: "mono join-code", title: tablet },
        s.join_code) : "", " ", s.final ? "" :
        el("button", {
          type: "button", dataset: { moveTablet: s.id }, onclick: () => moveTablet(s.id),
          title: "Let the next device that opens the tablet link take over this session",
        }, "Move tablet")),
      el("td", {}, el("div", { class: "actions-cell" }, commands.map((c) => el("button", {
        type: "button", class: c === "stop" ? "danger" : "", dataset: { command: c },
        disabled: inFlight.has(`${s.id}/${c}`), onclick: (ev) => control(s.id, c, ev.currentTarget),
      }, COMMAND[c])))),
      el("td", {}, el("div", { class: "actions-cell" }, ["csv", "jsonl"].map((f) => el("button", {
        type: "button", dataset: { export: f }, onclick: () => exportSession(s.id, f),
      }, f.toUpperCase())))));
  }));
  if (live && !live.play) {
    const s = sessions.find((x) => x.id === live.sessionId);
    if (s) live.setStatus(s.status);
    showTabletLink(s);
    $("live-kind").replaceChildren(kindBadge(s?.participant_kind) ?? "");
  }
}

/** The watched session's tablet link in full, to open or type on the tablet (the table shows
 *  its join code only); none once the session has ended, when the link stops working. */
function showTabletLink(s) {
  const url = s && !s.final ? s.tablet_url : "";
  $("live-tablet").textContent = url || "\u2013";
  let host = "";
  try {
    host = url ? new URL(url).hostname : "";
  } catch {
    /* not a URL: no note */
  }
  $("live-tablet-note").hidden = !["127.0.0.1", "localhost", "[::1]"].includes(host);
}

// --- actions ---------------------------------------------------------------------------------

async function control(sessionId, command, button) {
  const key = `${sessionId}/${command}`;
  if (inFlight.has(key)) return; // one request per click, however fast the clicks
  if (command === "stop" && !window.confirm(
    `Stop session ${sessionId}? A stopped session cannot be started again.`)) return;
  inFlight.add(key);
  if (button) button.disabled = true;
  try {
    await api("POST", `/api/sessions/${encodeURIComponent(sessionId)}/${command}`);
    flash("sessions-error", "");
    if (command === "start" || command === "resume") watch(sessionId);
  } catch (err) {
    flash("sessions-error", `${COMMAND[command]} failed: ${reason(err)}`);
  }
  try {
    await refresh(); // the buttons of the new status replace this one
  } finally {
    inFlight.delete(key);
    renderSessions();
  }
}

async function moveTablet(sessionId) {
  try {
    await api("POST", `/api/sessions/${encodeURIComponent(sessionId)}/tablet/move`);
    flash("sessions-error", "");
    // Nothing on this page changes otherwise: say what the press did.
    flash("sessions-note", `Session ${sessionId}: the tablet that had it is let go; the next ` +
      "device that opens the tablet link takes the session.");
  } catch (err) {
    flash("sessions-error", `Move tablet failed: ${reason(err)}`);
  }
}

async function exportSession(sessionId, format) {
  try {
    const face = $("export-with-face").checked ? "&with_face=true" : ""; // face data: opt in
    const res = await fetch(
      `/api/sessions/${encodeURIComponent(sessionId)}/export?format=${format}${face}`,
      { headers: { Authorization: `Bearer ${token}` } });
    if (!res.ok) throw new Error(`${res.status} ${res.statusText}`);
    const url = URL.createObjectURL(await res.blob());
    const a = el("a", { href: url, download: `lunaa-${sessionId}.${format}` });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
  } catch (err) {
    flash("sessions-error", `Export failed: ${err.message}`);
  }
}

// --- recorded camera frames of the watched session (GET .../frames, kept with --record-camera)

const FRAME_PAGE = 1000;
const frames = { sessionId: null, list: [], index: 0, url: null, loading: 0 };

function resetFrames(sessionId) {
  frames.sessionId = sessionId;
  frames.list = [];
  frames.index = 0;
  frames.loading += 1; // a load still under way for another session is dropped
  if (frames.url) URL.revokeObjectURL(frames.url);
  frames.url = null;
  $("frames-image").hidden = true;
  $("frames-image").removeAttribute("src");
  $("frames-where").textContent = "";
  $("frames").dataset.count = "";
  for (const id of ["frames-prev", "frames-next", "frames-slider"]) $(id).disabled = true;
}

async function loadFrames() {
  const sessionId = frames.sessionId;
  if (!sessionId) return;
  resetFrames(sessionId);
  const ticket = frames.loading;
  const list = [];
  try {
    for (let after = 0; ; ) {
      const page = await api("GET", `/api/sessions/${encodeURIComponent(sessionId)}/frames` +
        `?after_seq=${after}&limit=${FRAME_PAGE}`);
      if (ticket !== frames.loading) return;
      list.push(...page.filter((f) => f.stored));
      if (page.length < FRAME_PAGE) break;
      after = page[page.length - 1].seq;
    }
  } catch (err) {
    $("frames-where").textContent = `Frames: ${err.message}`;
    return;
  }
  frames.list = list;
  $("frames").dataset.count = String(list.length);
  if (!list.length) {
    $("frames-where").textContent = "No camera frame was kept for this session " +
      "(the server ran without --record-camera).";
    return;
  }
  const slider = $("frames-slider");
  slider.max = String(list.length - 1);
  slider.disabled = false;
  await showFrame(0);
}

async function showFrame(index) {
  const list = frames.list;
  if (!list.length) return;
  frames.index = Math.max(0, Math.min(list.length - 1, index));
  const f = list[frames.index];
  const ticket = frames.loading;
  $("frames-slider").value = String(frames.index);
  $("frames-prev").disabled = frames.index === 0;
  $("frames-next").disabled = frames.index === list.length - 1;
  $("frames-where").textContent = `Frame ${frames.index + 1} of ${list.length}: episode ` +
    `${f.episode + 1}, step ${f.step + 1}${f.motion ? " (arm moving)" : ""}`;
  $("frames").dataset.seq = String(f.seq);
  try {
    const res = await fetch(`/api/sessions/${encodeURIComponent(frames.sessionId)}/frames/${f.seq}`,
      { headers: { Authorization: `Bearer ${token}` } });
    if (!res.ok) throw new Error(`${res.status} ${res.statusText}`);
    const blob = await res.blob();
    if (ticket !== frames.loading || frames.list[frames.index] !== f) return; // moved on
    if (frames.url) URL.revokeObjectURL(frames.url);
    frames.url = URL.createObjectURL(blob);
    const img = $("frames-image");
    img.src = frames.url;
    img.hidden = false;
    img.dataset.seq = String(f.seq);
  } catch (err) {
    $("frames-where").textContent = `Frame ${f.seq}: ${err.message}`;
  }
}

$("frames-load").addEventListener("click", loadFrames);
$("frames-prev").addEventListener("click", () => showFrame(frames.index - 1));
$("frames-next").addEventListener("click", () => showFrame(frames.index + 1));
$("frames-slider").addEventListener("input", (ev) => showFrame(Number(ev.target.value)));

/** The running plays (``lunaa play``): each can be watched, read-only, in the live view. */
function renderPlays() {
  $("plays-panel").hidden = plays.length === 0 && !live?.play;
  $("plays").replaceChildren(...plays.map((p) => el("tr", {
    class: live?.sessionId === p.session_id ? "selected" : "",
    dataset: { playId: p.session_id } },
  el("td", { class: "mono" }, el("button", {
    type: "button", class: "watch", title: "Watch this play (read-only)",
    onclick: () => watch(p.session_id, p),
  }, p.session_id)),
  el("td", { class: "mono" }, p.source_session), el("td", {}, p.protocol),
  el("td", {}, String(p.events)))));
  if (live?.play) { // the watched play ended: its view stays, said so
    const running = plays.some((p) => p.session_id === live.sessionId);
    live.setStatus(running ? "running" : "finished");
    $("live-play").textContent = `Play of recorded session ${live.play.source_session} ` +
      `(${live.play.protocol}), read-only: ${running ? "playing at the play's speed" :
        "the play has ended"}.`;
  }
}

function watch(sessionId, play = null) {
  if (live?.sessionId === sessionId) return;
  live?.close();
  resetFrames(sessionId);
  // a play is watched read-only: no tablet, no recorded frames (nothing records a play)
  $("live-play").hidden = play === null;
  $("live-tablet-line").hidden = play !== null;
  $("frames-title").hidden = play !== null;
  $("frames").hidden = play !== null;
  if (play !== null) $("live-kind").replaceChildren(el("span", { class: "badge-play" }, "play"));
  live = new LiveView(sessionId, token, {
    conn: (kind, text) => {
      $("conn").dataset.state = kind;
      $("conn").textContent = text;
    },
    // The session finished, or was started or paused elsewhere: its row and its buttons follow
    // now, not at the next poll (a finished session kept its Pause and Stop for up to 3 s).
    onStatus: (status) => {
      const s = sessions.find((x) => x.id === sessionId);
      if (s && s.status !== status) refresh();
    },
  });
  live.play = play;
  const s = sessions.find((x) => x.id === sessionId);
  if (s) live.setStatus(s.status);
  renderSessions();
  renderPlays();
}

$("login-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  enter($("token").value.trim());
});

$("logout").addEventListener("click", () => showLogin(""));

$("participant-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const code = $("participant-code").value.trim();
  try {
    const p = await api("POST", "/api/participants", { code });
    flash("participant-error", "");
    $("participant-code").value = "";
    await refresh();
    if (p?.id !== undefined) $("session-participant").value = String(p.id);
  } catch (err) {
    flash("participant-error", err.message);
  }
});

// The browser's own "Please match the requested format." does not say which format.
$("participant-code").addEventListener("input", (ev) => {
  const input = ev.currentTarget;
  input.setCustomValidity(input.validity.patternMismatch
    ? "Use letters, digits, - and _ only (at most 32 characters), e.g. P01." : "");
});

$("session-protocol").addEventListener("change", showProtocolInstructions);

$("session-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const body = {
    participant_id: Number($("session-participant").value),
    protocol: $("session-protocol").value,
    variant: $("session-variant").value.trim() || null,
    seed: Number($("session-seed").value || 0),
  };
  if (stations.length) body.station = $("session-station").value || null;
  try {
    const s = await api("POST", "/api/sessions", body);
    flash("session-error", "");
    await refresh();
    if (s?.id) watch(s.id);
  } catch (err) {
    flash("session-error", err.message);
  }
});

// A token handed over in the address fragment (#token=...) is taken once and then removed.
const fragment = new URLSearchParams(location.hash.slice(1));
if (fragment.get("token")) {
  token = fragment.get("token");
  history.replaceState(null, "", location.pathname + location.search);
}
if (token) enter(token);
else showLogin("");
