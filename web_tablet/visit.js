// The participant's visit on the tablet: one step at a time, as the server says
// (GET /api/visit/{code}, docs/STUDY_SERVER.md "Studies"):
//   consent -> questionnaire(s) -> run (instructions, Begin, then today's session page at
//   /tablet/{session code}?visit={code}, which comes back here when the run ends) -> break
//   ("please wait for the experimenter" until the experimenter continues) -> ... -> end.
// All state is on the server: a reload or a dropped connection shows the same step again
// (answers typed but not yet sent are kept in this tab's sessionStorage). Nothing is sent
// before consent is given but the consent itself; a refusal ends the visit.
// document.body.dataset.stepState mirrors the server's step_state (the tests wait on it).
import { el } from "/static/common.js";

const $ = (id) => document.getElementById(id);
const code = decodeURIComponent(location.pathname.replace(/\/+$/, "").split("/").pop() || "");
const API = `/api/visit/${encodeURIComponent(code)}`;
const POLL_MS = 2000;

let view = null;
let pollTimer = null;
let failures = 0;
let busy = false;

/** A refused request: ``code`` is the server's reason (ApiErrorCode), ``items`` the 422's
 *  per-item messages {item id: text}. */
class VisitError extends Error {
  constructor(status, body) {
    const d = body?.detail;
    super(typeof d === "string" ? d : `${status}`);
    this.status = status;
    this.code = body?.code ?? "error";
    this.items = {};
    if (Array.isArray(d)) {
      for (const e of d) {
        const loc = e.loc || [];
        const item = loc[loc.length - 1];
        if (typeof item === "string") this.items[item] = e.msg;
      }
    }
  }
}

async function call(method, body) {
  const path = method === "GET" ? API : `${API}/${body.kind}`;
  const res = await fetch(path, {
    method,
    headers: body ? { "Content-Type": "application/json" } : {},
    body: body ? JSON.stringify(body.data) : undefined,
    cache: "no-store",
  });
  let data = null;
  try {
    data = await res.json();
  } catch {
    data = null;
  }
  if (!res.ok) throw new VisitError(res.status, data);
  return data;
}

function setConn(kind, text) {
  $("conn").dataset.state = kind;
  $("conn").textContent = text;
}

function showError(text) {
  $("step-error").textContent = text || "";
  $("step-error").hidden = !text;
}

function paragraphs(text) {
  return String(text || "").split(/\n\s*\n/).map((p) => p.trim()).filter(Boolean)
    .map((p) => el("p", {}, p.replace(/\s*\n\s*/g, " ")));
}

function schedule(ms) {
  clearTimeout(pollTimer);
  pollTimer = setTimeout(load, ms);
}

/** Ask the server where the visit is, and show it. */
async function load() {
  clearTimeout(pollTimer);
  let next;
  try {
    next = await call("GET");
  } catch (err) {
    if (err instanceof VisitError && err.status === 404) {
      setConn("dead", "Not found");
      render({ ended_text: "There is no visit at this address. Please ask the experimenter." });
      return;
    }
    failures += 1;
    setConn("offline", "Connection lost, retrying\u2026");
    schedule(Math.min(10000, 500 * 2 ** Math.min(failures, 5)));
    return;
  }
  failures = 0;
  setConn("online", "Connected");
  show(next);
}

/** Show ``next`` unless it is the step already on screen (a poll must not wipe a form). */
function show(next) {
  const same = view && next && view.step_index === next.step_index &&
    view.step_state === next.step_state && view.status === next.status &&
    !next.ended_text && !next.waits;
  view = next;
  if (!same) render(next);
  if (next.waits) schedule(POLL_MS); // waits for the experimenter: asks the server again
}

function render(v) {
  showError("");
  const body = $("step-body");
  const actions = $("step-actions");
  body.replaceChildren();
  actions.replaceChildren();
  if (v.study_title) {
    $("study-title").textContent = v.study_title;
    document.title = v.study_title;
  }
  const progress = $("progress");
  progress.hidden = !(v.steps > 0 && v.step);
  if (v.step) progress.textContent = `Step ${v.step_index + 1} of ${v.steps}`;
  if (v.ended_text || !v.step) {
    document.body.dataset.stepState = "ended";
    $("step-title").textContent = "Thank you";
    body.append(...paragraphs(v.ended_text || "This visit has ended."));
    return;
  }
  document.body.dataset.stepState = v.step_state;
  document.body.dataset.stepKind = v.step.kind;
  $("step-title").textContent = v.step.title || "";
  const kind = v.step.kind;
  if (kind === "consent") renderConsent(v);
  else if (kind === "questionnaire") renderQuestionnaire(v);
  else if (kind === "run") renderRun(v);
  else if (kind === "break") renderWait(v.step.break.text);
  else if (kind === "end") body.append(...paragraphs(v.step.end.text));
  $("card").focus?.();
}

function renderWait(text) {
  $("step-body").append(el("p", { class: "visit-wait", role: "status" },
    text || "Please wait for the experimenter."));
}

// --- consent ---------------------------------------------------------------------------------

function renderConsent(v) {
  const c = v.step.consent;
  const body = $("step-body");
  if (c.title) $("step-title").textContent = c.title;
  if (c.template) {
    body.append(el("p", { class: "visit-template" }, "Template text: the lab has not yet " +
      "replaced it with its own approved consent text."));
  }
  body.append(el("div", { class: "consent-text", tabindex: "0", role: "document",
    "aria-label": "Consent text" }, ...paragraphs(c.text)));
  const agree = el("button", { type: "button", class: "option", id: "consent-agree",
    onclick: () => consent(v, true) }, "I agree");
  const refuse = el("button", { type: "button", class: "option secondary", id: "consent-refuse",
    onclick: () => confirmRefusal(v) }, "I do not agree");
  $("step-actions").replaceChildren(agree, refuse);
}

/** A refusal ends the visit: asked once more, on the page (no browser dialog). */
function confirmRefusal(v) {
  $("step-actions").replaceChildren(
    el("p", { class: "prompt", id: "refuse-question" }, "You do not want to take part. Nothing " +
      "about you has been recorded. End the visit here?"),
    el("button", { type: "button", class: "option secondary", id: "consent-refuse-confirm",
      onclick: () => consent(v, false) }, "Yes, end the visit"),
    el("button", { type: "button", class: "option", id: "consent-back",
      onclick: () => render(v) }, "Back to the text"));
}

async function consent(v, given) {
  await send({ kind: "consent", data: { step_index: v.step_index,
    version: v.step.consent.version, given } });
}

// --- questionnaires --------------------------------------------------------------------------

const draftKey = (v) => `lunaa-visit-${code}-${v.step_index}`;

function loadDraft(v) {
  try {
    return JSON.parse(sessionStorage.getItem(draftKey(v)) || "{}") || {};
  } catch {
    return {};
  }
}

function saveDraft(v, answers) {
  try {
    sessionStorage.setItem(draftKey(v), JSON.stringify(answers));
  } catch {
    /* storage blocked: a reload asks again */
  }
}

function itemField(item, draft) {
  const name = `q-${item.id}`;
  const legendId = `${name}-prompt`;
  const errId = `${name}-error`;
  const legend = el("legend", { id: legendId }, item.prompt,
    item.required ? el("span", { class: "required" }, " (required)") : el("span",
      { class: "muted" }, " (optional)"));
  const box = el("fieldset", { class: "q-item", dataset: { item: item.id, type: item.type },
    "aria-describedby": errId }, legend);
  const choice = (type, opt, checked) => el("label", { class: "q-choice" },
    el("input", { type, name, value: String(opt.value), checked: checked || undefined,
      required: type === "radio" && item.required ? true : undefined }),
    el("span", {}, opt.label));
  const value = draft[item.id];
  if (item.type === "single") {
    box.append(el("div", { class: "q-choices" }, item.options.map((o) =>
      choice("radio", o, value === o.value))));
  } else if (item.type === "multiple") {
    const chosen = new Set(Array.isArray(value) ? value : []);
    box.append(el("div", { class: "q-choices" }, item.options.map((o) =>
      choice("checkbox", o, chosen.has(o.value)))));
  } else if (item.type === "likert") {
    const anchors = item.anchors;
    const opts = Array.from({ length: item.points }, (_, i) => ({ value: i + 1,
      label: anchors[String(i + 1)] ? `${i + 1} \u2013 ${anchors[String(i + 1)]}` : String(i + 1) }));
    box.classList.add("q-likert");
    box.append(el("div", { class: "q-choices q-scale" }, opts.map((o) =>
      choice("radio", o, Number(value) === o.value))));
  } else if (item.type === "number") {
    const unit = item.unit ? ` (${item.unit})` : "";
    box.append(el("label", { class: "q-field" },
      el("span", { class: "muted" }, `A number from ${item.min} to ${item.max}${unit}`),
      el("input", { type: "number", name, inputmode: item.integer ? "numeric" : "decimal",
        min: item.min, max: item.max, step: item.integer ? 1 : "any",
        value: value ?? undefined, required: item.required || undefined,
        "aria-labelledby": legendId })));
  } else {
    box.append(el("label", { class: "q-field" },
      el("input", { type: "text", name, maxlength: item.max_length,
        value: value ?? undefined, required: item.required || undefined, autocomplete: "off",
        "aria-labelledby": legendId })));
  }
  box.append(el("p", { class: "error q-error", id: errId, role: "alert" }));
  return box;
}

/** The form's answers, by the item types (omitted: left empty). */
function collect(form, items) {
  const out = {};
  for (const item of items) {
    const name = `q-${item.id}`;
    if (item.type === "multiple") {
      const values = [...form.querySelectorAll(`input[name="${name}"]:checked`)].map((i) => i.value);
      if (values.length) out[item.id] = values;
    } else if (item.type === "single" || item.type === "likert") {
      const picked = form.querySelector(`input[name="${name}"]:checked`);
      if (picked) out[item.id] = item.type === "likert" ? Number(picked.value) : picked.value;
    } else {
      const input = form.querySelector(`input[name="${name}"]`);
      const raw = input?.value.trim() ?? "";
      if (raw !== "") out[item.id] = item.type === "number" ? Number(raw) : raw;
    }
  }
  return out;
}

/** What is wrong with an answer before it goes out ("" if nothing); the server checks too. */
function problem(item, value) {
  if (value === undefined) return item.required ? "Please answer this question." : "";
  if (item.type === "number") {
    if (!Number.isFinite(value)) return "Please give a number.";
    if (item.integer && !Number.isInteger(value)) return "Please give a whole number.";
    if (value < item.min) return `At least ${item.min}, please.`;
    if (value > item.max) return `At most ${item.max}, please.`;
  }
  if (item.type === "multiple") {
    if (item.min_choices && value.length < item.min_choices) {
      return `Please choose at least ${item.min_choices}.`;
    }
    if (item.max_choices && value.length > item.max_choices) {
      return `Please choose at most ${item.max_choices}.`;
    }
  }
  return "";
}

function markItems(form, messages) {
  let first = null;
  for (const box of form.querySelectorAll("fieldset.q-item")) {
    const msg = messages[box.dataset.item] || "";
    box.querySelector(".q-error").textContent = msg;
    box.classList.toggle("invalid", !!msg);
    if (msg && !first) first = box;
  }
  if (first) {
    first.scrollIntoView({ block: "center" });
    first.querySelector("input")?.focus();
  }
  return !first;
}

function renderQuestionnaire(v) {
  const q = v.step.questionnaire;
  if (q.title) $("step-title").textContent = q.title;
  const draft = loadDraft(v);
  const form = el("form", { id: "questionnaire", class: "questionnaire", novalidate: true });
  if (q.intro) form.append(...paragraphs(q.intro));
  for (const item of q.items) form.append(itemField(item, draft));
  form.append(el("div", { class: "visit-actions" },
    el("button", { type: "submit", class: "option", id: "questionnaire-submit" }, "Continue")));
  form.addEventListener("input", () => saveDraft(v, collect(form, q.items)));
  form.addEventListener("change", () => saveDraft(v, collect(form, q.items)));
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const answers = collect(form, q.items);
    const messages = {};
    for (const item of q.items) {
      const msg = problem(item, answers[item.id]);
      if (msg) messages[item.id] = msg;
    }
    if (!markItems(form, messages)) return;
    const ok = await send({ kind: "answers", data: { step_index: v.step_index, answers } }, form);
    if (ok) {
      try {
        sessionStorage.removeItem(draftKey(v));
      } catch {
        /* nothing kept */
      }
    }
  });
  $("step-body").append(form);
}

// --- runs ------------------------------------------------------------------------------------

let leaving = false;

/** Go to a run's page once: a second location.replace (the view rendered again by the answer
 * of Begin, or by a poll, while the first navigation is under way) would abort the first. */
function goToRun(path) {
  if (leaving) return;
  leaving = true;
  location.replace(path);
}

function renderRun(v) {
  const run = v.step.run;
  const session = run.session;
  $("step-title").textContent = run.title;
  if (session?.active) { // running or paused (the server's ACTIVE_STATUSES)
    goToRun(session.tablet_path); // the run is under way: its page
    return;
  }
  // (a session "created" but not started: the experimenter continued an interrupted run; the
  // participant's Begin starts it)
  if (v.step_state === "interrupted") {
    renderWait("This part was interrupted. Please wait for the experimenter.");
    return;
  }
  $("step-body").append(el("div", { class: "instructions" }, ...paragraphs(run.instructions)));
  $("step-actions").append(el("button", { type: "button", class: "option", id: "run-begin",
    onclick: () => begin(v) }, "Begin"));
}

async function begin(v) {
  const next = await send({ kind: "run", data: { step_index: v.step_index } });
  const path = view?.step?.run?.session?.tablet_path;
  if (next === true && path && view.step_index === v.step_index) {
    goToRun(path); // started (or starting): the run's page
  } else if (next === "refused") {
    renderWait("The robot is not ready yet. Please wait for the experimenter.");
    schedule(POLL_MS);
  }
}

// --- sending ---------------------------------------------------------------------------------

/** POST ``req``; show the answer. True if accepted; "refused" for a busy station. */
async function send(req, form) {
  if (busy) return false; // one request per tap, however fast the taps
  busy = true;
  for (const b of document.querySelectorAll("#card button")) b.disabled = true;
  try {
    const next = await call("POST", req);
    setConn("online", "Connected");
    show(next);
    return true;
  } catch (err) {
    if (!(err instanceof VisitError)) {
      setConn("offline", "Connection lost");
      showError("The tablet lost its connection. Please try again in a moment.");
      return false;
    }
    if (err.code === "step_conflict") { // another page moved on: show where the visit is
      await load();
      return false;
    }
    if (err.code === "station_refused") return "refused";
    if (form && Object.keys(err.items).length) {
      markItems(form, err.items);
      return false;
    }
    showError("Something went wrong on this tablet. Please tell the experimenter.");
    console.warn("visit request refused:", err.status, err.code, err.message);
    return false;
  } finally {
    busy = false;
    for (const b of document.querySelectorAll("#card button")) b.disabled = false;
  }
}

window.addEventListener("online", load);
window.addEventListener("pageshow", (ev) => {
  if (ev.persisted) {
    leaving = false; // back from the history cache: this page is shown again
    load();
  }
});
load(); // the server serves this page for a visit's join code only
