// Live controls: every element with data-param is one flat simulation parameter.
//
// data-param  the flat parameter name the server knows (sim_core/params.py FLAT_PARAMS, or speed)
// data-scale  "deg": the element shows degrees, the parameter is in radians
// data-kind   "number" for a <select> whose options are numbers
// data-charts ids of the charts that show the parameter's effect; they are drawn first while the
//             user changes it (see ChartSet.boost)
//
// The user's changes go out as `set` messages, throttled to one per 50 ms (20/s) with the last
// value always sent. Incoming `params` broadcasts move the controls without sending anything back
// (setting .value fires no input event), and never move a control the user is dragging, nor one
// whose own change the server has not echoed yet.

const DEG = 180 / Math.PI;
const THROTTLE_MS = 50;
const HOLD_MS = 800; // how long a just-changed control ignores stale broadcasts

function decimals(step) {
  const s = String(step ?? "");
  if (!s || s === "any") return 3;
  const i = s.indexOf(".");
  return i < 0 ? 0 : s.length - i - 1;
}

function sameValue(a, b) {
  if (typeof a === "number" && typeof b === "number") {
    return Math.abs(a - b) <= 1e-9 * Math.max(1, Math.abs(a), Math.abs(b));
  }
  return a === b;
}

export class Controls {
  // send(msg) delivers a message to the server; returns false when disconnected.
  constructor(root, { send, onUserChange }) {
    this.root = root;
    this.send = send;
    this.onUserChange = onUserChange;
    this.els = new Map(); // param -> element
    this.pending = {};
    this.lastFlush = 0;
    this.timer = null;
    this.dragging = null;
    this.held = new Map(); // param -> {value, until}
    this.params = null; // the server's parameters as last heard
    this.sentCount = 0;
    for (const el of root.querySelectorAll("[data-param]")) {
      this.els.set(el.dataset.param, el);
      this._wire(el);
    }
    const release = () => {
      if (!this.dragging) return;
      this.dragging = null;
      this.flush();
      this._scheduleResync();
    };
    window.addEventListener("pointerup", release);
    window.addEventListener("pointercancel", release);
    window.addEventListener("blur", release);
  }

  // --- element <-> parameter value ------------------------------------------------------------
  _read(el) {
    if (el.type === "checkbox") return el.checked;
    if (el.tagName === "SELECT" && el.dataset.kind !== "number") return el.value;
    const v = Number(el.value);
    return el.dataset.scale === "deg" ? v / DEG : v;
  }

  _write(el, value) {
    if (el.type === "checkbox") {
      el.checked = Boolean(value);
    } else if (el.tagName === "SELECT") {
      const s = String(value);
      const match = [...el.options].find(
        (o) => o.value === s || (el.dataset.kind === "number" && Number(o.value) === Number(value)),
      );
      if (match) el.value = match.value;
    } else if (typeof value === "number" && Number.isFinite(value)) {
      const ui = el.dataset.scale === "deg" ? value * DEG : value;
      el.value = String(ui);
      this._show(el, ui); // the server's value, even where the slider's range clamps it
      return;
    }
    this._show(el);
  }

  _show(el, shown = el.value) {
    const out = this.root.querySelector(`output[for="${el.id}"]`);
    if (!out) return;
    const n = Number(shown);
    out.textContent = Number.isFinite(n) ? n.toFixed(decimals(el.step)) : String(shown);
  }

  _wire(el) {
    const isRange = el.type === "range";
    if (isRange) {
      el.addEventListener("pointerdown", () => {
        this.dragging = el;
      });
    }
    el.addEventListener("input", () => {
      this._show(el);
      this.queue(el.dataset.param, this._read(el));
    });
    el.addEventListener("change", () => {
      this._show(el);
      this.queue(el.dataset.param, this._read(el));
      this.flush();
    });
    this._show(el);
  }

  // --- outgoing ---------------------------------------------------------------------------------
  queue(param, value) {
    this.pending[param] = value;
    const el = this.els.get(param);
    if (el && el.dataset.charts) this.onUserChange?.(el.dataset.charts.split(/\s+/));
    this.held.set(param, { value, until: performance.now() + HOLD_MS });
    const wait = THROTTLE_MS - (performance.now() - this.lastFlush);
    if (wait <= 0) {
      this.flush();
    } else if (!this.timer) {
      this.timer = setTimeout(() => this.flush(), wait);
    }
  }

  flush() {
    clearTimeout(this.timer);
    this.timer = null;
    const keys = Object.keys(this.pending);
    if (!keys.length) return;
    const params = this.pending;
    this.pending = {};
    this.lastFlush = performance.now();
    this.lastSent = keys;
    const until = performance.now() + HOLD_MS;
    for (const k of keys) this.held.set(k, { value: params[k], until });
    if (this.send({ type: "set", params })) this.sentCount++;
    this._scheduleResync();
  }

  // Re-sync after the hold, in case the server refused the value or never echoed it.
  _scheduleResync() {
    clearTimeout(this._resync);
    this._resync = setTimeout(() => this.apply(this.params), HOLD_MS + 20);
  }

  // --- incoming ---------------------------------------------------------------------------------
  // Move the controls to the server's values; nothing is sent back.
  apply(params) {
    if (!params) return;
    this.params = { ...(this.params || {}), ...params };
    const now = performance.now();
    for (const [name, el] of this.els) {
      if (!(name in params)) continue;
      const value = params[name];
      if (el === this.dragging) continue;
      if (name in this.pending) continue;
      const hold = this.held.get(name);
      if (hold) {
        if (sameValue(hold.value, value) || now >= hold.until) this.held.delete(name);
        else continue; // an older broadcast overtaken by the user's own change
      }
      this._write(el, value);
    }
  }

  // The server refused a change: drop holds and put the controls back to the server's values
  // (a dragged control goes back when it is released).
  rejected(field) {
    this.held.clear();
    const named = field ? this.els.get(field) : null;
    // Mark the named control, else the ones just changed (e.g. a tether density the motors
    // cannot hover is refused as an omega_max_radps error).
    const recent = performance.now() - this.lastFlush < 2000 ? this.lastSent || [] : [];
    const marked = named ? [named] : recent.map((k) => this.els.get(k));
    for (const el of marked) {
      if (!el) continue;
      el.classList.add("invalid");
      setTimeout(() => el.classList.remove("invalid"), 3000);
    }
    if (this.params) this.apply(this.params);
  }
}
