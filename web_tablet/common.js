// Helpers shared by the tablet and the dashboard pages (no dependencies, no build step). What
// the pages show for an action or state name, and the rules they follow (close codes, id
// patterns), come from the server: its frames (`labels`) and /pages/rules.js.

/** WebSocket URL on this page's own origin (ws: or wss: to match http: or https:). */
export function wsUrl(path) {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}${path}`;
}

/** Create an element with attributes and children (strings become text nodes, never HTML). */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (key === "class") node.className = value;
    else if (key === "dataset") Object.assign(node.dataset, value);
    else if (key.startsWith("on") && typeof value === "function") {
      node.addEventListener(key.slice(2), value);
    } else node.setAttribute(key, value === true ? "" : String(value));
  }
  for (const child of children.flat()) {
    if (child === undefined || child === null || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

/**
 * A camera frame from its binary WebSocket message (camera format 2, docs/PROTOCOL.md §3): a
 * 4-byte big-endian header length, the JSON header, then the image itself. Read synchronously,
 * so a frame keeps its place before the advice request that follows it. null if malformed.
 */
export function cameraFrame(buf) {
  if (buf.byteLength < 4) return null;
  const n = new DataView(buf).getUint32(0);
  if (4 + n > buf.byteLength) return null;
  const head = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const mime = head.encoding === "jpeg" ? "image/jpeg" : "image/png";
  return { ...head, type: "camera", blob: new Blob([new Uint8Array(buf, 4 + n)], { type: mime }) };
}

const shownUrls = new WeakMap();

/** Show a camera frame ({blob}) in img from an object URL; the one it showed before is freed. */
export function showImage(img, frame) {
  const url = URL.createObjectURL(frame.blob);
  const before = shownUrls.get(img);
  img.src = url;
  shownUrls.set(img, url);
  if (before) URL.revokeObjectURL(before);
}

/**
 * A WebSocket that reconnects by itself with exponential backoff (0.5 s doubling to 10 s,
 * +-20 % jitter so many tablets do not reconnect in lockstep after a server restart).
 * handlers: onopen(), onmessage(obj), onclose(event, retryInMs | null), giveUp(event) -> bool,
 * firstFrame() -> obj (sent before anything else on every new socket, e.g. the dashboard's
 * {"type":"auth","token":...}: a token in the URL would land in access logs).
 * With pingMs a {"type":"ping"} goes out that often, and a socket silent for 3 pings is
 * dropped and reopened (a dead link is not always reported by the browser at once).
 */
export class ReconnectingSocket {
  constructor(urlFn, handlers, { baseMs = 500, maxMs = 10000, pingMs = 0 } = {}) {
    this.urlFn = urlFn;
    this.handlers = handlers;
    this.baseMs = baseMs;
    this.maxMs = maxMs;
    this.attempt = 0;
    this.ws = null;
    this.closed = false;
    this.timer = null;
    this.lastHeard = 0;
    if (pingMs > 0) this.pinger = setInterval(() => this.heartbeat(pingMs), pingMs);
    this.connect();
  }

  heartbeat(pingMs) {
    const ws = this.ws;
    if (!ws || ws.readyState !== WebSocket.OPEN) return;
    if (performance.now() - this.lastHeard > 3 * pingMs) {
      this.drop(ws, { code: 4999, reason: "silent" });
      return;
    }
    ws.send(JSON.stringify({ type: "ping" }));
  }

  /** Forget a socket without waiting for its close handshake, then retry. */
  drop(ws, ev) {
    if (this.ws !== ws) return;
    this.ws = null;
    try {
      ws.close();
    } catch {
      /* already closing */
    }
    this.scheduleRetry(ev);
  }

  connect() {
    this.timer = null;
    if (this.closed) return;
    let ws;
    try {
      ws = new WebSocket(this.urlFn());
    } catch (err) {
      this.scheduleRetry(null);
      return;
    }
    this.ws = ws;
    ws.addEventListener("open", () => {
      const first = this.handlers.firstFrame?.();
      if (first) ws.send(JSON.stringify(first));
      this.attempt = 0;
      this.lastHeard = performance.now();
      this.handlers.onopen?.();
    });
    ws.binaryType = "arraybuffer"; // binary frames are camera pictures (cameraFrame)
    ws.addEventListener("message", (ev) => {
      this.lastHeard = performance.now();
      let obj;
      try {
        obj = ev.data instanceof ArrayBuffer ? cameraFrame(ev.data) : JSON.parse(ev.data);
      } catch {
        obj = null;
      }
      if (!obj) {
        console.warn("ignoring a frame that is neither JSON nor a camera picture", ev.data);
        return;
      }
      this.handlers.onmessage?.(obj);
    });
    ws.addEventListener("close", (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      if (this.closed || this.handlers.giveUp?.(ev)) {
        this.handlers.onclose?.(ev, null);
        return;
      }
      this.scheduleRetry(ev);
    });
  }

  scheduleRetry(ev) {
    const delay = Math.min(this.maxMs, this.baseMs * 2 ** this.attempt);
    const jittered = Math.round(delay * (0.8 + 0.4 * Math.random()));
    this.attempt += 1;
    this.handlers.onclose?.(ev, jittered);
    this.timer = setTimeout(() => this.connect(), jittered);
  }

  /** Send an object as JSON; false when not connected (the caller keeps it for later). */
  send(obj) {
    if (!this.ws || this.ws.readyState !== WebSocket.OPEN) return false;
    this.ws.send(JSON.stringify(obj));
    return true;
  }

  /** Reconnect now instead of waiting out the backoff (e.g. the browser came back online). */
  kick() {
    if (this.closed || this.ws) return;
    if (this.timer) clearTimeout(this.timer);
    this.attempt = 0;
    this.connect();
  }

  get open() {
    return !!this.ws && this.ws.readyState === WebSocket.OPEN;
  }

  close() {
    this.closed = true;
    if (this.timer) clearTimeout(this.timer);
    if (this.pinger) clearInterval(this.pinger);
    this.ws?.close();
  }
}
