// The id a tablet page gives the server (`?device=` of /ws/tablet/...): the server gives each
// session's tablet to one id, the first to connect, until the experimenter presses "Move
// tablet" (services/study_server/guards.py TabletSeats).
//
// One id per browser tab, not per browser: it is kept in sessionStorage, which a reload, a
// dropped connection or a restored tab keep, and which another tab of the same browser does
// not share (localStorage is shared by every tab: two tabs of one browser both held the
// session, both showed the options and both taps were recorded). A second tab is thus a second
// tablet: it gets "open on another tablet" until the experimenter moves the tablet to it.
//
// "Duplicate tab" copies a tab's sessionStorage, id included. Every page answers on a
// BroadcastChannel when another page of the browser announces its own id: a page that hears
// its id is already taken by a live page takes a new one (`onTaken` reconnects with it).

import { RULES } from "/pages/rules.js";

const KEY = "lunaa-tablet-seat";
const VALID = new RegExp(RULES.device_pattern); // the server's (study_server/guards.py DEVICE)

function newId() {
  const bytes = crypto.getRandomValues(new Uint8Array(12));
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

function stored() {
  try {
    const id = sessionStorage.getItem(KEY);
    return id && VALID.test(id) ? id : null;
  } catch {
    return null; // storage blocked: one id per page load
  }
}

function store(id) {
  try {
    sessionStorage.setItem(KEY, id);
  } catch {
    /* storage blocked: one id per page load */
  }
}

/** This tab's seat: ``seat.id`` (changes at most once, when a duplicated tab hears that its
 *  copied id is another live tab's; then ``onTaken()`` runs). */
export class TabletSeat {
  constructor(onTaken) {
    this.onTaken = onTaken;
    this.id = stored() ?? newId();
    store(this.id);
    this.nonce = newId(); // this page instance (a duplicate has the same id, not the same nonce)
    this.channel = typeof BroadcastChannel === "function"
      ? new BroadcastChannel("lunaa-tablet-seats") : null;
    if (!this.channel) return;
    this.channel.onmessage = (ev) => this.heard(ev.data || {});
    this.channel.postMessage({ claim: this.id, nonce: this.nonce });
  }

  heard(m) {
    if (m.claim === this.id && m.nonce !== this.nonce) {
      this.channel.postMessage({ taken: this.id, nonce: m.nonce }); // the newcomer gives way
    } else if (m.taken === this.id && m.nonce === this.nonce) {
      this.id = newId();
      store(this.id);
      this.channel.postMessage({ claim: this.id, nonce: this.nonce });
      this.onTaken?.();
    }
  }
}
