// Participant tablet: shows the robot's camera picture and its options as large buttons, and
// sends the tapped advice.
//
// The options of an advice request appear only once the camera frame of the same (episode,
// step) is decoded and on screen (the participant advises on what they see): response time
// (Eq. 4) runs from the options' onset to the input event's own timeStamp (the touch, or the
// click without one), on performance.now()'s clock: the onset is the buttons' paint (Element
// Timing) where the browser reports it, else the timestamp of the animation frame that inserted
// them; the page's epoch of the onset goes along as options_shown_at_ms (start of the face
// window, Eq. 5), with the timing fields of timing.js (docs/PROTOCOL.md "Timing of an
// advice"). A robot without a camera sends no frame: after
// hello.picture_wait_ms the options are shown without it, and the advice says which picture
// (if any) was on screen.
// A tap made while the connection is down is kept and sent again after reconnecting, until
// the server acknowledges it. The page never learns the experimenter token and has no control
// of the session: its frames to the server are "advice", "clock" (timing.js) and "ping".
//
// One `phase` says where the page is (document.body.dataset.phase mirrors it):
//   connecting -> waiting (no request: before the start, the robot moving or alone)
//   -> picture (a request waits for its picture) -> rendering -> choosing (options on screen)
//   -> sent | queued (tap sent / kept while offline) -> acked -> waiting ... -> over.
import { ReconnectingSocket, el, showImage, wsUrl } from "/static/common.js";
import { RULES } from "/pages/rules.js";
import { ClockSync, FrameMonitor, PaintWatch, clockResolution } from "/static/timing.js";
import { TabletSeat } from "/static/seat.js";

const $ = (id) => document.getElementById(id);
const joinCode = decodeURIComponent(location.pathname.replace(/\/+$/, "").split("/").pop() || "");
/** The study visit this run belongs to (`?visit=CODE`): its page takes over when the run ends. */
const visitParam = new URLSearchParams(location.search).get("visit") || "";
const visitCode = new RegExp(RULES.join_code_pattern).test(visitParam) ? visitParam : null;

const state = {
  phase: "connecting",
  hello: null,
  status: null,
  /** The advice request: {request_id, options:[{id,name}], episode, step, timeoutMs,
   *  shownPerf, shownWall, tapped, picture} */
  request: null,
  /** The request the current one replaced, until its action came: a request reaches the page
   *  live, an action once recorded (the recorder gathers up to 20 ms), so the action of the
   *  last question may come after the next question (its notice is still shown then). */
  replaced: null,
  /** The camera frame on screen once decoded: {episode, step, motion}. */
  picture: null,
  pictureSeq: 0,
  /** The latest camera frame received, shown or held back. */
  latestFrame: null,
  /** The advice frame not yet acknowledged by the server (survives reconnects). */
  unacked: null,
  names: new Map(),
  /** The latest episode heard of (requests, actions, camera frames), and its run's index. */
  episode: null,
  run: null,
  /** Number of the current connection (an advice is sent at most once per connection). */
  connId: 0,
  /** "tablet_in_use" / "tablet_moved" while another device holds this session's tablet. */
  seat: null,
  settling: false,
  settleTimer: null,
  pictureTimer: null,
  countdownTimer: null,
};

// --- timing (timing.js): frames painted, the options' paint, the clock offset ------------------
const frameMonitor = new FrameMonitor();
const RESOLUTION_MS = clockResolution();
const paints = new PaintWatch((requestId, paintedAt) => {
  const req = state.request;
  if (!req || req.request_id !== requestId || req.onsetFrame === undefined ||
      req.tapped !== undefined || req.repainted) return;
  req.onsetPaint = paintedAt;
  markOnset(req);
});
const clock = new ClockSync((frame) => socket.send(frame));

/** The onset in force: the paint if reported (and not before its frame), else the frame. */
function onsetOf(req) {
  if (req.onsetPaint !== undefined && req.onsetPaint >= req.onsetFrame) {
    return { at: req.onsetPaint, source: "paint" };
  }
  return { at: req.onsetFrame, source: "frame" };
}

/** #options carries the onset in force (page time), for tests and bench/bench_rt_precision.py. */
function markOnset(req) {
  const box = $("options");
  if (box.dataset.requestId !== req.request_id) return;
  const o = onsetOf(req);
  box.dataset.onsetMs = String(o.at);
  box.dataset.onsetSource = o.source;
}

/** The input's time: the pointerdown on the chosen button if it came after the onset (the
 *  touch itself; the click follows its release), else the click's own timeStamp. */
function inputOf(req, action, ev) {
  const down = req.down;
  if (down && down.action === action && down.at >= req.onsetFrame && down.at <= ev.timeStamp) {
    return { at: down.at, type: "pointerdown" };
  }
  return { at: ev.timeStamp, type: "click" };
}

/** The advice's timing fields (docs/PROTOCOL.md "Timing of an advice"). */
function timingFields(req, onset, input) {
  const est = clock.estimate();
  return {
    onset_source: onset.source,
    onset_frame_ms: req.onsetFrame,
    onset_paint_ms: req.onsetPaint ?? null,
    input_event_ms: input.at,
    input_event_type: input.type,
    page_time_origin_ms: performance.timeOrigin,
    frame_interval_ms: frameMonitor.interval(),
    frames_dropped: frameMonitor.dropped(req.onsetFrame),
    frames_dropped_after_onset: frameMonitor.dropped(req.onsetFrame, 0),
    clock_resolution_ms: RESOLUTION_MS,
    cross_origin_isolated: !!globalThis.crossOriginIsolated,
    clock_offset_ms: est?.offset_ms ?? null,
    clock_offset_bound_ms: est?.bound_ms ?? null,
    clock_drift_ppm: est?.drift_ppm ?? null,
    clock_samples: est?.samples ?? 0,
  };
}

const isOver = () => state.phase === "over";
const SHOWN = new Set(["rendering", "choosing", "sent", "queued", "acked"]);

function setPhase(phase) {
  state.phase = phase;
  document.body.dataset.phase = phase;
}

function setPrompt(text) {
  $("prompt").textContent = text;
}

function showNotice(text, kind) {
  const box = $("notice");
  box.textContent = text;
  box.dataset.kind = kind;
  box.hidden = false;
}

function clearNotice(...kinds) {
  const box = $("notice");
  if (!kinds.length || kinds.includes(box.dataset.kind)) {
    box.hidden = true;
    box.textContent = "";
    delete box.dataset.kind;
  }
}

/** Button text of an action, the server's words for its name (hello.labels): "GO-TO-BOX-1"
 *  -> "Go to the blue box"; the name itself when the server has none (its protocol is gone). */
function actionLabel(name) {
  return state.hello.labels.actions[name] ?? name;
}

function nameOf(action) {
  return state.names.get(action) ?? `action ${action}`;
}

// --- where the session is: object, run, instructions -----------------------------------------

function renderParagraphs(box, text) {
  box.replaceChildren();
  for (const para of String(text || "").split(/\n\s*\n/)) {
    if (para.trim()) box.append(el("p", {}, para.trim()));
  }
  box.hidden = !box.childElementCount;
}

/** The object being sorted and, at a run's start, that run's instructions. */
function atEpisode(episode) {
  if (typeof episode !== "number" || episode < 0) return;
  state.episode = episode;
  const shows = state.hello.episodes[episode]; // every frame that leads here follows hello
  const total = state.hello.episodes.length;
  let text = total ? `Object ${episode + 1} of ${total}` : `Object ${episode + 1}`;
  if (shows) text += `: ${shows}`;
  $("where").textContent = text;
  const runs = state.hello.runs;
  const r = runs.findIndex((run) => episode >= run.first_episode &&
    episode < run.first_episode + run.episodes);
  if (r >= 0 && r !== state.run) {
    state.run = r;
    renderParagraphs($("run-note"), runs[r].instructions);
  }
}

// --- the picture ---------------------------------------------------------------------------

function pictureOf(request) {
  const p = state.picture;
  return p && !p.motion && p.episode === request.episode && p.step === request.step;
}

function showPicture(f) {
  state.latestFrame = f;
  const req = state.request;
  // The options on screen keep their own picture; a later frame waits for the next request
  // (the next state's frame can come before the committed action that ends this request).
  if (req && SHOWN.has(state.phase) && req.picture &&
      (f.episode !== req.episode || f.step !== req.step)) return;
  const seq = ++state.pictureSeq;
  const img = $("camera");
  showImage(img, f); // the frame's Blob (a binary WebSocket frame), no base64
  img.decode().then(() => {
    if (seq !== state.pictureSeq) return; // a newer frame came meanwhile
    img.hidden = false;
    $("camera-placeholder").hidden = true;
    state.picture = { episode: f.episode, step: f.step, motion: !!f.motion };
    img.dataset.episode = String(f.episode);
    img.dataset.step = String(f.step);
    if (!isOver()) atEpisode(f.episode);
    if (state.phase === "picture" && state.request && pictureOf(state.request)) {
      renderOptions(state.request);
    }
  }, () => { /* a frame replaced before it decoded, or a broken one: wait for the next */ });
}

// --- options -------------------------------------------------------------------------------

function awaitPicture(request) {
  clearTimeout(state.pictureTimer);
  if (pictureOf(request)) {
    renderOptions(request);
    return;
  }
  setPhase("picture");
  setPrompt("The robot is looking\u2026");
  const f = state.latestFrame; // held back while the previous options were on screen
  if (f && !f.motion && f.episode === request.episode && f.step === request.step) showPicture(f);
  state.pictureTimer = setTimeout(() => {
    if (state.request === request && state.phase === "picture") renderOptions(request);
  }, state.hello.picture_wait_ms);
}

function renderOptions(request) {
  clearTimeout(state.pictureTimer);
  const box = $("options");
  box.dataset.requestId = request.request_id;
  delete box.dataset.onsetMs;
  delete box.dataset.onsetSource;
  const buttons = request.options.map((opt) =>
    el("button", {
      type: "button",
      class: "option",
      "aria-pressed": "false",
      dataset: { action: opt.name, actionId: String(opt.id) },
      disabled: true,
      onpointerdown: (ev) => { request.down = { action: opt.id, at: ev.timeStamp }; },
      onclick: (ev) => tap(request, opt.id, ev),
    }, actionLabel(opt.name)));
  paints.watch(request.request_id, buttons);
  box.replaceChildren(...buttons);
  const paused = state.status === "paused";
  setPrompt(paused ? "Paused. Please wait." : "What should the robot do?");
  setPhase("rendering");
  // The options count as shown once the browser is about to paint the frame holding them.
  requestAnimationFrame((frameAt) => {
    if (state.request !== request) return;
    request.shownPerf = frameAt; // the frame that paints them (the paint itself may follow)
    request.onsetFrame = frameAt;
    request.shownWall = performance.timeOrigin + frameAt;
    markOnset(request);
    request.picture = pictureOf(request) ? { ...state.picture } : state.picture;
    box.dataset.pictureEpisode = String(request.picture?.episode ?? "");
    box.dataset.pictureStep = String(request.picture?.step ?? "");
    if (state.status === "paused") request.pausedAt = Date.now();
    for (const b of buttons) b.disabled = state.status === "paused";
    setPhase("choosing");
    startCountdown(request);
  });
}

function clearOptions(message) {
  const box = $("options");
  box.replaceChildren();
  delete box.dataset.requestId;
  delete box.dataset.onsetMs;
  delete box.dataset.onsetSource;
  paints.forget();
  stopCountdown();
  if (message) setPrompt(message);
}

function markTapped(action) {
  for (const b of $("options").querySelectorAll("button.option")) {
    b.disabled = true;
    const chosen = Number(b.dataset.actionId) === action;
    b.classList.toggle("chosen", chosen);
    b.setAttribute("aria-pressed", String(chosen));
  }
}

// --- time pressure: the protocol's timeout, counted down over its last countdown_ms ----------

function startCountdown(request) {
  stopCountdown();
  const timeout = Number(request.timeoutMs);
  if (!(timeout > 0)) return; // advice is awaited: no countdown, no pressure
  const from = state.hello.countdown_ms ?? timeout; // null: the whole timeout
  const tick = () => {
    if (state.request !== request || request.tapped !== undefined ||
        state.status !== "running" || state.phase !== "choosing") {
      $("countdown").hidden = true;
      return;
    }
    const left = timeout - (performance.now() - request.shownPerf);
    const box = $("countdown");
    box.hidden = left > from;
    box.textContent = `The robot goes on by itself in ${Math.max(0, Math.ceil(left / 1000))} s.`;
  };
  tick();
  state.countdownTimer = setInterval(tick, 250);
}

function stopCountdown() {
  clearInterval(state.countdownTimer);
  state.countdownTimer = null;
  $("countdown").hidden = true;
}

// --- advice --------------------------------------------------------------------------------

function tap(request, action, ev) {
  if (state.request !== request || request.tapped !== undefined) return;
  if (request.shownPerf === undefined || state.status === "paused" || isOver()) return;
  const onset = onsetOf(request);
  const input = inputOf(request, action, ev);
  const responseTime = input.at - onset.at;
  request.tapped = action;
  markTapped(action);
  stopCountdown();
  clearNotice("rejected", "timeout", "error");
  clearFeedback();
  state.unacked = {
    type: "advice",
    request_id: request.request_id,
    action,
    response_time_ms: Math.max(0, responseTime),
    options_shown_at_ms: performance.timeOrigin + onset.at,
    ...timingFields(request, onset, input),
  };
  if (request.picture) {
    state.unacked.picture_episode = request.picture.episode;
    state.unacked.picture_step = request.picture.step;
  }
  sendUnacked();
}

function sendUnacked() {
  const frame = state.unacked;
  if (!frame) return;
  const said = `You said: ${actionLabel(nameOf(frame.action))}.`;
  if (frame.sentOn === state.connId && socket.open) return; // at most once per connection
  const { sentOn, ...wire } = frame;
  wire.client_sent_at_ms = Date.now();
  if (socket.send(wire)) {
    frame.sentOn = state.connId;
    setPrompt(`${said} Sending\u2026`);
    setPhase("sent");
  } else {
    setPrompt(`${said} It will be sent as soon as the connection is back.`);
    setPhase("queued");
  }
}

function acked(action) {
  setPrompt(`You said: ${actionLabel(nameOf(action))}. The robot is deciding\u2026`);
  setPhase("acked");
}

/** After a reconnect the server repeats the pending request, if any, right after "hello".
 *  Our unacknowledged advice is sent again only if its request is still the pending one;
 *  otherwise the server already recorded it (or the robot went ahead without it). */
function settleAfterHello(frame) {
  if (!state.settling) return;
  state.settling = false;
  clearTimeout(state.settleTimer);
  const u = state.unacked;
  if (!u) return;
  if (frame && frame.type === "advice_request" && frame.request_id === u.request_id) return;
  state.unacked = null;
  acked(u.action);
}

// --- frames from the server ------------------------------------------------------------------

/** What the participant reads for an error frame's code; the details are for the experimenter. */
const PLAIN_ERRORS = {
  not_pending: "That answer came after the robot had already moved on. Please answer the " +
    "current question.",
  not_running: "The robot is not waiting for advice right now.",
  not_an_option: "That choice is not possible right now. Please choose one of the buttons.",
  default: "Something went wrong on this tablet. Please tell the experimenter.",
  tablet_in_use: "This session is open on another tablet. If this tablet should be used " +
    "instead, please ask the experimenter to press \u201cMove tablet\u201d.",
  tablet_moved: "This session has been moved to another tablet. You can put this one away.",
};

/** This tab's id (random, kept by a reload): the server gives each session's tablet to one
 *  id, so a second tab of the same browser is a second tablet (web_tablet/seat.js). A
 *  duplicated tab that finds its copied id live elsewhere reconnects with its own. */
const seat = new TabletSeat(() => {
  if (socket.ws) socket.drop(socket.ws, { code: 4999, reason: "new seat id" });
});

const handlers = {
  hello(f) {
    state.hello = f;
    $("station").hidden = !f.station; // the booth this tablet belongs to, in a lab with several
    $("station").textContent = f.station ? `Station ${f.station}` : "";
    if (state.seat) clearNotice("error");
    state.seat = null; // this device holds the tablet (again)
    renderParagraphs($("instructions"), f.instructions);
    setStatus(f.status);
    if (state.unacked) {
      state.settling = true;
      state.settleTimer = setTimeout(() => settleAfterHello(null), 1500);
    }
  },

  advice_request(f) {
    const options = f.options; // [{id, name}] (services/study_server/frames.py TabletView)
    for (const o of options) state.names.set(o.id, o.name);
    const current = state.request;
    if (current && current.request_id === f.request_id) {
      // The server repeats the pending request after a reconnect: keep the original timing,
      // and send the tap made while we were away.
      if (current.tapped !== undefined && state.unacked?.request_id === f.request_id) sendUnacked();
      return;
    }
    if (state.unacked && state.unacked.request_id !== f.request_id) state.unacked = null;
    state.replaced = current; // its action may still come (an action comes once recorded)
    state.request = {
      request_id: f.request_id, options, episode: f.episode, step: f.step,
      timeoutMs: f.timeout_ms,
    };
    // An error was about an earlier question; a rejection or timeout notice stays into this
    // one (it tells what happened to the last advice) until the next tap.
    clearNotice("error");
    atEpisode(state.request.episode);
    awaitPicture(state.request);
  },

  ack(f) {
    if (state.unacked && state.unacked.request_id === f.request_id) {
      const action = state.unacked.action;
      state.unacked = null;
      acked(action);
    }
  },

  action(f) {
    const forPending = state.request && f.request_id && state.request.request_id === f.request_id;
    // The action of the question before the one on screen (it came after the next question):
    // its notice is shown as if it had come first, unless the new question was tapped already.
    const forReplaced = !forPending && f.request_id && state.replaced?.request_id === f.request_id
      && state.request?.tapped === undefined;
    const asked = forPending ? state.request : forReplaced ? state.replaced : null;
    if (forReplaced || forPending) state.replaced = null;
    const advised = f.advised_action ?? asked?.tapped;
    if (f.rejected && advised !== undefined && advised !== f.action) {
      const said = `\u201c${actionLabel(nameOf(advised))}\u201d`;
      const did = `\u201c${actionLabel(nameOf(f.action))}\u201d`;
      showNotice(`The robot did not follow your advice. You said ${said}; it chose ${did} ` +
        "instead.", "rejected");
    } else if (asked && f.advice_timed_out && asked.tapped === undefined) {
      // Shown while the robot moves and into the next question, as a rejection is; cleared
      // by the next tap (and at the session's end).
      showNotice("You had not answered yet, so the robot went ahead on its own.", "timeout");
    }
    if (forPending) {
      if (state.unacked && state.unacked.request_id === f.request_id) state.unacked = null;
      state.request = null;
      clearOptions("The robot is moving\u2026");
      setPhase("waiting");
    }
    atEpisode(f.episode); // the run's own note first: the prompt does not say it again
    if (!forPending && !f.request_id && !state.request && !isOver()) {
      setPrompt($("run-note").hidden ? "The robot carries on by itself now. Please watch." : "");
      setPhase("waiting");
    }
  },

  episode(f) { // sent only when the protocol gives feedback and this episode showed it
    const n = Number(f.episode) + 1;
    const ret = f.return;
    let text;
    if (f.success === true) text = `Object ${n}: sorted into the right box.`;
    else if (f.success === false) text = `Object ${n}: sorted into the wrong box.`;
    else text = `Object ${n} finished.`;
    if (typeof ret === "number") text += ` Points: ${ret > 0 ? "+" : ""}${ret}`;
    const box = $("feedback");
    box.textContent = text;
    box.dataset.success = String(f.success);
    box.hidden = false;
  },

  camera(f) {
    showPicture(f);
  },

  status(f) {
    setStatus(f.status);
  },

  error(f) {
    // Decided on f.code (services/study_server/frames.py ErrorCode), never on the text; the
    // detail goes to the console and the server's log, the participant reads a plain sentence.
    console.warn("server refused a frame:", f.code, f.detail);
    if (f.code === "tablet_in_use" || f.code === "tablet_moved") {
      state.seat = f.code; // the close that follows says so instead of "not valid"
      clearOptions(PLAIN_ERRORS[f.code]);
      setPhase("waiting");
      return;
    }
    const u = state.unacked;
    const mine = u && f.request_id === u.request_id;
    if (mine && f.code === "not_recorded") {
      // Not recorded in time on the server's side: try once more on this connection.
      u.sentOn = undefined;
      sendUnacked();
      return;
    }
    if (mine && f.code === "not_sent") {
      u.sentOn = undefined;
      setTimeout(sendUnacked, 1000);
      return;
    }
    if (mine && f.code === "already_recording") return; // its ack follows
    if (mine) state.unacked = null;
    showNotice(PLAIN_ERRORS[f.code] ?? PLAIN_ERRORS.default, "error");
  },
};

function clearFeedback() {
  $("feedback").hidden = true;
}

function setStatus(status) {
  state.status = status;
  document.body.dataset.status = status || "";
  if (status === "paused") {
    if (state.request && state.request.tapped === undefined) state.request.pausedAt = Date.now();
    for (const b of $("options").querySelectorAll("button.option")) b.disabled = true;
    $("countdown").hidden = true;
    setPrompt("Paused. Please wait.");
  } else if (state.hello.final_statuses.includes(status)) { // the server's FINAL_STATUSES
    state.request = null;
    state.replaced = null;
    state.unacked = null;
    clearTimeout(state.pictureTimer);
    clearNotice("rejected", "timeout");
    $("run-note").hidden = true; // "please watch" and the like are about a run now over
    clearOptions(visitCode ? "This part is over. Thank you!" :
      "The session is over. Thank you for your help!");
    setPhase("over");
    if (visitCode) location.replace(`/visit/${visitCode}`); // the visit's next step
  } else if (status === "running") {
    if (state.run === null) {
      // Read before the start; folded away (one tap opens them) so the options stay in view.
      $("instructions-box").open = false;
      atEpisode(state.episode ?? 0); // the first run's instructions
    }
    const req = state.request;
    if (req && req.tapped === undefined && req.shownPerf !== undefined &&
        req.pausedAt !== undefined) {
      // Options given back after a pause: the response time starts again from here.
      delete req.pausedAt;
      setPrompt("What should the robot do?");
      requestAnimationFrame((frameAt) => {
        if (state.request !== req || state.status !== "running") return;
        req.shownPerf = frameAt;
        req.onsetFrame = frameAt; // shown again: this frame is the onset (no new paint to see)
        req.onsetPaint = undefined;
        req.repainted = true;
        req.shownWall = performance.timeOrigin + frameAt;
        markOnset(req);
        for (const b of $("options").querySelectorAll("button.option")) b.disabled = false;
        startCountdown(req);
      });
    } else if (!req && state.phase === "connecting") {
      setPrompt("Waiting for the robot\u2026");
      setPhase("waiting");
    }
  } else if (status === "created") {
    setPrompt("Waiting for the experimenter to start\u2026");
    if (state.phase === "connecting") setPhase("waiting");
  }
}

// --- connection ------------------------------------------------------------------------------

function setConn(kind, text) {
  const c = $("conn");
  c.dataset.state = kind;
  c.textContent = text;
}

const socket = new ReconnectingSocket(
  () => wsUrl(`/ws/tablet/${encodeURIComponent(joinCode)}?device=${seat.id}`), {
  onopen() {
    state.connId += 1;
    clock.onOpen();
    $("conn").dataset.connections = String(state.connId);
    setConn("online", "Connected");
  },
  onmessage(frame) {
    // The pending request, if any, follows hello (after the latest picture).
    if (!["hello", "camera", "pong", "clock"].includes(frame?.type)) settleAfterHello(frame);
    if (frame?.type === "clock") {
      clock.onReply(frame);
      return;
    }
    const handler = handlers[frame?.type];
    if (handler) handler(frame);
    else if (frame?.type !== "pong") console.warn("unknown frame", frame);
  },
  onclose(ev, retryMs) {
    if (state.seat === "tablet_in_use" && retryMs !== null) {
      setConn("offline", "Open on another tablet");
      return; // tries again: the experimenter may move the tablet here
    }
    if (state.seat === "tablet_moved") {
      setConn("dead", "Moved to another tablet");
      return;
    }
    if (retryMs === null) {
      if (!isOver() && visitCode) {
        location.replace(`/visit/${visitCode}`); // a visit's run that has ended meanwhile
        return;
      }
      if (!isOver()) {
        setConn("dead", "Disconnected");
        showNotice("This tablet link is not valid (any more). Please ask the experimenter.",
          "error");
      } else setConn("dead", "Finished");
      return;
    }
    setConn("offline", `Connection lost, retrying in ${Math.ceil(retryMs / 1000)} s\u2026`);
  },
  // The server's close codes that mean "do not try again" (the tablet moved to another
  // device, a refusal); another device holding the session is tried again: it may move here.
  giveUp: (ev) => isOver() || RULES.give_up_close_codes.includes(ev.code),
}, { pingMs: 10000 });

window.addEventListener("online", () => socket.kick());
if (!joinCode) showNotice("This page needs a join code in its address.", "error");
