// The live charts: the paper's figures (Figs. 3-17) plus mass, rotor speeds and wind.
//
// Each chart is declared once in CHARTS below: its panels (stacked subplots sharing the time axis)
// and, per panel, the traces as telemetry field names. Angles are radians in the data and degrees
// on the axes. Every chart is created once with Plotly.newPlot and then updated with Plotly.react
// on a constant `uirevision`, so a user's zoom or pan survives the stream of new data.
//
// Trace names may hold "{twin}" and "{flight}": what the comparison flight and the flight fly
// (e.g. "twin (adaptive, kalman, arx4)"), filled in by ChartSet.setLabels from the parameters.

const DEG = 180 / Math.PI;
const FONT = 'system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif';

// Colours: adaptive flight blue, fixed-gain twin orange, references and models dashed.
const C = {
  adaptive: "#1f5fbf",
  twin: "#f2a541", // drawn wide and under the adaptive flight: visible where the two coincide
  ref: "#222222",
  a1: "#1f5fbf",
  a2: "#2e9e44",
  model: "#777777",
  ideal: "#222222",
  r1: "#1f5fbf",
  r2: "#2e9e44",
  r3: "#c23b22",
  r4: "#8a4fbf",
  limit: "#d62728",
  tether: "#8a4fbf",
};

const CH_LABEL = { roll: "Roll", pitch: "Pitch", yaw: "Yaw", alt: "Altitude" };
const CH_COLOR = { roll: C.r1, pitch: C.r2, yaw: C.r3, alt: C.r4 };
const CHANNELS = ["roll", "pitch", "yaw", "alt"];
const isAngle = (ch) => ch !== "alt";
const respUnit = (ch) => (isAngle(ch) ? "deg" : "m");

// One trace: a telemetry field drawn against t_s (or against `xField`), times `scale`.
function tr(field, name, color, opts = {}) {
  return {
    field,
    name,
    color,
    dash: opts.dash || "solid",
    scale: opts.scale || 1,
    width: opts.width || 1.5,
    xField: opts.xField,
  };
}

function identChart(ch, figA, figB) {
  return {
    id: `chart-id-${ch}`,
    group: "ident",
    title: `${CH_LABEL[ch]}: identified ARX parameters`,
    fig: `Figs. ${figA}-${figB}`,
    panels: [
      {
        yTitle: "a1, a2",
        traces: [tr(`a1_${ch}`, "a1", C.a1), tr(`a2_${ch}`, "a2", C.a2)],
        // The linearised model's values, eq. 22: a1 = -2, a2 = 1.
        hlines: [
          { y: -2, color: C.a1, name: "a1 model = -2" },
          { y: 1, color: C.a2, name: "a2 model = 1" },
        ],
      },
      {
        yTitle: "b1, b2",
        exponent: true,
        traces: [
          tr(`b1_${ch}`, "b1", C.a1),
          tr(`b2_${ch}`, "b2", C.a2),
          tr(`b1_model_${ch}`, "b1 = b2 model (K T²/2)", C.model, { dash: "dash" }),
        ],
      },
    ],
  };
}

// Figs. 11-12 put two channels in one figure; M of roll and pitch (Ixx = Iyy) share a scale, and
// yaw and altitude are close enough to share one too.
function gainPanel(chs, colors) {
  const traces = [];
  chs.forEach((ch, i) => {
    traces.push(
      tr(`M_${ch}`, `M ${ch}`, colors[i]),
      tr(`M_ideal_${ch}`, `M* ${ch}`, colors[i], { dash: "dash", width: 1.2 }),
      tr(`twin_M_${ch}`, `M ${ch}, {twin}`, colors[i], { dash: "dot", width: 1.2 }),
    );
  });
  return { yTitle: "M, M*", traces };
}

function responseChart(ch, fig) {
  const s = isAngle(ch) ? DEG : 1;
  return {
    id: `chart-${ch}`,
    group: "flight",
    title: `${CH_LABEL[ch]} and its reference`,
    fig: `Fig. ${fig}`,
    panels: [
      {
        yTitle: `${ch === "alt" ? "altitude" : ch} (${respUnit(ch)})`,
        traces: [
          tr(`twin_${ch}`, "{twin}", C.twin, { scale: s, width: 3.5 }),
          tr(ch, "{flight}", C.adaptive, { scale: s }),
          tr(`${ch}_ref`, "reference", C.ref, { dash: "dash", scale: s, width: 1.2 }),
        ],
      },
    ],
  };
}

export const CHARTS = [
  responseChart("roll", 13),
  responseChart("pitch", 14),
  responseChart("yaw", 15),
  responseChart("alt", 16),
  {
    id: "chart-rollpitch",
    group: "flight",
    title: "Roll against pitch",
    fig: "Fig. 17",
    xTitle: "roll (deg)",
    panels: [
      {
        yTitle: "pitch (deg)",
        traces: [
          tr("twin_pitch", "{twin}", C.twin,
            { scale: DEG, width: 3.5, xField: "twin_roll" }),
          tr("pitch", "{flight}", C.adaptive, { scale: DEG, xField: "roll" }),
          tr("pitch_ref", "reference", C.ref,
            { dash: "dash", scale: DEG, width: 1.2, xField: "roll_ref" }),
        ],
      },
    ],
  },
  {
    id: "chart-mass",
    group: "flight",
    title: "Mass carried and tether length",
    fig: "eq. 24",
    panels: [
      {
        yTitle: "mass (kg)",
        traces: [
          tr("twin_mass_kg", "mass, {twin}", C.twin, { width: 3.5 }),
          tr("mass_kg", "mass, {flight}", C.adaptive),
        ],
        y2: {
          title: "tether (m)",
          traces: [tr("tether_length_m", "tether length", C.tether, { dash: "dash" })],
        },
      },
    ],
  },
  {
    id: "chart-M-rollpitch",
    group: "gain",
    title: "Adaptive gain M and ideal M*: roll, pitch",
    fig: "Fig. 11",
    panels: [gainPanel(["roll", "pitch"], [C.adaptive, C.a2])],
  },
  {
    id: "chart-M-yawalt",
    group: "gain",
    title: "Adaptive gain M and ideal M*: yaw, altitude",
    fig: "Fig. 12",
    panels: [gainPanel(["yaw", "alt"], [C.r3, C.r4])],
  },
  {
    id: "chart-health",
    group: "health",
    title: "Estimator health: covariance trace and a-priori residuals",
    fig: "",
    panels: [
      {
        yTitle: "trace(P)",
        log: true,
        traces: [
          ...CHANNELS.map((ch) => tr(`trace_P_${ch}`, `${ch}`, CH_COLOR[ch])),
          ...CHANNELS.map((ch) =>
            tr(`twin_trace_P_${ch}`, `${ch}, {twin}`, CH_COLOR[ch], { dash: "dot", width: 1.2 })),
        ],
      },
      {
        yTitle: "residual (deg)",
        traces: ["roll", "pitch", "yaw"].map((ch) =>
          tr(`residual_${ch}`, `residual ${ch}`, CH_COLOR[ch], { scale: DEG, width: 1.2 })),
        y2: {
          title: "altitude (m)",
          traces: [tr("residual_alt", "residual altitude", C.r4, { width: 1.2 })],
        },
      },
    ],
  },
  identChart("roll", 3, 4),
  identChart("pitch", 5, 6),
  identChart("yaw", 7, 8),
  identChart("alt", 9, 10),
  {
    id: "chart-rotors",
    group: "vehicle",
    title: "Rotor speeds and the saturation limit",
    fig: "",
    omegaLimit: true,
    panels: [
      {
        yTitle: "ω (rad/s)",
        traces: [1, 2, 3, 4].map((i) =>
          tr(`omega_${i}_radps`, `rotor ${i}`, C[`r${i}`], { width: 1.2 }),
        ),
      },
    ],
  },
  {
    id: "chart-wind",
    group: "vehicle",
    title: "Wind at the vehicle",
    fig: "",
    panels: [
      {
        yTitle: "wind (m/s)",
        traces: [
          tr("wind_x_mps", "x (north)", C.r1),
          tr("wind_y_mps", "y (west)", C.r2),
          tr("wind_z_mps", "z (up)", C.r3),
        ],
      },
    ],
  },
];

const AXIS = {
  gridcolor: "#e6e8eb",
  linecolor: "#9aa0a6",
  zeroline: false,
  ticks: "outside",
  ticklen: 3,
  tickcolor: "#9aa0a6",
  title: { standoff: 4 },
  nticks: 7,
  ticklabeloverflow: "allow", // skips plotly's per-redraw label overflow pass
};

function baseLayout(spec) {
  const n = spec.panels.length;
  const gap = 0.08;
  const h = (1 - gap * (n - 1)) / n;
  const layout = {
    font: { family: FONT, size: 11, color: "#1d2125" },
    margin: { l: 64, r: spec.panels.some((p) => p.y2) ? 62 : 12, t: 6, b: 34 },
    paper_bgcolor: "#ffffff",
    plot_bgcolor: "#ffffff",
    showlegend: false,
    hovermode: spec.xTitle ? "closest" : "x",
    hoverlabel: { font: { family: FONT, size: 11 } },
    uirevision: "tetherlab",
    shapes: [],
    annotations: [],
  };
  spec.panels.forEach((p, i) => {
    const sfx = i === 0 ? "" : String(i + 1);
    const top = 1 - i * (h + gap);
    layout[`yaxis${sfx}`] = {
      ...AXIS,
      domain: [Math.max(0, top - h), top],
      title: { text: p.yTitle, standoff: 4 },
      exponentformat: p.log ? "power" : p.exponent ? "e" : "B",
      anchor: `x${sfx}`,
    };
    if (p.log) layout[`yaxis${sfx}`].type = "log";
    const last = i === n - 1;
    layout[`xaxis${sfx}`] = {
      ...AXIS,
      anchor: `y${sfx}`,
      showticklabels: last,
      title: last ? { text: spec.xTitle || "t (s)", standoff: 2 } : undefined,
    };
    if (i > 0) layout[`xaxis${sfx}`].matches = "x";
    for (const hl of p.hlines || []) {
      layout.shapes.push({
        type: "line", xref: `x${sfx} domain`, x0: 0, x1: 1, yref: `y${sfx}`, y0: hl.y, y1: hl.y,
        line: { color: hl.color, width: 1.2, dash: "dash" }, layer: "below",
      });
    }
    if (p.y2) {
      layout[`yaxis${n + 1}`] = {
        ...AXIS,
        overlaying: `y${sfx}`,
        anchor: `x${sfx}`,
        side: "right",
        title: { text: p.y2.title, standoff: 4 },
        gridcolor: "rgba(0,0,0,0)",
      };
    }
  });
  return layout;
}

const DEFAULT_LABELS = { twin: "twin", flight: "flight" };

// Down-sampling to the chart's pixel width: a time trace keeps, per bucket of PX_PER_BUCKET
// pixels, its smallest and largest sample (in time order), so peaks and noise bands stay exactly
// where they are while a 1000-sample window costs a few hundred points. A chart about 500 px wide
// cannot show more anyway, and plotly's cost grows with the points drawn.
const PX_PER_BUCKET = 4;
const MIN_BUCKETS = 60;

function minMax(t, y, buckets) {
  const n = y.length;
  if (n <= 2 * buckets) return { x: t, y };
  const xs = new Float64Array(2 * buckets);
  const ys = new Float64Array(2 * buckets);
  let k = 0;
  for (let b = 0; b < buckets; b++) {
    const i0 = Math.floor((b * n) / buckets);
    const i1 = Math.floor(((b + 1) * n) / buckets);
    let lo = -1;
    let hi = -1;
    for (let i = i0; i < i1; i++) {
      const v = y[i];
      if (v !== v) continue; // NaN
      if (lo < 0 || v < y[lo]) lo = i;
      if (hi < 0 || v > y[hi]) hi = i;
    }
    if (lo < 0) {
      xs[k] = t[i0];
      ys[k++] = NaN; // a gap stays a gap
      continue;
    }
    const a = Math.min(lo, hi);
    const z = Math.max(lo, hi);
    xs[k] = t[a];
    ys[k++] = y[a];
    if (z !== a) {
      xs[k] = t[z];
      ys[k++] = y[z];
    }
  }
  return { x: xs.subarray(0, k), y: ys.subarray(0, k) };
}

// An x-y trace (roll against pitch): every k-th sample, at most `max` of them.
function strided(x, y, max) {
  const n = y.length;
  if (n <= max) return { x, y };
  const k = Math.ceil(n / max);
  const m = Math.ceil(n / k);
  const xs = new Float64Array(m);
  const ys = new Float64Array(m);
  for (let i = n - 1 - (m - 1) * k, j = 0; j < m; i += k, j++) {
    xs[j] = x[Math.max(i, 0)];
    ys[j] = y[Math.max(i, 0)];
  }
  return { x: xs, y: ys };
}

// A trace name with its "{twin}" / "{flight}" filled in.
function fill(name, labels) {
  return name.replace(/\{(twin|flight)\}/g, (_, k) => labels[k] ?? DEFAULT_LABELS[k]);
}

function escapeHtml(text) {
  return String(text).replace(/[&<>"']/g, (ch) => `&#${ch.charCodeAt(0)};`);
}

// Trace objects without data, in the order they are drawn; `axes` tells plotly the subplot.
function traceTemplates(spec, labels = DEFAULT_LABELS) {
  const out = [];
  const y2 = `y${spec.panels.length + 1}`; // the right-hand axis, when a panel has one
  spec.panels.forEach((p, i) => {
    const sfx = i === 0 ? "" : String(i + 1);
    for (const t of p.traces) out.push({ t, xaxis: `x${sfx}`, yaxis: `y${sfx}` });
    if (p.y2) for (const t of p.y2.traces) out.push({ t, xaxis: `x${sfx}`, yaxis: y2 });
  });
  return out.map(({ t, xaxis, yaxis }) => ({
    spec: t,
    plotly: {
      type: "scatter",
      mode: "lines",
      name: fill(t.name, labels),
      meta: t.field,
      xaxis,
      yaxis,
      line: { color: t.color, width: t.width, dash: t.dash, simplify: true },
      hovertemplate: `${escapeHtml(fill(t.name, labels))}: %{y:.4~g}<extra></extra>`,
    },
  }));
}

function legendHtml(spec, labels = DEFAULT_LABELS) {
  const items = [];
  for (const p of spec.panels) {
    const all = [...p.traces, ...(p.y2 ? p.y2.traces : [])];
    for (const t of all) {
      items.push({ name: t.name, color: t.color, dash: t.dash, field: t.field, width: t.width });
    }
    for (const hl of p.hlines || []) items.push({ name: hl.name, color: hl.color, dash: "dash" });
  }
  if (spec.omegaLimit) items.push({ name: "ω max (saturation)", color: C.limit, dash: "dash" });
  const dashArray = { solid: "", dash: "5 3", dot: "1.5 2.5" };
  return items
    .map((it) => {
      const da = dashArray[it.dash] ? ` stroke-dasharray="${dashArray[it.dash]}"` : "";
      const data = it.field ? ` data-field="${it.field}"` : "";
      return (
        `<span class="key"${data}><svg width="22" height="8" aria-hidden="true">` +
        `<line x1="1" y1="4" x2="21" y2="4" stroke="${it.color}" ` +
        `stroke-width="${Math.max(2, it.width || 2)}"${da}/></svg>` +
        `${escapeHtml(fill(it.name, labels))}</span>`
      );
    })
    .join("");
}

export class ChartSet {
  // containers: {groupName: element}; Plotly: the plotly.js global.
  constructor(Plotly, containers, specs = CHARTS) {
    this.Plotly = Plotly;
    this.charts = [];
    for (const spec of specs) {
      const host = containers[spec.group];
      if (!host) continue;
      const fig = document.createElement("figure");
      fig.className = "card";
      const figNote = spec.fig ? ` <span class="fig">${spec.fig}</span>` : "";
      fig.innerHTML =
        `<figcaption><h3>${spec.title}${figNote}</h3>` +
        `<div class="legend">${legendHtml(spec)}</div></figcaption>` +
        `<div class="chart${spec.panels.length > 1 ? " tall" : ""}" id="${spec.id}" ` +
        `role="img" aria-label="${spec.title}"></div>`;
      host.appendChild(fig);
      const div = fig.querySelector(".chart");
      this.charts.push({
        spec,
        div,
        fig,
        layout: baseLayout(spec),
        templates: traceTemplates(spec),
        drawnVersion: -1,
        drawnT: NaN,
        drawnAt: -Infinity,
        boostUntil: 0,
        draws: 0,
        visible: true,
        layoutDirty: false,
      });
    }
    this._observe();
  }

  // One Plotly.newPlot per chart, empty; data arrive through draw().
  init() {
    for (const c of this.charts) {
      const data = c.templates.map((tp) => ({ ...tp.plotly, x: [], y: [] }));
      this.Plotly.newPlot(c.div, data, c.layout, {
        responsive: true,
        displaylogo: false,
        modeBarButtonsToRemove: ["select2d", "lasso2d"],
      });
    }
  }

  _observe() {
    if (!("IntersectionObserver" in window)) return;
    const byDiv = new Map(this.charts.map((c) => [c.div, c]));
    this.observer = new IntersectionObserver(
      (entries) => {
        for (const e of entries) {
          const c = byDiv.get(e.target);
          if (c) c.visible = e.isIntersecting;
        }
      },
      { rootMargin: "150px" },
    );
    for (const c of this.charts) this.observer.observe(c.div);
    if ("ResizeObserver" in window) {
      this.resizer = new ResizeObserver((entries) => {
        for (const e of entries) {
          const c = byDiv.get(e.target);
          if (c) c.width = e.contentRect.width;
        }
      });
      for (const c of this.charts) this.resizer.observe(c.div);
    }
  }

  // Parameters that change chart decorations (the rotor-speed limit line).
  setParams(params) {
    if (!params || typeof params.omega_max_radps !== "number") return;
    for (const c of this.charts) {
      if (!c.spec.omegaLimit) continue;
      if (c.omegaMax === params.omega_max_radps) continue;
      c.omegaMax = params.omega_max_radps;
      c.layout = {
        ...c.layout,
        shapes: [
          {
            type: "line", xref: "x domain", x0: 0, x1: 1, yref: "y",
            y0: c.omegaMax, y1: c.omegaMax, line: { color: C.limit, width: 1.5, dash: "dash" },
          },
        ],
        annotations: [
          {
            xref: "x domain", x: 1, xanchor: "right", yref: "y", y: c.omegaMax, yanchor: "bottom",
            text: `ω max ${c.omegaMax.toFixed(0)} rad/s`, showarrow: false,
            font: { color: C.limit, size: 10 },
          },
        ],
      };
      c.layoutDirty = true;
    }
  }

  // What the flight and the twin fly, for the legends and trace names: {twin, flight}.
  setLabels(labels) {
    const next = { ...DEFAULT_LABELS, ...(this.labels || {}), ...labels };
    if (this.labels && next.twin === this.labels.twin && next.flight === this.labels.flight) return;
    this.labels = next;
    for (const c of this.charts) {
      c.templates = traceTemplates(c.spec, next);
      c.fig.querySelector(".legend").innerHTML = legendHtml(c.spec, next);
      c.layoutDirty = true;
    }
    if (this.schemaNames) this.setSchema(this.schemaNames);
  }

  // Grey out legend keys whose field the server's schema does not have (e.g. no twin).
  setSchema(names) {
    this.schemaNames = names;
    const have = new Set(names);
    for (const c of this.charts) {
      for (const el of c.fig.querySelectorAll(".key[data-field]")) {
        el.classList.toggle("absent", !have.has(el.dataset.field));
      }
    }
  }

  // Redraw charts whose data or decorations changed, stalest first, until `budgetMs` of work is
  // done (at least one chart per call). With a fast machine every visible chart is redrawn on
  // every call; on a slow one the visible charts take turns instead of stalling the page. Charts
  // scrolled out of view are refreshed at most every `hiddenEveryMs`, when nothing visible is
  // due; one left behind for five times that queues with the visible ones, so a busy page never
  // starves it. Returns the charts drawn.
  draw(store, { now = performance.now(), budgetMs = 16, hiddenEveryMs = 2000 } = {}) {
    const due = [];
    for (const c of this.charts) {
      if (c.drawnVersion === store.version && !c.layoutDirty) continue;
      const boosted = c.boostUntil > now;
      const empty = c.draws === 0 || !c.hasData;
      if (!c.visible && !boosted && !empty && now - c.drawnAt < hiddenEveryMs) continue;
      // Priority: what the user is changing, then charts with nothing drawn yet (none stays
      // empty for long), then the visible ones, stalest first; charts out of view come last
      // unless they have waited five refresh intervals.
      const starved = now - c.drawnAt > 5 * hiddenEveryMs;
      const rank = boosted ? 0 : empty && store.count ? 1 : c.visible || starved ? 2 : 3;
      due.push({ c, boosted, rank });
    }
    if (!due.length) return 0;
    due.sort((a, b) => (a.rank - b.rank) || (a.c.drawnAt - b.c.drawnAt) || 0);
    const t0 = performance.now();
    let drawn = 0;
    for (const { c, boosted, rank } of due) {
      if (drawn > 0 && !boosted && performance.now() - t0 >= budgetMs) break;
      if (drawn > 0 && rank === 3) break; // out of view: only when nothing else was due
      const buckets = Math.max(MIN_BUCKETS, Math.floor(this._plotWidth(c) / PX_PER_BUCKET));
      const t = store.series("t_s");
      const data = c.templates.map((tp) => {
        const sp = tp.spec;
        const y = store.series(sp.field, sp.scale);
        const xy = sp.xField
          ? strided(store.series(sp.xField, sp.scale), y, 2 * buckets)
          : minMax(t, y, buckets);
        return { ...tp.plotly, x: xy.x, y: xy.y };
      });
      const c0 = performance.now();
      this.Plotly.react(c.div, data, c.layout);
      this.onChartDrawn?.(c.spec.id, performance.now() - c0);
      c.drawnVersion = store.version;
      c.hasData = store.count > 0;
      c.drawnT = store.count ? store.lastT : NaN;
      c.drawnAt = now;
      c.draws++;
      c.layoutDirty = false;
      drawn++;
    }
    return drawn;
  }

  // The plotting area's width in CSS pixels, as last measured (ResizeObserver), so that reading it
  // never forces a layout between two charts' updates.
  _plotWidth(c) {
    if (!(c.width > 0)) c.width = c.div.clientWidth || 500;
    return Math.max(100, c.width - (c.layout.margin?.l || 0) - (c.layout.margin?.r || 0));
  }

  // Draw these charts first for the next `ms`: they show what the user is changing right now, so
  // they follow a dragged slider at the full redraw rate.
  boost(ids, ms = 1500) {
    const until = performance.now() + ms;
    for (const c of this.charts) if (ids.includes(c.spec.id)) c.boostUntil = until;
  }

  // Every telemetry field the charts plot (y and x), once each.
  fields() {
    const out = new Set();
    for (const c of this.charts) {
      for (const tp of c.templates) {
        out.add(tp.spec.field);
        if (tp.spec.xField) out.add(tp.spec.xField);
      }
    }
    return [...out];
  }

  // The time (t_s) of the newest sample each chart plots.
  plottedT() {
    const out = {};
    for (const c of this.charts) out[c.spec.id] = c.drawnT;
    return out;
  }

  // How many times each chart has been redrawn.
  drawCounts() {
    const out = {};
    for (const c of this.charts) out[c.spec.id] = c.draws;
    return out;
  }

  // Total points plotted per chart, as plotly holds them.
  pointCounts() {
    const out = {};
    for (const c of this.charts) {
      let n = 0;
      for (const t of c.div.data || []) n += t.y ? t.y.length : 0;
      out[c.spec.id] = n;
    }
    return out;
  }
}
