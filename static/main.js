// Wires the page together: socket -> store -> charts, the parameter spec -> controls,
// controls -> socket, the status line, the estimator-health warning, the physics notices, the
// lessons (their text, the run button, the progress bar, the summary card at the end), the chart
// windows, the timeline (paused), replay of a recording, the error banner, the embedded 3D view,
// and one coalesced redraw per animation frame (at most ~30 per second).
//
// A page opened mid-flight backfills the flight from GET /api/telemetry/rows (the whole flight,
// decimated, and its last minute at full rate); the frames that arrive meanwhile are kept and
// appended after it.
//
// Access: the server's `hello` carries `access: {control, token_required}`. With control false
// the page is a viewer: every control is disabled, nothing is sent, and the status line says
// "viewer (read-only)". Without `access` (an older server) control is assumed.

import { ChartSet, WINDOWS, fmtValue } from "./charts.js";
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
// The page's buffers: the last minute at full rate, the whole flight in at most this many rows.
const RECENT_ROWS = 3000;
const WHOLE_ROWS = 4000;
// The timeline sends the cursor to the server at most this often (the 3D view follows it).
const CURSOR_SEND_MS = 100;
// A cursor the server reports is not applied while the user dragged the timeline this recently.
const OWN_CURSOR_MS = 1500;
// How long a preset this page chose is shown before the server's state says otherwise (ms).
const PRESET_WAIT_MS = 3000;
const QUERY = new URLSearchParams(window.location.search);
const TOKEN = QUERY.get("token");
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

// A REST call to the lab (the page's ?token= goes along as X-Tetherlab-Token): the JSON answer,
// or an Error whose message is the server's "field: reason".
async function api(method, path, body, { form = null } = {}) {
  const headers = {};
  if (TOKEN) headers["X-Tetherlab-Token"] = TOKEN;
  let payload;
  if (form) payload = form;
  else if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  }
  const r = await fetch(path, { method, headers, body: payload, cache: "no-store" });
  const text = await r.text();
  let data = null;
  try {
    data = text ? JSON.parse(text) : null;
  } catch {
    data = null;
  }
  if (!r.ok) {
    const d = data && data.detail;
    const msg = Array.isArray(d)
      ? d.map((x) => x.msg || JSON.stringify(x)).join("; ")
      : typeof d === "string" ? d : data && data.error ? data.error : `HTTP ${r.status}`;
    const err = new Error(msg);
    err.status = r.status;
    throw err;
  }
  return data;
}

function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) e.setAttribute(k, v);
  if (text !== "") e.textContent = text;
  return e;
}

// A measured value with its unit, to 3 significant digits ("0.0301 rad", "4.2 %").
function withUnit(v, unit) {
  if (typeof v !== "number" || !Number.isFinite(v)) return "–";
  const s = Math.abs(v) >= 1000 || v === Math.round(v) ? String(Math.round(v * 1e3) / 1e3)
    : String(Number(v.toPrecision(3)));
  return unit ? `${s} ${unit}` : s;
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
  const store = new Store(RECENT_ROWS, WHOLE_ROWS);
  tl.store = store;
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
    if (tl.state) {
      charts.setSpeed(tl.state.speed);
      charts.setRunning(tl.state.running);
    }
    charts.setWindow(windowSelect.value);
    charts.setMarks(marks);
    charts.setCursor(cursor);
    store.watch(charts.markers());
    tl.cursorT = () => charts.cursorT();
    tl.exportChart = (id, format) => charts.exportChart(id, format);
  };
  // --- the chart windows: one setting for every chart (each chart's own select overrides it) ---
  const windowSelect = $("#chart-window");
  windowSelect.replaceChildren(...WINDOWS.map(([v, label]) => el("option", { value: v }, label)));
  windowSelect.value = "60";
  windowSelect.addEventListener("change", () => charts?.setWindow(windowSelect.value));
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
  // The preset this page asked for, shown at once: a state message sent before the server made
  // the switch would otherwise show the old lesson again for a moment.
  let asked = null; // {name, until}: wall-clock ms after which the server's word holds again
  preset.addEventListener("change", () => {
    asked = { name: preset.value, until: Date.now() + PRESET_WAIT_MS };
    showLesson(preset.value);
    send({ type: "preset", name: preset.value });
  });
  const shownPreset = () => (asked ? asked.name : state.preset);

  // --- incoming messages ------------------------------------------------------------------------
  let state = {};
  let shownEngineError = null;
  let epoch; // the server's flight number: frames of a new epoch replace the old ones
  let presetInfo = {}; // name -> {description, watch}
  // What to watch: the running lesson's declaration, else the lesson of the preset flown, else
  // the preset's own text (a server without lessons).
  const showLesson = (presetName) => {
    const lesson = shownLesson(presetName);
    const info = presetInfo[presetName] || {};
    $("#lesson-name").textContent = lesson ? lesson.name : presetName || "–";
    $("#lesson-title").textContent = lesson && lesson.title ? `— ${lesson.title}` : "";
    // The preset's description, unless the lesson's title already says it.
    const description = info.description && info.description !== lesson?.title ? info.description : "";
    $("#lesson-description").textContent = description;
    const lines = lesson && Array.isArray(lesson.watch)
      ? lesson.watch : String(info.watch || "").split("\n");
    $("#lesson-text").replaceChildren(
      ...lines.filter((l) => String(l).trim()).map((l) => el("span", {}, String(l))),
    );
    const claims = lesson && Array.isArray(lesson.claims) ? lesson.claims : [];
    $("#lesson-claims").replaceChildren(...claims.map((c) => el("li", {}, c.text)));
    $("#lesson-claims-box").hidden = claims.length === 0;
    $("#lesson-claims-count").textContent = String(claims.length);
    $("#lesson").dataset.preset = presetName || "";
    $("#lesson").dataset.lesson = lesson ? lesson.name : "";
    $("#lesson").hidden = !presetName && !lesson;
    tl.shownLesson = lesson ? lesson.name : null;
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
    showLesson(shownPreset() ?? preset.value);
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
    if (typeof s.preset === "string" && asked &&
        (s.preset === asked.name || Date.now() > asked.until)) asked = null;
    if (typeof s.preset === "string" && !asked) {
      if (document.activeElement !== preset &&
          [...preset.options].some((o) => o.value === s.preset)) preset.value = s.preset;
      showLesson(s.preset);
    }
    if ("notices" in s) showNotices(s.notices);
    if ("lesson" in s) applyLessonState(s.lesson);
    if ("mode" in s || "replay" in s || "replay_file" in s) applyMode();
    if (typeof s.running === "boolean" || "cursor_t_s" in s) applyTimelineState(s);
    if (typeof s.running === "boolean") {
      updateRunButtons();
      charts?.setRunning(s.running);
    }
    if (s.error && s.error !== shownEngineError) showError(`simulation stopped: ${s.error}`);
    shownEngineError = s.error || null;
    statusDirty = true;
  };
  const runButtons = [...document.querySelectorAll("[data-action]")];
  const updateRunButtons = () => {
    for (const btn of runButtons) btn.disabled = !canControl;
    lessonBtn.disabled = !canControl;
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
        if (Array.isArray(msg.marks)) applyMarks(msg.marks);
        // Opened (or reconnected) mid-flight: what the socket will not send again.
        if (msg.state && typeof msg.state.t_s === "number" &&
            msg.state.t_s - (Number.isFinite(store.lastT) ? store.lastT : 0) > 0.5) {
          backfill();
        }
        loadTimeline();
        break;
      case "frames":
        if (!Array.isArray(msg.fields) || !Array.isArray(msg.rows)) break;
        if (msg.epoch !== undefined && msg.epoch !== epoch) {
          if (epoch !== undefined) store.clear();
          epoch = tl.epoch = msg.epoch;
        }
        if (backfilling) queued.push([msg.fields, msg.rows]);
        else store.push(msg.fields, msg.rows);
        tl.frameMessages++;
        tl.rows += msg.rows.length;
        if (typeof msg.sent_wall_s === "number") {
          pushBounded(tl.lagMs, Date.now() - msg.sent_wall_s * 1000);
        }
        break;
      case "params":
        applyParams(msg.params);
        if (Array.isArray(msg.marks)) applyMarks(msg.marks);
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

  // --- lessons ----------------------------------------------------------------------------------
  let lessons = {}; // name -> lesson_info (GET /api/lessons)
  let lessonNames = [];
  let lessonRun = null; // the state message's `lesson`: {name, duration_s, state} or null
  const lessonSelect = $("#lesson-select");
  const lessonBtn = $("#btn-lesson-run");
  function shownLesson(presetName) {
    const p = presetName ?? state.preset;
    // The lesson on the flight, while the flight flies its preset.
    const run = lessonRun && lessons[lessonRun.name];
    if (run && (!p || run.preset === p)) return run;
    return lessonNames.map((n) => lessons[n]).find((l) => l.preset === p) || null;
  }
  const showSelectedTitle = () => {
    const l = lessons[lessonSelect.value];
    $("#lesson-select-title").textContent = l
      ? `${l.title} (${withUnit(l.duration_s, "s")}, preset ${l.preset}, seed ${l.seed})` : "";
  };
  const loadLessons = () =>
    api("GET", "/api/lessons")
      .then((d) => {
        const list = Array.isArray(d?.lessons) ? d.lessons : [];
        lessons = Object.fromEntries(list.map((l) => [l.name, l]));
        lessonNames = list.map((l) => l.name);
        tl.lessons = lessonNames;
        const current = lessonSelect.value;
        lessonSelect.replaceChildren(...list.map((l) =>
          el("option", { value: l.name, title: l.title }, l.name)));
        const want = lessonRun?.name || current || shownLesson()?.name;
        if (want && lessons[want]) lessonSelect.value = want;
        showSelectedTitle();
        showLesson(shownPreset());
        $("#lesson-panel").hidden = list.length === 0;
      })
      .catch(() => {
        // A server without lessons: the preset's text stays; the panel goes.
        $("#lesson-panel").hidden = true;
      });
  lessonSelect.addEventListener("change", showSelectedTitle);
  lessonBtn.addEventListener("click", () => {
    const name = lessonSelect.value;
    if (!name || !canControl) return;
    lessonBtn.disabled = true;
    $("#lesson-summary").hidden = true;
    api("POST", `/api/lessons/${encodeURIComponent(name)}/run`, {})
      .then((cur) => applyLessonCurrent(cur))
      .catch((e) => showError(`lesson ${name}: ${e.message}`))
      .finally(() => {
        lessonBtn.disabled = !canControl;
      });
  });

  const lessonBar = $("#lesson-bar");
  const lessonText = $("#lesson-progress-text");
  let summaryFor = null; // "<name>@<epoch>" whose summary card is shown
  const updateLessonProgress = () => {
    const l = lessonRun;
    if (!l || !(l.duration_s > 0)) {
      lessonBar.value = 0;
      lessonText.textContent = l ? l.state : "no lesson running";
      return;
    }
    const t = Number.isFinite(store.lastT) ? Math.max(store.lastT, state.t_s ?? 0) : state.t_s ?? 0;
    const done = l.state === "done";
    const f = done ? 1 : Math.min(1, Math.max(0, t / l.duration_s));
    lessonBar.value = f;
    const what = { ready: "ready: Start flies it", running: "running", paused: "paused",
      done: "done", idle: "" }[l.state] ?? l.state;
    lessonText.textContent = `${l.name}: ${fmt(done ? l.duration_s : Math.min(t, l.duration_s), 1)}` +
      ` s of ${fmt(l.duration_s, 0)} s · ${what}`;
  };
  const applyLessonState = (l) => {
    const was = lessonRun;
    lessonRun = l && typeof l === "object" && l.name ? { ...l } : null;
    tl.lessonRun = lessonRun;
    if (lessonRun && document.activeElement !== lessonSelect && lessons[lessonRun.name]) {
      lessonSelect.value = lessonRun.name;
      showSelectedTitle();
    }
    if ((was?.name || null) !== (lessonRun?.name || null)) showLesson(shownPreset());
    const key = lessonRun ? `${lessonRun.name}@${state.epoch}` : null;
    if (lessonRun?.state === "done") {
      if (summaryFor !== key) {
        summaryFor = key;
        api("GET", "/api/lessons/current").then(applyLessonCurrent)
          .catch((e) => showError(`lesson summary: ${e.message}`));
      }
    } else if (summaryFor) {
      summaryFor = null;
      $("#lesson-summary").hidden = true;
      tl.summary = null;
    }
    updateLessonProgress();
  };
  // GET /api/lessons/current (or a run's answer): the summary card once the lesson is done.
  const applyLessonCurrent = (cur) => {
    if (!cur || typeof cur !== "object") return;
    if (cur.state !== "done" || !cur.summary) return;
    summaryFor = `${cur.name}@${state.epoch}`;
    renderSummary(cur);
  };
  const renderSummary = (cur) => {
    const lesson = lessons[cur.name] || {};
    const sum = cur.summary;
    tl.summary = cur;
    $("#summary-title").textContent = cur.title || lesson.title || cur.name;
    const claims = Array.isArray(sum.claims) ? sum.claims : [];
    $("#summary-claims tbody").replaceChildren(...claims.map((c) => {
      const tr = el("tr", { class: c.holds ? "holds" : "fails" });
      tr.append(
        el("td", {}, c.text),
        el("td", { class: "num", title: `claimed: ${c.op} ${withUnit(c.value, c.unit)}` },
          withUnit(c.measured, c.unit)),
        el("td", { class: c.holds ? "ok" : "bad", "aria-label": c.holds ? "holds" : "fails" },
          c.holds ? "✓" : "✗"),
      );
      return tr;
    }));
    // Per channel: the RMS tracking error and the median M/M* error, flight and twin.
    const twin = sum.fixed || sum.twin || null;
    const twinName = twinLabel(tl.lastParams, tl.schema);
    const head = el("tr");
    head.append(el("th", { scope: "col" }, "channel"), el("th", { scope: "col" }, "RMS error, flight"));
    if (twin) head.append(el("th", { scope: "col" }, `RMS error, ${twinName}`));
    head.append(el("th", { scope: "col" }, "median |M/M* − 1|, flight"));
    if (twin) head.append(el("th", { scope: "col" }, `median |M/M* − 1|, ${twinName}`));
    $("#summary-channels thead").replaceChildren(head);
    const unitOf = (ch) => (tl.schema || []).find((f) => f.name === ch)?.unit || "";
    $("#summary-channels tbody").replaceChildren(...CHANNELS.filter((ch) => sum[ch]).map((ch) => {
      const tr = el("tr", { "data-channel": ch });
      const pct = (b) => (b && typeof b.median_M_rel_error === "number"
        ? withUnit(100 * b.median_M_rel_error, "%") : "–");
      tr.append(el("th", { scope: "row" }, CH_NAME[ch]),
        el("td", { class: "num" }, withUnit(sum[ch].rms_error, unitOf(ch))));
      if (twin) tr.append(el("td", { class: "num" }, withUnit(twin[ch]?.rms_error, unitOf(ch))));
      tr.append(el("td", { class: "num" }, pct(sum[ch])));
      if (twin) tr.append(el("td", { class: "num" }, pct(twin[ch])));
      return tr;
    }));
    const link = $("#summary-report");
    link.href = cur.report_url || "/api/lessons/current/report.html";
    $("#lesson-summary").hidden = false;
  };

  // --- backfill: a page opened mid-flight gets the flight so far --------------------------------
  let backfilling = false;
  let backfillGen = 0;
  const queued = []; // frames that came while backfilling: [fields, rows]
  async function backfill() {
    const gen = ++backfillGen;
    backfilling = true;
    try {
      const whole = await api("GET", `/api/telemetry/rows?max_rows=${WHOLE_ROWS}`);
      const names = whole?.names;
      const rows = Array.isArray(whole?.rows) ? whole.rows : [];
      if (!Array.isArray(names) || gen !== backfillGen) return;
      const ti = names.indexOf("t_s");
      let recent = { names, rows: [], stride: 1 };
      if (rows.length && ti >= 0 && (whole.stride || 1) > 1) {
        const t1 = rows[rows.length - 1][ti];
        recent = await api("GET",
          `/api/telemetry/rows?max_rows=${RECENT_ROWS}&t0_s=${t1 - RECENT_ROWS * 0.02}`);
        if (gen !== backfillGen) return;
      }
      const r0 = recent.rows.length ? recent.rows[0][ti] : Infinity;
      store.clear();
      store.push(names, rows.filter((r) => r[ti] < r0), whole.stride || 1);
      if (recent.rows.length) store.push(recent.names, recent.rows, recent.stride || 1);
      tl.backfilled = store.count;
    } catch (e) {
      tl.backfillError = e.message; // an older server: the socket's frames only
    } finally {
      if (gen === backfillGen) {
        const last = store.lastT;
        for (const [fields, rows] of queued.splice(0)) {
          const tj = fields.indexOf("t_s");
          const newer = rows.filter((r) => !(r[tj] <= last + 1e-9));
          if (newer.length) store.push(fields, newer);
        }
        backfilling = false;
        statusDirty = true;
      }
    }
  }

  // --- the timeline: paused, the buffered flight; its marks; the cursor in every chart ---------
  let marks = [];
  let cursor = null; // the time shown (s), or null: live
  let serverSpan = null; // [t0, t1] of GET /api/timeline
  let ownCursorAt = -Infinity;
  const tlBox = $("#timeline");
  const slider = $("#timeline-slider");
  const marksEl = $("#timeline-marks");
  const markKinds = { param: "parameter change", lesson: "lesson", preset: "preset", reset: "reset" };
  const applyMarks = (list) => {
    marks = (Array.isArray(list) ? list : []).filter((m) => m && Number.isFinite(m.t_s));
    tl.marks = marks;
    charts?.setMarks(marks);
    drawMarks();
  };
  const span = () => {
    const first = Number.isFinite(store.firstT) ? store.firstT : 0;
    const last = Number.isFinite(store.lastT) ? store.lastT : 0;
    if (!serverSpan) return [first, last];
    return [Math.min(first, serverSpan[0]), Math.max(last, serverSpan[1])];
  };
  const drawMarks = () => {
    const [t0, t1] = span();
    const w = t1 - t0;
    marksEl.replaceChildren(...marks.filter((m) => m.t_s >= t0 && m.t_s <= t1).map((m) => {
      const tick = el("span", {
        class: `tick kind-${m.kind || "param"}`, title: `${fmt(m.t_s, 2)} s · ` +
          `${markKinds[m.kind] || m.kind}: ${m.text || ""}`, "data-t": m.t_s,
      });
      tick.style.left = `${w > 0 ? (100 * (m.t_s - t0)) / w : 0}%`;
      return tick;
    }));
  };
  const updateTimelineRange = () => {
    // The range is the buffered flight; a step is one frame (the state's sample time).
    const [t0, t1] = span();
    const dt = Number.isFinite(state.sample_time_s) ? state.sample_time_s : null;
    slider.min = String(t0);
    slider.max = String(Math.max(t1, t0 + (dt ?? 0)));
    slider.step = dt !== null ? String(dt) : "any";
    $("#timeline-t0").textContent = `${fmt(t0, 1)} s`;
    $("#timeline-t1").textContent = `${fmt(t1, 1)} s`;
    if (cursor === null) slider.value = String(t1);
    drawMarks();
  };
  function loadTimeline() {
    api("GET", "/api/timeline")
      .then((d) => {
        if (!d) return;
        if (Number.isFinite(d.t0_s) && Number.isFinite(d.t1_s)) serverSpan = [d.t0_s, d.t1_s];
        if (Array.isArray(d.marks)) applyMarks(d.marks);
        updateTimelineRange();
      })
      .catch(() => {}); // an older server: no marks; the slider spans what the page holds
  }
  const setCursor = (t) => {
    cursor = typeof t === "number" && Number.isFinite(t) ? t : null;
    tl.cursor = cursor;
    charts?.setCursor(cursor);
    $("#timeline-time").textContent = cursor === null
      ? `t = ${fmt(store.lastT, 2)} s, the newest frame` : `t = ${cursor.toFixed(2)} s`;
  };
  let cursorTimer = null;
  let cursorSentAt = -Infinity;
  const sendCursor = () => {
    clearTimeout(cursorTimer);
    cursorTimer = null;
    if (!canControl || cursor === null) return;
    cursorSentAt = performance.now();
    tl.cursorSent = (tl.cursorSent || 0) + 1;
    api("POST", "/api/timeline", { t_s: cursor }).catch((e) => {
      if (e.status !== 404) showError(`timeline: ${e.message}`);
    });
  };
  slider.addEventListener("input", () => {
    ownCursorAt = performance.now();
    setCursor(Number(slider.value));
    const wait = CURSOR_SEND_MS - (performance.now() - cursorSentAt);
    if (wait <= 0) sendCursor();
    else if (!cursorTimer) cursorTimer = setTimeout(sendCursor, wait);
  });
  slider.addEventListener("change", () => {
    ownCursorAt = performance.now();
    setCursor(Number(slider.value));
    sendCursor();
  });
  const applyTimelineState = (s) => {
    const [t0, t1] = span();
    const paused = state.running === false && t1 > t0; // nothing buffered yet: no timeline
    const had = !tlBox.hidden;
    tlBox.hidden = !paused;
    if (!paused) {
      if (cursor !== null) setCursor(null);
      return;
    }
    if (!had) {
      loadTimeline();
      setCursor(cursor);
    }
    updateTimelineRange();
    // Another controller's scrubbing (or this page's, echoed): follow it unless dragging.
    const ct = s.cursor_t_s;
    if (typeof ct === "number" && performance.now() - ownCursorAt > OWN_CURSOR_MS) {
      slider.value = String(ct);
      setCursor(ct);
    }
  };

  // --- replay: a recording instead of the simulation --------------------------------------------
  let replayName = null; // the file this page opened, until the server names it
  const replayFile = $("#replay-file");
  const replayPick = $("#replay-pick");
  const loadReplayFiles = () =>
    api("GET", "/api/replay/files")
      .then((d) => {
        const list = Array.isArray(d) ? d : Array.isArray(d?.files) ? d.files : [];
        const paths = list.map((f) => (typeof f === "string" ? f : f.path || f.name)).filter(Boolean);
        replayPick.replaceChildren(el("option", { value: "" }, paths.length ? "–" : "(none)"),
          ...paths.map((p) => el("option", { value: p }, p)));
        tl.replayFiles = paths;
      })
      .catch(() => {
        replayPick.replaceChildren(el("option", { value: "" }, "(not available)"));
      });
  $("#btn-replay-open").addEventListener("click", () => {
    if (!canControl) return;
    const file = replayFile.files && replayFile.files[0];
    let req;
    if (file) {
      const form = new FormData();
      form.append("file", file, file.name);
      replayName = file.name;
      req = api("POST", "/api/replay", undefined, { form });
    } else if (replayPick.value) {
      replayName = replayPick.value;
      req = api("POST", "/api/replay", { path: replayPick.value });
    } else {
      showError("replay: choose a telemetry.parquet to upload or one of the lab's files");
      return;
    }
    req.then((d) => {
      if (d && d.state && typeof d.state === "object") applyState(d.state);
      applyMode();
    }).catch((e) => showError(`replay: ${e.message}`));
  });
  $("#btn-replay-stop").addEventListener("click", () => {
    if (!canControl) return;
    api("POST", "/api/replay/stop", {})
      .then(() => {
        replayName = null;
        applyMode();
      })
      .catch((e) => showError(`replay: ${e.message}`));
  });
  replayPick.addEventListener("focus", loadReplayFiles);
  // The file a replay shows: the server's word for it (state `replay`), else what this page
  // opened.
  const replayFileName = () => {
    const r = state.replay;
    const named = typeof r === "string" ? r : r && typeof r === "object"
      ? r.file || r.name || r.path : state.replay_file;
    return named || replayName || "recording";
  };
  function applyMode() {
    const replay = state.mode === "replay";
    tl.mode = state.mode || "live";
    $("#btn-replay-stop").hidden = !replay;
    $("#status-mode").textContent = replay ? `replay: ${replayFileName()}` : "live";
    $("#status-mode").classList.toggle("replay", replay);
    document.body.classList.toggle("replaying", replay);
    statusDirty = true;
  }

  // --- status line ------------------------------------------------------------------------------
  const st = {
    run: $("#status-run"),
    time: $("#status-time"),
    rtf: $("#status-rtf"),
    fault: $("#status-fault"),
    clients: $("#status-clients"),
    preset: $("#status-preset"),
    mode: $("#status-mode"),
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
    // A replay shows the recorded run's preset and seed (when the file names them).
    const shown = state.mode === "replay" && state.replay
      ? { preset: state.replay.scenario ?? "recorded", seed: state.replay.seed }
      : state;
    const seed = shown.seed !== undefined && shown.seed !== null ? `, seed ${shown.seed}` : "";
    st.preset.textContent = `${shown.preset ?? "–"}${seed}`;
    if (!st.mode.textContent || st.mode.textContent === "–") applyMode();
    updateHealth();
    updateLessonProgress();
    if (!tlBox.hidden && cursor === null) updateTimelineRange();
    else if (tlBox.hidden && state.running === false && store.count > 1) applyTimelineState({});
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
          `${who}${names(frozen)}: identification frozen (saturation, ground contact or ` +
          "rotors far from the trim)" });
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
  loadLessons();
  loadReplayFiles();
}

main();
