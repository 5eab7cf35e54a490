// Wires the page together: socket -> store -> charts, the parameter spec -> controls,
// controls -> socket, the status line, the estimator-health warning, the physics notices, the
// lesson's "what to watch", the error banner, the embedded 3D view, and one coalesced redraw per
// animation frame (at most ~30 per second).
//
// Access: the server's `hello` carries `access: {control, token_required}`. With control false
// the page is a viewer: every control is disabled, nothing is sent, and the status line says
// "viewer (read-only)". Without `access` (an older server) control is assumed.

import { ChartSet } from "./charts.js";
import { Controls } from "./controls.js";
import { LabSocket } from "./socket.js";
import { Store } from "./store.js";
import { View3D } from "./view3d.js";

const MAX_REDRAWS_PER_S = 30;
// rAF ticks come every ~16.7 ms at 60 Hz; a little slack keeps "every other tick" from slipping.
const MIN_REDRAW_INTERVAL_MS = 1000 / MAX_REDRAWS_PER_S - 4;
// Plotting work per redraw: charts due beyond it wait for the next frame (stalest go first).
// `?budget=<ms>` on the page's address overrides it (for scripts/redraw_bench.py).
const REDRAW_BUDGET_MS = Number(new URLSearchParams(window.location.search).get("budget")) || 16;
// `?chart_fps=<n>`: redraw each chart at most n times a second (for scripts/redraw_bench.py).
const CHART_MIN_INTERVAL_MS =
  1000 / (Number(new URLSearchParams(window.location.search).get("chart_fps")) || Infinity);
const STATUS_EVERY_MS = 200;
const ERROR_SHOW_MS = 8000;
const TIMING_KEEP = 4000;
const FAULT_NAMES = [
  [1, "NaN state"],
  [2, "motor saturation"],
  [4, "ground"],
  [8, "attitude"],
  [16, "M held by the band"],
];
const CHANNELS = ["roll", "pitch", "yaw", "alt"];
const CH_NAME = { roll: "roll", pitch: "pitch", yaw: "yaw", alt: "altitude" };
// The telemetry fields this file reads (a test checks them against the schema).
const HEALTH_FIELDS = ["", "twin_"].flatMap((p) =>
  ["band_hit", "frozen"].flatMap((k) => CHANNELS.map((ch) => `${p}${k}_${ch}`)));
const MAIN_FIELDS = ["t_s", "fault", "twin_fault", ...HEALTH_FIELDS];

// What a flight flies, from the parameters: "adaptive (kalman, arx4)" or "fixed gain".
function flightLabel(p) {
  if (!p) return "flight";
  if (p.adaptive === false) return "fixed gain";
  const what = [p.estimator, p.model_structure].filter(Boolean).join(", ");
  return what ? `adaptive (${what})` : "adaptive";
}

function twinLabel(p, schema) {
  if (p && p.twin_control === "fixed") return "twin (fixed gain)";
  if (p && p.twin_control === "adaptive") {
    const what = [p.twin_estimator, p.twin_model_structure].filter(Boolean).join(", ");
    return `twin (adaptive${what ? `, ${what}` : ""})`;
  }
  // An older server without twin_control: the schema's meaning says "twin (<what>): ...".
  const f = Array.isArray(schema) ? schema.find((x) => x.name === "twin_roll") : null;
  const m = f && /^twin \(([^)]*)\)/.exec(f.meaning || "");
  return m ? `twin (${m[1]})` : "twin";
}

const $ = (sel) => document.querySelector(sel);

function faultText(bits) {
  if (typeof bits !== "number" || !Number.isFinite(bits) || bits === 0) return "none";
  const names = FAULT_NAMES.filter(([b]) => bits & b).map(([, n]) => n);
  return names.length ? names.join(", ") : `0x${bits.toString(16)}`;
}

function fmt(v, digits) {
  return typeof v === "number" && Number.isFinite(v) ? v.toFixed(digits) : "–";
}

// What tests and the redraw benchmark read.
const tl = {
  connected: false,
  redraws: 0,
  frames: 0, // animation frames: how often the browser lets the page paint
  messages: 0,
  frameMessages: 0,
  rows: 0,
  lastParams: null,
  epoch: undefined, // the server's flight number of the data shown
  state: null,
  schema: null,
  errors: [],
  access: null, // {control, token_required} as last heard; null: not heard yet
  canControl: true,
  view3d: "loading", // "loading" | "ok" | "unavailable" | "off"
  redrawMs: [], // duration of each redraw (all its Plotly calls), most recent last
  chartMs: [], // duration of each single chart's Plotly.react
  lagMs: [], // wall-clock age of each frames message on arrival (sent_wall_s)
  pointCounts: () => ({}),
  // Every telemetry field the page names: the charts' and this file's.
  fieldsUsed: () => [...new Set([...MAIN_FIELDS, ...(tl.chartFields ? tl.chartFields() : [])])],
  latest: () => NaN,
};
window.tetherlab = tl;

function pushBounded(arr, v) {
  arr.push(v);
  if (arr.length > TIMING_KEEP) arr.splice(0, arr.length - TIMING_KEEP);
}

function showError(text) {
  const banner = $("#error-banner");
  $("#error-text").textContent = text;
  banner.hidden = false;
  clearTimeout(showError.timer);
  showError.timer = setTimeout(() => {
    banner.hidden = true;
  }, ERROR_SHOW_MS);
}

function main() {
  const Plotly = window.Plotly;
  if (!Plotly) {
    showError("The plotting library (/vendor/plotly.min.js) did not load: no charts.");
  }
  const store = new Store(1000);
  tl.latest = (name) => store.latest(name);
  let statusDirty = true; // repaint the status line soon (a state or connection change)
  let lastStatus = 0;

  const groups = {};
  for (const el of document.querySelectorAll("[data-chart-group]")) {
    groups[el.dataset.chartGroup] = el;
  }
  // The charts are built from the server's figure definitions (app/figures.py), once fetched.
  let charts = null;
  const buildCharts = (figures) => {
    if (!Plotly || !Array.isArray(figures)) return;
    tl.figures = figures;
    charts = new ChartSet(Plotly, groups, figures); // each plot is created by its first draw
    tl.pointCounts = () => charts.pointCounts();
    tl.drawCounts = (full) => charts.drawCounts(full);
    tl.plottedT = () => charts.plottedT();
    tl.chartFields = () => charts.fields();
    charts.onChartDrawn = (_id, ms) => pushBounded(tl.chartMs, ms);
    // What arrived before the definitions did.
    if (tl.schema) charts.setSchema(tl.schema.map((f) => f.name));
    if (tl.labels) charts.setLabels(tl.labels);
    if (tl.lastParams) charts.setParams(tl.lastParams);
    if (tl.state) charts.setSpeed(tl.state.speed);
  };
  fetch("/api/figures", { cache: "no-store" })
    .then((r) => (r.ok ? r.json() : Promise.reject(new Error(`HTTP ${r.status}`))))
    .then(buildCharts)
    .catch((e) => showError(`could not load the figure definitions (/api/figures): ${e.message}`));

  let socket = null;
  let canControl = true; // false: a viewer, which sends nothing
  const send = (msg) => (socket && canControl ? socket.send(msg) : false);
  const paramPanels = $("#param-panels");
  const controls = new Controls($("#controls"), {
    send,
    onUserChange: (chartIds) => charts?.boost(chartIds),
  });
  Object.defineProperty(tl, "sent", { get: () => controls.sentCount, enumerable: true });
  const fieldset = $("#controls-fieldset");

  // --- buttons, seed, preset --------------------------------------------------------------------
  for (const btn of document.querySelectorAll("[data-action]")) {
    btn.addEventListener("click", () => {
      const msg = { type: "control", action: btn.dataset.action };
      if (btn.dataset.action === "reset") {
        const raw = $("#seed").value.trim();
        if (raw !== "") {
          const seed = Number(raw);
          if (!Number.isInteger(seed) || seed < 0) {
            showError("seed: must be a non-negative integer");
            return;
          }
          msg.seed = seed;
        }
      }
      send(msg);
    });
  }
  const preset = $("#preset");
  preset.addEventListener("change", () => {
    showLesson(preset.value);
    send({ type: "preset", name: preset.value });
  });

  // --- incoming messages ------------------------------------------------------------------------
  let state = {};
  let shownEngineError = null;
  let epoch; // the server's flight number: frames of a new epoch replace the old ones
  let presetInfo = {}; // name -> {description, watch}
  const showLesson = (name) => {
    const info = presetInfo[name] || {};
    $("#lesson-name").textContent = name || "–";
    $("#lesson-description").textContent = info.description || "";
    const lines = String(info.watch || "").split("\n").filter((l) => l.trim());
    $("#lesson-text").replaceChildren(
      ...lines.map((l) => Object.assign(document.createElement("span"), { textContent: l })),
    );
    $("#lesson").dataset.preset = name || "";
    $("#lesson").hidden = !name;
  };
  const applyPresets = (presets) => {
    if (!Array.isArray(presets) || !presets.length) return;
    presetInfo = Object.fromEntries(presets.map((p) => [p.name, p]));
    const current = preset.value;
    preset.replaceChildren(
      ...presets.map((p) => {
        const o = document.createElement("option");
        o.value = p.name;
        o.textContent = p.name;
        if (p.description) o.title = p.description;
        return o;
      }),
    );
    if ([...preset.options].some((o) => o.value === current)) preset.value = current;
    showLesson(state.preset ?? preset.value);
  };
  const applySpec = (spec) => {
    if (!Array.isArray(spec)) return;
    tl.spec = spec;
    controls.build(paramPanels, spec);
  };
  const noticesEl = $("#notices");
  const showNotices = (notices) => {
    const list = Array.isArray(notices) ? notices.filter((n) => typeof n === "string" && n) : [];
    tl.notices = list;
    noticesEl.replaceChildren(
      ...list.map((n) => Object.assign(document.createElement("p"), { textContent: n })),
    );
    noticesEl.hidden = list.length === 0;
  };
  const applyState = (s) => {
    if (!s) return;
    state = { ...state, ...s };
    tl.state = state;
    if (typeof s.speed === "number") {
      controls.apply({ speed: s.speed });
      charts?.setSpeed(s.speed);
    }
    if (typeof s.preset === "string" && document.activeElement !== preset) {
      if ([...preset.options].some((o) => o.value === s.preset)) preset.value = s.preset;
    }
    if (typeof s.preset === "string") showLesson(s.preset);
    if ("notices" in s) showNotices(s.notices);
    if (typeof s.running === "boolean") updateRunButtons();
    if (s.error && s.error !== shownEngineError) showError(`simulation stopped: ${s.error}`);
    shownEngineError = s.error || null;
    statusDirty = true;
  };
  const runButtons = [...document.querySelectorAll("[data-action]")];
  const updateRunButtons = () => {
    for (const btn of runButtons) btn.disabled = !canControl;
    if (canControl && typeof state.running === "boolean") {
      $("#btn-start").disabled = state.running;
      $("#btn-pause").disabled = !state.running;
    }
  };
  const accessEl = $("#access");
  const applyAccess = (access) => {
    const known = access && typeof access === "object";
    tl.access = known ? { ...access } : null;
    canControl = tl.canControl = !(known && access.control === false);
    accessEl.textContent = canControl ? "controller" : "viewer (read-only)";
    accessEl.classList.toggle("controller", canControl);
    accessEl.classList.toggle("viewer", !canControl);
    accessEl.title = canControl
      ? "This page may change the flight."
      : known && access.token_required
        ? "Read-only: open the page with ?token=<the server's token> to change the flight."
        : "Read-only: this page may watch the flight but not change it.";
    fieldset.disabled = !canControl || !tl.connected;
    updateRunButtons();
    statusDirty = true;
  };
  const applyParams = (p) => {
    if (!p) return;
    tl.lastParams = { ...(tl.lastParams || {}), ...p };
    controls.apply(p);
    updateLabels();
    if (charts) charts.setParams(tl.lastParams);
  };
  const updateLabels = () => {
    const twin = twinLabel(tl.lastParams, tl.schema);
    const flight = flightLabel(tl.lastParams);
    tl.labels = { twin, flight };
    charts?.setLabels({ twin, flight });
    for (const e of document.querySelectorAll(".twin-what")) e.textContent = twin;
  };
  const applySchema = (schema) => {
    if (!Array.isArray(schema)) return;
    tl.schema = schema;
    if (charts) charts.setSchema(schema.map((f) => f.name));
    updateLabels();
  };

  const onMessage = (msg) => {
    tl.messages++;
    switch (msg.type) {
      case "hello":
        applyPresets(msg.presets);
        if (Array.isArray(msg.spec)) applySpec(msg.spec);
        else if (!tl.spec) fetchSpec();
        applySchema(msg.schema);
        applyParams(msg.params);
        // A new flight (reset, preset or a restarted server) starts the charts afresh.
        if (msg.state && (msg.state.epoch !== epoch ||
            (typeof msg.state.t_s === "number" && msg.state.t_s < store.lastT))) {
          store.clear();
        }
        if (msg.state) epoch = tl.epoch = msg.state.epoch;
        applyState(msg.state);
        applyAccess(msg.access); // enables the controls, unless this page is a viewer
        view3d?.recheck();
        break;
      case "frames":
        if (!Array.isArray(msg.fields) || !Array.isArray(msg.rows)) break;
        if (msg.epoch !== undefined && msg.epoch !== epoch) {
          if (epoch !== undefined) store.clear();
          epoch = tl.epoch = msg.epoch;
        }
        store.push(msg.fields, msg.rows);
        tl.frameMessages++;
        tl.rows += msg.rows.length;
        if (typeof msg.sent_wall_s === "number") {
          pushBounded(tl.lagMs, Date.now() - msg.sent_wall_s * 1000);
        }
        break;
      case "params":
        applyParams(msg.params);
        break;
      case "state":
        applyState(msg.state);
        break;
      case "schema":
        applySchema(msg.schema);
        break;
      case "error": {
        const text = String(msg.error ?? "unknown error");
        pushBounded(tl.errors, text);
        showError(text);
        // The server refused this page's token: it is a viewer, whatever it was told before.
        if (/^token\s*:/.test(text)) applyAccess({ ...(tl.access || {}), control: false });
        // "field: reason", or the server's summary "N messages refused: field: reason".
        const m = /^(?:\d+ messages refused:\s*)?([A-Za-z_][A-Za-z0-9_]*)\s*:/.exec(text);
        controls.rejected(m ? m[1] : null);
        break;
      }
      default:
        break;
    }
    // An access change may come in a message of its own or along with another one.
    if (msg.type !== "hello" && msg.access && typeof msg.access === "object") {
      applyAccess(msg.access);
    }
  };

  const conn = $("#conn");
  const onStatus = ({ connected, retryInMs }) => {
    tl.connected = connected;
    conn.classList.toggle("on", connected);
    conn.textContent = connected
      ? "connected"
      : retryInMs != null
        ? `reconnecting in ${(retryInMs / 1000).toFixed(1)} s`
        : "disconnected";
    if (!connected) fieldset.disabled = true;
    statusDirty = true;
  };

  // --- the 3D view (viser, in an iframe) --------------------------------------------------------
  // Off with `?view3d=0`, or when the user hid it last time (remembered in localStorage).
  const VIEW3D_KEY = "tetherlab.view3d";
  const remembered = (() => {
    try {
      return window.localStorage.getItem(VIEW3D_KEY);
    } catch {
      return null;
    }
  })();
  const remember = (value) => {
    try {
      if (value) window.localStorage.setItem(VIEW3D_KEY, value);
      else window.localStorage.removeItem(VIEW3D_KEY);
    } catch {
      // storage refused (private mode): not remembered
    }
  };
  const queryOff = new URLSearchParams(window.location.search).get("view3d") === "0";
  const fpsQuery = new URLSearchParams(window.location.search).get("view3d_fps");
  const toggle = $("#view3d-toggle");
  const view3d = $("#view3d")
    ? new View3D({
        frame: $("#view3d"),
        fallback: $("#view3d-fallback"),
        reason: $("#view3d-reason"),
        panel: $("#view3d-panel"),
        enabled: !queryOff && remembered !== "off",
        offDetail: queryOff ? "left out of this page (?view3d=0)" : "hidden: Show brings it back",
        maxFps: fpsQuery === null ? null : Number(fpsQuery),
        onChange: (s) => {
          tl.view3d = s;
          if (toggle) {
            toggle.textContent = s === "off" ? "Show" : "Hide";
            toggle.setAttribute("aria-expanded", String(s !== "off"));
          }
        },
      })
    : null;
  if (view3d) {
    tl.view3d = view3d.state;
    Object.defineProperty(tl, "view3dFps", { get: () => view3d.capped, enumerable: true });
    toggle?.addEventListener("click", () => {
      if (view3d.state === "off") {
        remember(null);
        view3d.show();
      } else {
        remember("off");
        view3d.hide("hidden: Show brings it back");
      }
    });
  }

  // A server whose hello has no spec: ask the REST API once.
  let specAsked = false;
  function fetchSpec() {
    if (specAsked) return;
    specAsked = true;
    fetch("/api/spec", { cache: "no-store" })
      .then((r) => (r.ok ? r.json() : null))
      .then((spec) => applySpec(spec))
      .catch(() => showError("could not load the parameter spec (/api/spec): no controls"));
  }

  socket = new LabSocket({ onMessage, onStatus });
  socket.open();

  const header = $("header.top");
  const setHeaderHeight = () =>
    document.documentElement.style.setProperty("--header-h", `${header.offsetHeight}px`);
  if ("ResizeObserver" in window) new ResizeObserver(setHeaderHeight).observe(header);
  setHeaderHeight();

  $("#error-close").addEventListener("click", () => {
    $("#error-banner").hidden = true;
  });

  // --- status line ------------------------------------------------------------------------------
  const st = {
    run: $("#status-run"),
    time: $("#status-time"),
    rtf: $("#status-rtf"),
    fault: $("#status-fault"),
    clients: $("#status-clients"),
    preset: $("#status-preset"),
  };
  const updateStatus = () => {
    const t = Number.isFinite(store.lastT)
      ? Math.max(store.lastT, state.t_s ?? -Infinity)
      : state.t_s;
    st.run.textContent = state.running === undefined ? "–" : state.running ? "running" : "paused";
    st.run.classList.toggle("paused", state.running === false);
    st.time.textContent = `${fmt(t, 2)} s`;
    st.rtf.textContent = `${fmt(state.rtf, 2)}× (speed ${fmt(state.speed, 2)}×)`;
    const bits = typeof state.fault === "number" ? state.fault : store.latest("fault");
    const twinBits =
      typeof state.twin_fault === "number" ? state.twin_fault : store.latest("twin_fault");
    let ft = faultText(bits);
    if (Number.isFinite(twinBits) && twinBits !== 0) ft += `; twin: ${faultText(twinBits)}`;
    st.fault.textContent = ft;
    st.fault.classList.toggle("bad", ft !== "none");
    st.clients.textContent = state.clients === undefined ? "–" : String(state.clients);
    const seed = state.seed !== undefined ? `, seed ${state.seed}` : "";
    st.preset.textContent = `${state.preset ?? "–"}${seed}`;
    updateHealth();
  };

  // --- estimator health: which channels' M the band holds, which identifications are frozen --
  const healthEl = $("#health-warning");
  let healthText = "";
  const updateHealth = () => {
    const items = [];
    for (const [prefix, who] of [["", ""], ["twin_", "twin "]]) {
      const band = CHANNELS.filter((ch) => store.latest(`${prefix}band_hit_${ch}`) > 0.5);
      const frozen = CHANNELS.filter((ch) => store.latest(`${prefix}frozen_${ch}`) > 0.5);
      const names = (chs) => chs.map((ch) => CH_NAME[ch]).join(", ");
      if (band.length) {
        items.push({ kind: "band", who: prefix || "flight", text:
          `${who}${names(band)}: M is held by the safety band, not set by the estimate` });
      }
      if (frozen.length) {
        items.push({ kind: "frozen", who: prefix || "flight", text:
          `${who}${names(frozen)}: identification frozen (saturation or ground contact)` });
      }
    }
    tl.health = items;
    const text = items.map((i) => i.text).join(" | ");
    if (text === healthText) return;
    healthText = text;
    healthEl.replaceChildren(
      ...items.map((i) => {
        const p = document.createElement("p");
        p.dataset.kind = i.kind;
        p.dataset.who = i.who;
        p.textContent = `⚠ ${i.text[0].toUpperCase()}${i.text.slice(1)}`;
        return p;
      }),
    );
    healthEl.hidden = items.length === 0;
  };

  // --- the animation loop: one coalesced redraw per frame, at most ~30/s ------------------------
  let lastDraw = -Infinity;
  const loop = (now) => {
    requestAnimationFrame(loop);
    tl.frames++;
    if (charts && now - lastDraw >= MIN_REDRAW_INTERVAL_MS) {
      const t0 = performance.now();
      const n = charts.draw(store, {
        now, budgetMs: REDRAW_BUDGET_MS, minIntervalMs: CHART_MIN_INTERVAL_MS,
      });
      if (n > 0) {
        pushBounded(tl.redrawMs, performance.now() - t0);
        tl.redraws++;
        lastDraw = now;
      }
    }
    if (now - lastStatus >= (statusDirty ? 50 : STATUS_EVERY_MS)) {
      updateStatus();
      lastStatus = now;
      statusDirty = false;
    }
  };
  requestAnimationFrame(loop);
}

main();
