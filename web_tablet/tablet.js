// Participant tablet: shows the robot's options as large buttons and sends the tapped advice.
//
// Response time (Eq. 4) runs from the moment every option is on screen (first animation frame
// after the buttons are inserted) to the tap, both read from performance.now(); the wall clock
// of the first moment goes along as options_shown_at_ms (start of the face window, Eq. 5).
// A tap made while the connection is down is kept and sent again after reconnecting, until
// the server acknowledges it. The page never learns the experimenter token and has no control
// of the session: its only frame to the server is "advice".
import { ReconnectingSocket, actionLabel as plainLabel, el, imageSrc, wsUrl } from "/static/common.js";

const $ = (id) => document.getElementById(id);
const joinCode = decodeURIComponent(location.pathname.replace(/\/+$/, "").split("/").pop() || "");

const state = {
  hello: null,
  status: null,
  /** The advice request on screen: {request_id, options:[{id,name}], shownPerf, shownWall, tapped} */
  request: null,
  /** The advice frame not yet acknowledged by the server (survives reconnects). */
  unacked: null,
  names: new Map(),
  over: false,
  /** Number of the current connection (an advice is sent at most once per connection). */
  connId: 0,
  settling: false,
  settleTimer: null,
};

function setPhase(phase) {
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

function clearNotice(kind) {
  const box = $("notice");
  if (!kind || box.dataset.kind === kind) {
    box.hidden = true;
    box.textContent = "";
    delete box.dataset.kind;
  }
}

/** Button text of an action; a box is named by its label when the server sends the boxes
 *  (hello.boxes = [{id, label}]): "GO-TO-BOX-1" -> "Go to the blue box". */
function actionLabel(name) {
  const m = /^GO-TO-BOX-(\d+)$/.exec(String(name));
  const box = m && (state.hello?.boxes || []).find((b) => String(b.id) === m[1]);
  return box?.label ? `Go to the ${box.label} box` : plainLabel(name);
}

function nameOf(action) {
  return state.names.get(action) ?? `action ${action}`;
}

// --- rendering -------------------------------------------------------------------------------

function renderInstructions(text) {
  const box = $("instructions");
  box.replaceChildren();
  for (const para of String(text || "").split(/\n\s*\n/)) {
    if (para.trim()) box.append(el("p", {}, para.trim()));
  }
}

function renderOptions(request) {
  const box = $("options");
  box.dataset.requestId = request.request_id;
  const paused = state.status === "paused";
  const buttons = request.options.map((opt) =>
    el("button", {
      type: "button",
      class: "option",
      dataset: { action: opt.name, actionId: String(opt.id) },
      disabled: true,
      onclick: () => tap(request, opt.id),
    }, actionLabel(opt.name)));
  box.replaceChildren(...buttons);
  setPrompt(paused ? "Paused. Please wait." : "What should the robot do?");
  setPhase("rendering");
  // The options count as shown once the browser is about to paint the frame holding them.
  requestAnimationFrame(() => {
    if (state.request !== request) return;
    request.shownPerf = performance.now();
    request.shownWall = Date.now();
    if (state.status === "paused") request.pausedAt = Date.now();
    for (const b of buttons) b.disabled = state.status === "paused";
    setPhase("choosing");
  });
}

function clearOptions(message) {
  const box = $("options");
  box.replaceChildren();
  delete box.dataset.requestId;
  if (message) setPrompt(message);
}

function markTapped(action) {
  for (const b of $("options").querySelectorAll("button.option")) {
    b.disabled = true;
    if (Number(b.dataset.actionId) === action) b.classList.add("chosen");
  }
}

// --- advice ----------------------------------------------------------------------------------

function tap(request, action) {
  if (state.request !== request || request.tapped !== undefined) return;
  if (request.shownPerf === undefined || state.status === "paused" || state.over) return;
  const responseTime = performance.now() - request.shownPerf;
  request.tapped = action;
  markTapped(action);
  clearNotice("rejected");
  clearFeedback();
  state.unacked = {
    type: "advice",
    request_id: request.request_id,
    action,
    response_time_ms: Math.max(0, responseTime),
    options_shown_at_ms: request.shownWall,
  };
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
  setPrompt(`You said: ${actionLabel(nameOf(u.action))}. The robot is deciding\u2026`);
  setPhase("acked");
}

// --- frames from the server ------------------------------------------------------------------

/** What the participant reads for an error frame's code; the details are for the experimenter. */
const PLAIN_ERRORS = {
  not_pending: "That answer came after the robot had already moved on. Please answer the " +
    "current question.",
  not_running: "The robot is not waiting for advice right now.",
  not_an_option: "That choice is not possible right now. Please choose one of the buttons.",
  default: "Something went wrong on this tablet. Please tell the experimenter.",
};

const handlers = {
  hello(f) {
    state.hello = f;
    renderInstructions(f.instructions);
    setStatus(f.status);
    if (state.unacked) {
      state.settling = true;
      state.settleTimer = setTimeout(() => settleAfterHello(null), 1500);
    }
  },

  advice_request(f) {
    const options = (f.options || []).map((o) =>
      typeof o === "object" ? { id: Number(o.id), name: String(o.name) } : { id: Number(o), name: "" });
    for (const o of options) if (o.name) state.names.set(o.id, o.name);
    for (const o of options) if (!o.name) o.name = nameOf(o.id);
    const current = state.request;
    if (current && current.request_id === f.request_id) {
      // The server repeats the pending request after a reconnect: keep the original timing,
      // and send the tap made while we were away.
      if (current.tapped !== undefined && state.unacked?.request_id === f.request_id) sendUnacked();
      return;
    }
    if (state.unacked && state.unacked.request_id !== f.request_id) state.unacked = null;
    state.request = { request_id: f.request_id, options, episode: f.episode, step: f.step };
    $("where").textContent = f.episode !== undefined ? `Object ${Number(f.episode) + 1}` : "";
    renderOptions(state.request);
  },

  ack(f) {
    if (state.unacked && state.unacked.request_id === f.request_id) {
      const action = state.unacked.action;
      state.unacked = null;
      setPrompt(`You said: ${actionLabel(nameOf(action))}. The robot is deciding\u2026`);
      setPhase("acked");
    }
  },

  action(f) {
    const forPending = state.request && f.request_id && state.request.request_id === f.request_id;
    if (f.rejected) {
      const advised = f.advised_action ?? state.request?.tapped;
      const said = `\u201c${actionLabel(nameOf(advised))}\u201d`;
      const did = `\u201c${actionLabel(nameOf(f.action))}\u201d`;
      showNotice(advised === f.action
        ? `The robot did not follow your advice this time (you said ${said}): it decided on ` +
          `its own, and its own choice was also ${did}.`
        : `The robot did not follow your advice. You said ${said}, but it decided to ${did} ` +
          "instead.", "rejected");
    } else if (forPending && f.advice_timed_out && state.request.tapped === undefined) {
      showNotice("The robot went ahead on its own this time.", "timeout");
    }
    if (forPending) {
      if (state.unacked && state.unacked.request_id === f.request_id) state.unacked = null;
      state.request = null;
      clearOptions("The robot is moving\u2026");
      setPhase("waiting");
    } else if (!f.request_id && !state.request && !state.over) {
      setPrompt("The robot carries on by itself now. Please watch.");
    }
    if (typeof f.episode === "number") $("where").textContent = `Object ${f.episode + 1}`;
  },

  episode(f) {
    const shows = f.feedback_shown !== false && state.hello?.feedback !== false;
    if (!shows) return;
    const n = Number(f.episode) + 1;
    const ret = f.return ?? f.return_;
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
    const img = $("camera");
    img.src = imageSrc(f);
    img.hidden = false;
    $("camera-placeholder").hidden = true;
  },

  status(f) {
    setStatus(f.status);
  },

  error(f) {
    // Decided on f.code (services/study_server/frames.py ErrorCode), never on the text; the
    // detail goes to the console and the server's log, the participant reads a plain sentence.
    console.warn("server refused a frame:", f.code, f.detail);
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
    setPrompt("Paused. Please wait.");
  } else if (status === "stopped" || status === "finished") {
    state.over = true;
    state.request = null;
    state.unacked = null;
    clearOptions("The session is over. Thank you for your help!");
    setPhase("over");
  } else if (status === "running" && state.request) {
    const req = state.request;
    if (req.tapped === undefined && req.shownPerf !== undefined && req.pausedAt !== undefined) {
      // Options given back after a pause: the response time starts again from here.
      delete req.pausedAt;
      setPrompt("What should the robot do?");
      requestAnimationFrame(() => {
        if (state.request !== req || state.status !== "running") return;
        req.shownPerf = performance.now();
        req.shownWall = Date.now();
        for (const b of $("options").querySelectorAll("button.option")) b.disabled = false;
      });
    }
  } else if (status === "created") {
    setPrompt("Waiting for the experimenter to start\u2026");
  }
}

// --- connection ------------------------------------------------------------------------------

function setConn(kind, text) {
  const c = $("conn");
  c.dataset.state = kind;
  c.textContent = text;
}

const socket = new ReconnectingSocket(() => wsUrl(`/ws/tablet/${encodeURIComponent(joinCode)}`), {
  onopen() {
    state.connId += 1;
    $("conn").dataset.connections = String(state.connId);
    setConn("online", "Connected");
  },
  onmessage(frame) {
    if (frame?.type !== "hello") settleAfterHello(frame);
    const handler = handlers[frame?.type];
    if (handler) handler(frame);
    else if (frame?.type !== "pong") console.warn("unknown frame", frame);
  },
  onclose(ev, retryMs) {
    if (retryMs === null) {
      if (!state.over) {
        setConn("dead", "Disconnected");
        showNotice("This tablet link is not valid (any more). Please ask the experimenter.",
          "error");
      } else setConn("dead", "Finished");
      return;
    }
    setConn("offline", `Connection lost, retrying in ${Math.ceil(retryMs / 1000)} s\u2026`);
  },
  // Application close codes (4000-4999) and policy violations mean: do not try again.
  giveUp: (ev) => state.over || ev.code === 1008 || (ev.code >= 4000 && ev.code < 4999),
}, { pingMs: 10000 });

window.addEventListener("online", () => socket.kick());
if (!joinCode) showNotice("This page needs a join code in its address.", "error");
