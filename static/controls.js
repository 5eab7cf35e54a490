// Live controls: every element with data-param is one flat simulation parameter.
//
// The parameter controls are rendered from the server's parameter spec (`GET /api/spec`, also in
// the websocket's `hello` as `spec`): one panel per `group`, one control per parameter with
// `ui: true`, its label, unit, help text, range and step all from the spec. Nothing about a
// parameter's range is written here or in index.html. Only the run controls (speed, seed,
// actions, presets) are in the page's markup.
//
// data-param  the flat parameter name the server knows (or speed)
// data-scale  the spec's display_scale: the control shows value * scale (degrees for radians)
//             and sends the value in SI units under the flat name
// data-kind   "number" for a <select> whose options are numbers
// data-charts ids of the charts that show the parameter's effect; they are drawn first while the
//             user changes it (see ChartSet.boost)
//
// The user's changes go out as `set` messages, throttled to one per 50 ms (20/s) with the last
// value always sent. Incoming `params` broadcasts move the controls without sending anything back
// (setting .value fires no input event), and never move a control the user is dragging, nor one
// whose own change the server has not echoed yet.

const THROTTLE_MS = 50;
const HOLD_MS = 800; // how long a just-changed control ignores stale broadcasts
// A number whose range holds more steps than this gets a number box instead of a slider.
const MAX_SLIDER_STEPS = 2000;

// Which charts show a parameter's effect (drawn first while it changes). Presentation only: a
// parameter missing here simply boosts nothing.
const EFFECT = {
  tether_density_kg_per_m: "chart-mass chart-alt chart-M-rollpitch chart-M-yawalt",
  omega_max_radps: "chart-rotors chart-alt",
  wind_speed_mps: "chart-wind", wind_dir_rad: "chart-wind", turbulence: "chart-wind",
  roll_amp_rad: "chart-roll chart-rollpitch", roll_freq_radps: "chart-roll chart-rollpitch",
  roll_phase_rad: "chart-roll chart-rollpitch",
  pitch_amp_rad: "chart-pitch chart-rollpitch", pitch_freq_radps: "chart-pitch chart-rollpitch",
  pitch_phase_rad: "chart-pitch chart-rollpitch", yaw_setpoint_rad: "chart-yaw",
  alt_target_m: "chart-alt chart-mass", alt_climb_time_s: "chart-alt chart-mass",
  noise_deg: "chart-roll chart-pitch chart-yaw chart-health",
  estimator: "chart-M-rollpitch chart-M-yawalt chart-health",
  model_structure: "chart-M-rollpitch chart-M-yawalt chart-health",
  forgetting: "chart-M-rollpitch chart-M-yawalt chart-health",
  adaptive: "chart-M-rollpitch chart-M-yawalt",
  twin_control: "chart-M-rollpitch chart-M-yawalt chart-roll",
  twin_estimator: "chart-M-rollpitch chart-M-yawalt chart-health",
  twin_model_structure: "chart-M-rollpitch chart-M-yawalt chart-health",
  dither_amp_rad: "chart-yaw chart-health", dither_alt_m: "chart-alt chart-health",
};

function decimals(step) {
  const s = String(step ?? "");
  if (!s || s === "any" || !(Number(s) > 0)) return 3;
  const [mant, exp] = s.toLowerCase().split("e");
  const i = mant.indexOf(".");
  const d = i < 0 ? 0 : mant.length - i - 1;
  return Math.max(0, d - Number(exp || 0)); // "1e-5": 5 decimals
}

function sameValue(a, b) {
  if (typeof a === "number" && typeof b === "number") {
    return Math.abs(a - b) <= 1e-9 * Math.max(1, Math.abs(a), Math.abs(b));
  }
  return a === b;
}

function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}

// The <input> or <select> of one spec entry, without its label.
export function controlFor(p) {
  const scale = Number(p.display_scale) || 1;
  let input;
  if (p.kind === "boolean") {
    input = el("input", { type: "checkbox" });
  } else if (p.kind === "choice") {
    input = el("select");
    for (const c of p.choices || []) input.appendChild(el("option", { value: c }, c));
  } else {
    const lo = typeof p.min === "number" ? p.min * scale : null;
    const hi = typeof p.max === "number" ? p.max * scale : null;
    const step = p.kind === "integer" ? Math.max(1, p.step || 1) : p.step || "any";
    const slider = lo !== null && hi !== null && step !== "any" &&
      (hi - lo) / step <= MAX_SLIDER_STEPS;
    input = el("input", {
      type: slider ? "range" : "number", min: lo, max: hi, step,
      inputmode: slider ? undefined : "decimal",
    });
    if (scale !== 1) input.dataset.scale = String(scale);
  }
  input.id = p.name;
  input.dataset.param = p.name;
  if (p.help) input.title = p.help;
  if (EFFECT[p.name]) input.dataset.charts = EFFECT[p.name];
  return input;
}

// The panels of every `ui` parameter, one per group in the spec's order.
export function renderPanels(host, spec) {
  const groups = new Map();
  for (const p of spec) {
    if (!p || !p.ui) continue;
    const g = p.group || "Other";
    if (!groups.has(g)) groups.set(g, []);
    groups.get(g).push(p);
  }
  const panels = [];
  let n = 0;
  for (const [group, params] of groups) {
    const hid = `h-group-${n++}`;
    const section = el("section", { class: "panel", "aria-labelledby": hid, "data-group": group });
    section.appendChild(el("h2", { id: hid }, group));
    for (const p of params) {
      const input = controlFor(p);
      const field = el("div", { class: "field", "data-field-of": p.name });
      const label = el("label", { for: p.name, title: p.help || undefined }, p.label || p.name);
      const unit = p.display_unit || "";
      if (unit && unit !== "1") {
        label.append(" ");
        label.appendChild(el("span", { class: "unit" }, unit));
      }
      if (input.type === "checkbox") {
        field.classList.add("check");
        field.append(input, label);
      } else if (input.type === "range") {
        field.append(label, el("output", { for: p.name }), input);
      } else {
        field.classList.add("inline");
        field.append(label, input);
      }
      if (p.help) {
        const help = el("small", { class: "help", id: `help-${p.name}` }, p.help);
        input.setAttribute("aria-describedby", help.id);
        field.appendChild(help);
      }
      section.appendChild(field);
    }
    panels.push(section);
  }
  host.replaceChildren(...panels);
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
    this.specKey = "";
    for (const e of root.querySelectorAll("[data-param]")) {
      this.els.set(e.dataset.param, e);
      this._wire(e);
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
    return el.dataset.scale ? v / Number(el.dataset.scale) : v;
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
      const ui = el.dataset.scale ? value * Number(el.dataset.scale) : value;
      // To the declared step (57.3 degrees, not 57.2957795...).
      el.value = String(Number(ui.toFixed(decimals(el.step))));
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
      // A number box sends when the typing is done (change), not at every keystroke.
      if (el.type !== "number") this.queue(el.dataset.param, this._read(el));
    });
    el.addEventListener("change", () => {
      this._show(el);
      this.queue(el.dataset.param, this._read(el));
      this.flush();
    });
    this._show(el);
  }

  // Render the parameter panels from the spec into `host` (again only when the spec changed) and
  // show the server's values, if known.
  build(host, spec) {
    if (!host || !Array.isArray(spec)) return false;
    const key = JSON.stringify(spec);
    if (key === this.specKey) return false;
    this.specKey = key;
    for (const [name, e] of this.els) if (host.contains(e)) this.els.delete(name);
    renderPanels(host, spec);
    for (const e of host.querySelectorAll("[data-param]")) {
      this.els.set(e.dataset.param, e);
      this._wire(e);
    }
    if (this.params) {
      for (const e of host.querySelectorAll("[data-param]")) {
        if (e.dataset.param in this.params) this._write(e, this.params[e.dataset.param]);
      }
    }
    return true;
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
