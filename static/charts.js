// The live charts, built from the server's figure definitions (GET /api/figures, app/figures.py:
// the same ones report.html draws). Each definition gives the chart's panels (stacked subplots
// sharing the x axis), per panel the traces as telemetry field names with their labels, colours and
// display scales (radians to degrees, from the schema's units), the axis titles with their units,
// the model lines and the limit lines. Nothing about a figure is written here.
//
// Keeping up with 50 Hz: one Plotly.react of a two-panel chart costs 10-20 ms, most of it in
// plotly's axes (ticks, labels, their text measurements), so a page of 15 charts cannot be fully
// redrawn ten times a second. Charts therefore own their axis ranges: the time axis moves on in
// steps (a few seconds of sim time, staggered between charts) and the value axes only widen when
// the data leave them or narrow when the data use half of them. While a chart's ranges stay put its
// lines are redrawn on the chart's line canvas (see strokeTrace) through plotly's own axis
// mappings (well under a millisecond), and the chart's `data` is updated to match; a full Plotly.react happens
// only when a range, a label or a decoration changes. A user's zoom or pan turns the range keeping
// off for that chart (it then keeps the user's ranges) until a double-click autoscales it again.
//
// Trace labels may hold "{twin}" and "{flight}": what the comparison flight and the flight fly
// (e.g. "twin (adaptive, kalman, arx4)"), filled in by ChartSet.setLabels from the parameters.
//
// The time window: each chart shows the last 20 s, the last 60 s or the whole flight (one setting
// for every chart, and a select per chart that overrides it). Paused, a cursor time (the page's
// timeline) draws a vertical line in every chart and puts the values at that time in the legends;
// a chart whose window does not hold the cursor moves its window to centre it. The canvas also
// carries what the definitions add to the lines: the shaded band around a trace (M* +- 5 %), the
// markers where a flag rises (the twin's first fault, the band binding, identification frozen)
// and the timeline's marks (parameter changes, lessons, presets, resets). The modebar's PNG and
// SVG buttons export all of it: the chart is drawn afresh by plotly with the band as a filled
// trace and the vertical lines as shapes.

import { derivedValues, markerKey } from "./store.js";

const FONT = 'system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif';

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

// The time axis moves on in steps of STEP_WALL_S seconds of wall-clock time (times the speed), so
// that its ticks, and with them the chart's full redraw, change rarely.
const STEP_WALL_S = 3;
// A value axis is narrowed once its data use less than this share of it.
const SHRINK_BELOW = 0.5;
const PAD = 0.08; // share of the data's span added on each side of a new value range
const GROW = 0.25; // the same, on a side the data have just crossed

// Panel i draws on x{i+1}/y{i+1} ("x"/"y" for the first); these are the suffixes.
function panelAxes(n) {
  return Array.from({ length: n }, (_, i) => (i === 0 ? "" : String(i + 1)));
}

// Each panel's right-hand axis ("y3" ...: numbered after the panels'), or null.
function rightAxes(fig) {
  let k = fig.panels.length;
  return fig.panels.map((p) => (p.right_title ? `y${++k}` : null));
}

function baseLayout(fig) {
  const n = fig.panels.length;
  const gap = 0.08;
  const h = (1 - gap * (n - 1)) / n;
  const sfx = panelAxes(n);
  const rights = rightAxes(fig);
  const layout = {
    font: { family: FONT, size: 11, color: "#1d2125" },
    margin: { l: 64, r: fig.panels.some((p) => p.right_title) ? 62 : 12, t: 6, b: 34 },
    paper_bgcolor: "#ffffff",
    plot_bgcolor: "#ffffff",
    showlegend: false,
    hovermode: fig.panels.some((p) => p.traces.some((t) => t.x_field)) ? "closest" : "x",
    hoverlabel: { font: { family: FONT, size: 11 } },
    uirevision: "tetherlab",
    shapes: [],
    annotations: [],
  };
  fig.panels.forEach((p, i) => {
    const top = 1 - i * (h + gap);
    layout[`yaxis${sfx[i]}`] = {
      ...AXIS,
      domain: [Math.max(0, top - h), top],
      title: { text: p.y_title, standoff: 4 },
      exponentformat: p.log ? "power" : p.exponent ? "e" : "B",
      anchor: `x${sfx[i]}`,
    };
    if (p.log) layout[`yaxis${sfx[i]}`].type = "log";
    const last = i === n - 1;
    layout[`xaxis${sfx[i]}`] = {
      ...AXIS,
      anchor: `y${sfx[i]}`,
      showticklabels: last,
      title: last ? { text: fig.x_title, standoff: 2 } : undefined,
    };
    if (i > 0) layout[`xaxis${sfx[i]}`].matches = "x";
    for (const ml of p.model_lines) {
      layout.shapes.push({
        type: "line", xref: `x${sfx[i]} domain`, x0: 0, x1: 1, yref: `y${sfx[i]}`,
        y0: ml.value, y1: ml.value, line: { color: ml.colour, width: 1.2, dash: "dash" },
        layer: "below",
      });
    }
    if (rights[i]) {
      layout[`yaxis${rights[i].slice(1)}`] = {
        ...AXIS,
        overlaying: `y${sfx[i]}`,
        anchor: `x${sfx[i]}`,
        side: "right",
        title: { text: p.right_title, standoff: 4 },
        gridcolor: "rgba(0,0,0,0)",
      };
    }
  });
  return layout;
}

const DEFAULT_LABELS = { twin: "twin", flight: "flight" };
// The chart of a plot's div, for the modebar's export buttons.
const CHART_OF = new WeakMap();
const EXPORT_PX = { width: 1200, height: 560, tallHeight: 800 };
const plotConfig = (Plotly) => ({
  responsive: true,
  displaylogo: false,
  modeBarButtonsToRemove: ["select2d", "lasso2d", "toImage"],
  modeBarButtonsToAdd: ["png", "svg"].map((format) => ({
    name: `download-${format}`,
    title: `Download as ${format.toUpperCase()} (every line, band and marker)`,
    icon: Plotly.Icons?.[format === "png" ? "camera" : "disk"] || Plotly.Icons?.camera,
    click: (gd) => {
      const hit = CHART_OF.get(gd);
      if (hit) hit.set.exportChart(hit.c.fig.id, format, { download: true });
    },
  })),
});
// The windows a chart may show, in seconds (Infinity: the whole flight).
export const WINDOWS = [
  [20, "20 s"],
  [60, "60 s"],
  [Infinity, "whole flight"],
];
const MARK_COLOURS = { param: "#5b636b", lesson: "#1f5fbf", preset: "#8a4fbf", reset: "#1d2125" };
const CURSOR_COLOUR = "#111111";
// How often a chart's legend values (live figures) are refreshed, in ms.
const LEGEND_EVERY_MS = 250;

// A number to 4 significant digits, as the legends show it.
export function fmtValue(v) {
  if (typeof v !== "number" || !Number.isFinite(v)) return "–";
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a >= 1e5 || a < 1e-3) return v.toExponential(2);
  return String(Number(v.toPrecision(4)));
}

// The colour with an alpha (from "#rrggbb").
function withAlpha(colour, alpha) {
  const m = /^#([0-9a-f]{6})$/i.exec(colour || "");
  if (!m) return `rgba(120,120,120,${alpha})`;
  const n = parseInt(m[1], 16);
  return `rgba(${n >> 16},${(n >> 8) & 255},${n & 255},${alpha})`;
}

// The index of the sample of sorted `t` nearest to `x` (-1 for none).
function nearest(t, x) {
  const n = t.length;
  if (!n) return -1;
  let lo = 0;
  let hi = n - 1;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (t[mid] < x) lo = mid + 1;
    else hi = mid;
  }
  return lo > 0 && Math.abs(t[lo - 1] - x) <= Math.abs(t[lo] - x) ? lo - 1 : lo;
}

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

// The smallest and largest finite value (positive only, on a log axis) of `arrays` and `extra`.
function extent(arrays, extra, log) {
  let lo = Infinity;
  let hi = -Infinity;
  const take = (v) => {
    if (!(v === v) || v === Infinity || v === -Infinity || (log && v <= 0)) return;
    if (v < lo) lo = v;
    if (v > hi) hi = v;
  };
  for (const a of arrays) for (let i = 0; i < a.length; i++) take(a[i]);
  for (const v of extra) take(v);
  return lo <= hi ? [lo, hi] : null;
}

// A value axis's range (log10 units on a log axis, as plotly's), kept while the data fit in it
// and use at least SHRINK_BELOW of it; otherwise the data's span padded by PAD (GROW on a side
// the data crossed).
function valueRange(current, ext, log) {
  if (!ext) return current;
  const [lo, hi] = log ? [Math.log10(ext[0]), Math.log10(ext[1])] : ext;
  if (current) {
    const [c0, c1] = current;
    if (lo >= c0 && hi <= c1 && hi - lo >= SHRINK_BELOW * (c1 - c0)) return current;
  }
  // A constant signal (the calm air's wind, 0): a tenth of its size, or one unit about zero,
  // not a span of rounding that labels the axis in pico-units.
  const flat = log ? Math.max(Math.abs(hi) * 0.1, 0.5) : Math.abs(hi) * 0.1 || 1;
  const span = hi - lo || flat;
  // A side the data just crossed gets more room: a signal that keeps growing (the climb, the
  // mass) then crosses it again less often.
  const below = current && lo < current[0] ? GROW : PAD;
  const above = current && hi > current[1] ? GROW : PAD;
  return [lo - below * span, hi + above * span];
}

// A step of sim time ("nice": 1, 2 or 5 times a power of ten) of at least `s` seconds.
function niceStep(s) {
  const p = 10 ** Math.floor(Math.log10(s));
  for (const m of [1, 2, 5, 10]) if (m * p >= s) return m * p;
  return 10 * p;
}

// A trace name with its "{twin}" / "{flight}" filled in.
function fill(name, labels) {
  return name.replace(/\{(twin|flight)\}/g, (_, k) => labels[k] ?? DEFAULT_LABELS[k]);
}

function escapeHtml(text) {
  return String(text).replace(/[&<>"']/g, (ch) => `&#${ch.charCodeAt(0)};`);
}

// Trace objects without data, in the order they are drawn; `xaxis`/`yaxis` name the subplot.
function traceTemplates(fig, labels = DEFAULT_LABELS) {
  const sfx = panelAxes(fig.panels.length);
  const rights = rightAxes(fig);
  const out = [];
  fig.panels.forEach((p, i) => {
    for (const t of p.traces) {
      const yaxis = t.right ? rights[i] : `y${sfx[i]}`;
      out.push({
        spec: t,
        plotly: {
          type: "scatter",
          mode: "lines",
          name: fill(t.label, labels),
          meta: t.field,
          xaxis: `x${sfx[i]}`,
          yaxis,
          line: { color: t.colour, width: t.width_px, dash: t.dash, simplify: true },
          hovertemplate: `${escapeHtml(fill(t.label, labels))}: %{y:.4~g}<extra></extra>`,
        },
      });
    }
  });
  return out;
}

// What a marker marks, for the legend: "first fault", "band holds M", "frozen".
function markerKind(m) {
  if (/fault/.test(m.field)) return m.first_only ? "twin's first fault" : "fault";
  if (/band_hit/.test(m.field)) return "band holds M";
  if (/frozen/.test(m.field)) return "identification frozen";
  return m.label;
}

function legendHtml(fig, labels = DEFAULT_LABELS) {
  const items = [];
  for (const p of fig.panels) {
    for (const t of p.traces) {
      const { label: name, colour: color, dash, field, width_px: width } = t;
      items.push({ name, color, dash, field, width });
    }
    for (const ml of p.model_lines) items.push({ name: ml.label, color: ml.colour, dash: "dash" });
    if (p.band) items.push({ name: p.band.label, color: p.band.colour, band: true });
  }
  if (fig.limit) items.push({ name: fig.limit.label, color: fig.limit.colour, dash: "dash" });
  const seen = new Set();
  for (const m of fig.markers || []) {
    if (seen.has(m.colour)) continue; // one key per colour: the lines are labelled on the chart
    seen.add(m.colour);
    items.push({ name: markerKind(m), color: m.colour, dash: "dot", marker: true });
  }
  const dashArray = { solid: "", dash: "5 3", dot: "1.5 2.5" };
  return items
    .map((it) => {
      const da = dashArray[it.dash] ? ` stroke-dasharray="${dashArray[it.dash]}"` : "";
      const data = it.field ? ` data-field="${escapeHtml(it.field)}"` : "";
      const mark = it.band
        ? `<rect x="1" y="0" width="20" height="8" fill="${escapeHtml(withAlpha(it.color, 0.18))}"/>`
        : it.marker
          ? `<line x1="11" y1="0" x2="11" y2="8" stroke="${escapeHtml(it.color)}" stroke-width="1.5"/>`
          : `<line x1="1" y1="4" x2="21" y2="4" stroke="${escapeHtml(it.color)}" ` +
            `stroke-width="${Math.max(2, it.width || 2)}"${da}/>`;
      const value = it.field ? ` <b class="v" aria-live="off"></b>` : "";
      return (
        `<span class="key"${data}><svg width="22" height="8" aria-hidden="true">${mark}</svg>` +
        `${escapeHtml(fill(it.name, labels))}${value}</span>`
      );
    })
    .join("");
}

// The lines are drawn on a canvas of the chart's own, between plotly's plot and its hover layer,
// and plotly's SVG lines are hidden. Under GPU rasterisation without a GPU (SwiftShader: the
// WebGL of the 3D view brings it) the antialiased SVG strokes were the page's dearest work: a
// redraw of two charts cost the GPU process ~150 ms per frame, of which ~140 ms went on the lines
// (hidden, ~15 ms). A canvas read back often (`willReadFrequently`) is drawn by the CPU instead,
// in well under a millisecond, and only handed over as a picture.
// `?lines=svg` on the page's address keeps plotly's SVG lines (for scripts/redraw_bench.py).
const SVG_LINES = new URLSearchParams(window.location.search).get("lines") === "svg";
const HIDE_SVG_LINES = ".chart .scatterlayer .js-line { visibility: hidden; }";

// plotly's dash patterns (Drawing.dashStyle), in multiples of the line width (at least 3 px).
const DASHES = { solid: [], dot: [1, 1], dash: [3, 3], longdash: [5, 5], dashdot: [3, 1, 1, 1] };

// A line's points in the axes' pixels: move(px, py) where a stretch starts (the first point, and
// after a gap: a non-finite value), line(px, py) along it.
function eachPoint(xa, ya, x, y, move, line) {
  let pen = false;
  for (let i = 0; i < y.length; i++) {
    const px = xa.c2p(x[i]);
    const py = ya.c2p(y[i]);
    if (!Number.isFinite(px) || !Number.isFinite(py)) {
      pen = false;
      continue;
    }
    (pen ? line : move)(px, py);
    pen = true;
  }
}

// Stroke one trace through plotly's axis mappings (the subplot's pixels, offset in the chart),
// clipped to its subplot and broken at gaps, as plotly draws it.
function strokeTrace(ctx, xa, ya, d) {
  const { x, y } = d;
  const ox = xa._offset;
  const oy = ya._offset;
  ctx.save();
  ctx.beginPath();
  ctx.rect(ox, oy, xa._length, ya._length);
  ctx.clip();
  ctx.beginPath();
  eachPoint(xa, ya, x, y, (px, py) => ctx.moveTo(ox + px, oy + py),
    (px, py) => ctx.lineTo(ox + px, oy + py));
  const width = d.line.width;
  const unit = Math.max(width, 3);
  ctx.setLineDash((DASHES[d.line.dash] || []).map((k) => k * unit));
  ctx.lineWidth = width;
  ctx.strokeStyle = d.line.color;
  ctx.stroke();
  ctx.restore();
}

// The band around a trace, y * (1 +- rel), filled on the canvas.
function fillBand(ctx, xa, ya, b) {
  const ox = xa._offset;
  const oy = ya._offset;
  const pts = [];
  for (let i = 0; i < b.x.length; i++) {
    const px = xa.c2p(b.x[i]);
    const hi = ya.c2p(b.y[i] * (1 + b.rel));
    const lo = ya.c2p(b.y[i] * (1 - b.rel));
    if (Number.isFinite(px) && Number.isFinite(hi) && Number.isFinite(lo)) pts.push([px, hi, lo]);
  }
  if (pts.length < 2) return;
  ctx.save();
  ctx.beginPath();
  ctx.rect(ox, oy, xa._length, ya._length);
  ctx.clip();
  ctx.beginPath();
  pts.forEach(([px, hi], i) => (i ? ctx.lineTo : ctx.moveTo).call(ctx, ox + px, oy + hi));
  for (let i = pts.length - 1; i >= 0; i--) ctx.lineTo(ox + pts[i][0], oy + pts[i][2]);
  ctx.closePath();
  ctx.fillStyle = withAlpha(b.colour, 0.14);
  ctx.fill();
  ctx.restore();
}

// A vertical line at time v.t across every panel, with its label at the top of the first.
function strokeVertical(ctx, panels, v) {
  panels.forEach(([xa, ya], k) => {
    const px = xa._offset + xa.c2p(v.t);
    if (!Number.isFinite(px) || px < xa._offset - 0.5 || px > xa._offset + xa._length + 0.5) return;
    ctx.save();
    ctx.beginPath();
    ctx.moveTo(px, ya._offset);
    ctx.lineTo(px, ya._offset + ya._length);
    ctx.setLineDash(v.dash);
    ctx.lineWidth = v.width;
    ctx.strokeStyle = v.colour;
    ctx.stroke();
    if (k === 0 && v.label) {
      ctx.font = `${v.cursor ? "600 " : ""}10px ${FONT}`;
      ctx.fillStyle = v.colour;
      const w = ctx.measureText(v.label).width;
      const right = px + 3 + w > xa._offset + xa._length;
      ctx.fillText(v.label, right ? px - 3 - w : px + 3, ya._offset + (v.cursor ? 10 : 20));
    }
    ctx.restore();
  });
}

function dot(ctx, d) {
  if (!Number.isFinite(d.px) || !Number.isFinite(d.py)) return;
  ctx.save();
  ctx.beginPath();
  ctx.arc(d.px, d.py, 4, 0, 2 * Math.PI);
  ctx.fillStyle = d.colour;
  ctx.strokeStyle = "#fff";
  ctx.lineWidth = 1.5;
  ctx.fill();
  ctx.stroke();
  ctx.restore();
}

export class ChartSet {
  // figures: the definitions of GET /api/figures; containers: {group: element}; Plotly: the
  // plotly.js global.
  constructor(Plotly, containers, figures) {
    this.Plotly = Plotly;
    this.figures = figures;
    this.charts = [];
    this.speed = 1; // sim seconds per wall second: sets the time axis's step
    this.running = true; // see setRunning
    this.span = 60; // the window every chart shows unless it has its own (s; Infinity: all)
    this.cursor = null; // the timeline's time (s), or null: live
    this.marks = []; // the timeline's marks: {t_s, kind, text}
    this.deco = 0; // bumped when the cursor, the marks or the windows change
    this.params = {};
    this.config = plotConfig(Plotly);
    if (!SVG_LINES && !document.getElementById("chart-lines-style")) {
      const style = document.createElement("style");
      style.id = "chart-lines-style";
      style.textContent = HIDE_SVG_LINES;
      document.head.appendChild(style);
    }
    figures.forEach((fig) => {
      const host = containers[fig.group];
      if (!host) return;
      const el = document.createElement("figure");
      el.className = "card";
      const note = fig.paper ? ` <span class="fig">${escapeHtml(fig.paper)}</span>` : "";
      const win = `<select class="win" aria-label="Time window of this chart" ` +
        `title="Time window of this chart">` +
        `<option value="">window: all charts'</option>` +
        WINDOWS.map(([v, label]) => `<option value="${v}">${label}</option>`).join("") +
        `</select>`;
      const notes = (fig.notes || []).map((n) =>
        `<p class="note" data-param="${escapeHtml(n.param)}" data-value="${escapeHtml(n.value)}"` +
        `${n.param ? " hidden" : ""}>${escapeHtml(n.text)}</p>`).join("");
      el.innerHTML =
        `<figcaption><div class="head"><h3>${escapeHtml(fig.title)}${note}</h3>${win}</div>` +
        `<div class="legend">${legendHtml(fig)}</div>${notes}</figcaption>` +
        `<div class="chart${fig.panels.length > 1 ? " tall" : ""}" ` +
        `id="${escapeHtml(fig.id)}" role="img" aria-label="${escapeHtml(fig.title)}"></div>`;
      host.appendChild(el);
      const layout = baseLayout(fig);
      const chart = {
        span: null, // this chart's own window (s), or null: the global one
        win: null, // [t0, t1] of the data shown, paused at the cursor
        drawnDeco: -1,
        drawnCursor: null,
        legendAt: -Infinity,
        fig,
        div: el.querySelector(".chart"),
        el,
        layout,
        templates: traceTemplates(fig),
        xy: fig.panels.some((p) => p.traces.some((t) => t.x_field)),
        phase: 0,
        ranges: null, // axis name -> [lo, hi] as last drawn (null: plotly autoranges)
        userZoom: false,
        uirevision: 0,
        plotted: false, // drawn by Plotly.react at least once (the first draw creates the plot)
        fullAt: -Infinity,
        drawnVersion: -1,
        drawnT: NaN,
        drawnAt: -Infinity,
        boostUntil: 0,
        draws: 0,
        fullDraws: 0,
        visible: true,
        layoutDirty: false,
      };
      this.charts.push(chart);
      el.querySelector("select.win")?.addEventListener("change", (ev) => {
        const v = ev.target.value;
        chart.span = v === "" ? null : Number(v);
        chart.win = null;
        this.deco++;
      });
    });
    // Stagger the charts' time-axis steps so that their full redraws fall in different frames.
    this.charts.forEach((c, i) => {
      c.phase = i / this.charts.length;
    });
    this._observe();
  }

  // A zoom or pan by the user: keep the user's ranges; a double-click (autorange): ours again.
  _listen(c) {
    CHART_OF.set(c.div, { set: this, c });
    c.div.on?.("plotly_relayout", (ev) => {
      const keys = Object.keys(ev || {});
      if (keys.some((k) => /autorange/.test(k))) {
        c.userZoom = false;
        // A new uirevision: plotly forgets the user's autorange, so ranges are ours again.
        c.layout = { ...c.layout, uirevision: `tetherlab-${++c.uirevision}` };
        c.ranges = null;
      } else if (keys.some((k) => /axis\d*\.range/.test(k))) {
        // Our ranges stay in the layout as they were: plotly (uirevision) then keeps the user's.
        c.userZoom = true;
      } else {
        return;
      }
      c.layoutDirty = true;
    });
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
      // Only charts actually on screen draw at the full rate: under software rendering every
      // repainted chart costs the compositor, and one scrolled into view is drawn the next frame.
      { rootMargin: "0px" },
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

  // Parameters some charts draw as lines (the rotor-speed limit).
  setParams(params) {
    if (!params) return;
    this.params = { ...this.params, ...params };
    for (const c of this.charts) {
      for (const n of c.el.querySelectorAll("p.note[data-param]")) {
        if (n.dataset.param) n.hidden = String(this.params[n.dataset.param]) !== n.dataset.value;
      }
    }
    for (const c of this.charts) {
      const lim = c.fig.limit;
      if (!lim || typeof params[lim.param] !== "number" || c.limitValue === params[lim.param]) {
        continue;
      }
      const v = (c.limitValue = params[lim.param]);
      c.layout = {
        ...c.layout,
        shapes: [
          ...c.layout.shapes.filter((s) => !s.limit),
          {
            type: "line", xref: "x domain", x0: 0, x1: 1, yref: "y", y0: v, y1: v, limit: true,
            line: { color: lim.colour, width: 1.5, dash: "dash" },
          },
        ],
        annotations: [
          {
            xref: "x domain", x: 1, xanchor: "right", yref: "y", y: v, yanchor: "bottom",
            text: `${escapeHtml(lim.label)} ${v.toFixed(0)}`, showarrow: false,
            font: { color: lim.colour, size: 10 },
          },
        ],
      };
      c.limitExtra = [v];
      c.layoutDirty = true;
    }
  }

  // What the flight and the twin fly, for the legends and trace names: {twin, flight}.
  setLabels(labels) {
    const next = { ...DEFAULT_LABELS, ...(this.labels || {}), ...labels };
    if (this.labels && next.twin === this.labels.twin && next.flight === this.labels.flight) return;
    this.labels = next;
    for (const c of this.charts) {
      c.templates = traceTemplates(c.fig, next);
      c.el.querySelector(".legend").innerHTML = legendHtml(c.fig, next);
      c.layoutDirty = true;
    }
    if (this.schemaNames) this.setSchema(this.schemaNames);
  }

  // Grey out legend keys whose field the server's schema does not have (e.g. no twin).
  setSchema(names) {
    this.schemaNames = names;
    const have = new Set(names);
    for (const c of this.charts) {
      const specs = new Map(c.fig.panels.flatMap((p) => p.traces).map((t) => [t.field, t]));
      for (const el of c.el.querySelectorAll(".key[data-field]")) {
        const sp = specs.get(el.dataset.field);
        const sources = sp && sp.derived ? sp.derived.fields : [el.dataset.field];
        el.classList.toggle("absent", !sources.every((f) => have.has(f)));
      }
    }
  }

  // Redraw charts whose data or decorations changed. Every due chart on screen whose ranges hold
  // has its lines moved (a fraction of a millisecond each); then the charts that need a full
  // Plotly.react (a range, a label or a decoration changed) get one, stalest first, until
  // `budgetMs` of work is done (at least one per call; charts still empty and the ones the user
  // is changing are never held back). Where frames come slowly the budget grows to 40 % of the
  // time since the last call (at most 100 ms): the work has that long anyway. A chart whose full
  // redraw must wait keeps moving on its old ranges meanwhile (its newest samples may fall beyond
  // the time axis for a frame or two, and its plotted time says so). Charts scrolled out of view
  // are refreshed at most every `hiddenEveryMs`, when nothing on screen is due; one left behind
  // for five times that queues with the visible ones, so a busy page never starves it. Returns the
  // charts drawn.
  draw(store, { now = performance.now(), budgetMs = 16, hiddenEveryMs = 2000, minIntervalMs = 0 }
    = {}) {
    this.store = store;
    const due = [];
    for (const c of this.charts) {
      if (c.drawnVersion === store.version && c.drawnDeco === this.deco && !c.layoutDirty) {
        if (c.fig.live && now - c.legendAt > LEGEND_EVERY_MS) this._legend(c, store, now);
        continue;
      }
      const boosted = c.boostUntil > now;
      if (!boosted && c.hasData && now - c.drawnAt < minIntervalMs) continue;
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
    const since = now - (this.lastDrawAt ?? now);
    this.lastDrawAt = now;
    const budget = Math.max(budgetMs, Math.min(0.4 * since, 100));
    let drawn = 0;
    const full = [];
    const done = (c, c0, upTo = Infinity) => {
      this.onChartDrawn?.(c.fig.id, performance.now() - c0);
      c.drawnVersion = store.version;
      c.drawnDeco = this.deco;
      c.drawnCursor = this.cursor;
      c.hasData = store.count > 0;
      const tv = c.view ? c.view.series("t_s") : [];
      c.drawnT = tv.length ? Math.min(tv[tv.length - 1], upTo) : NaN;
      if (this.cursor !== c.legendCursor || c.legendShown !== (this.cursor !== null || c.fig.live) ||
          (c.fig.live && now - c.legendAt > LEGEND_EVERY_MS)) {
        this._legend(c, store, now);
      }
      c.drawnAt = now;
      c.draws++;
      drawn++;
    };
    for (const item of due) {
      if (item.rank === 3 && (drawn > 0 || full.length)) break; // out of view: when nothing else is
      const c = item.c;
      const c0 = performance.now();
      item.data = this._data(c, store);
      item.ranges = c.userZoom ? c.ranges : this._ranges(c, store, item.data);
      const holds = !c.layoutDirty && c.plotted && this._sameRanges(c.ranges, item.ranges);
      if (holds && this._setPaths(c, item.data)) done(c, c0);
      else full.push(item);
    }
    full.sort((a, b) => (b.boosted - a.boosted) || (a.rank - b.rank) || (a.c.fullAt - b.c.fullAt));
    let fulls = 0;
    for (const { c, boosted, rank, data, ranges } of full) {
      const c0 = performance.now();
      // Charts still empty are all drawn at once: waiting a frame each would leave the last of
      // them empty for seconds where frames are slow.
      if (fulls > 0 && !boosted && rank !== 1 && c0 - t0 >= budget) {
        // The full redraw waits its turn; the lines move on the ranges shown.
        const shown = !c.xy && c.ranges && c.ranges.xaxis ? c.ranges.xaxis[1] : Infinity;
        if (c.plotted && this._setPaths(c, data)) {
          done(c, c0, shown);
          c.layoutDirty = true; // still owed: due at the next call, though no data come (paused)
        }
        continue;
      }
      // The first one creates the plot (with data, when there are any already).
      this.Plotly.react(c.div, data, this._layout(c, ranges), this.config);
      if (!SVG_LINES) this._strokeLines(c, data, this._axes(c, data) || []);
      if (!c.plotted) this._listen(c);
      c.plotted = true;
      c.ranges = ranges;
      c.layoutDirty = false;
      c.fullDraws++;
      c.fullAt = now;
      fulls++;
      done(c, c0);
    }
    return drawn;
  }

  // The speed setting (sim seconds per wall second): the time axis steps in proportion.
  setSpeed(speed) {
    if (typeof speed === "number" && speed > 0) this.speed = speed;
  }

  // Whether the flight runs. Running fast, the time axis moves on in steps of STEP_WALL_S of wall
  // time (30 s of flight at x10), which saves redraws; paused, nothing moves, and the axis fits
  // the window as at real time.
  setRunning(running) {
    const v = running !== false;
    if (v === this.running) return;
    this.running = v;
    this.deco++;
  }

  // The chart's traces with their (down-sampled) data, in display units.
  _data(c, store) {
    const buckets = Math.max(MIN_BUCKETS, Math.floor(this._plotWidth(c) / PX_PER_BUCKET));
    const [t0, t1] = this._window(c, store);
    const view = (c.view = store.view(t0, t1));
    const t = view.series("t_s");
    c.buckets = buckets;
    return c.templates.map((tp) => {
      const sp = tp.spec;
      const y = sp.derived ? view.derived(sp.field, sp.derived, sp.scale)
        : view.series(sp.field, sp.scale);
      const xy = sp.x_field
        ? strided(view.series(sp.x_field, sp.x_scale), y, 2 * buckets)
        : minMax(t, y, buckets);
      return { ...tp.plotly, x: xy.x, y: xy.y };
    });
  }

  // The chart's window in seconds (Infinity: the whole flight).
  _span(c) {
    return c.span ?? this.span;
  }

  // The time window [t0, t1] whose rows the chart draws. Live: the last `span` seconds. At a
  // cursor: the window drawn last while it holds the cursor (scrubbing then only moves lines),
  // else one centred on it.
  _window(c, store) {
    const span = this._span(c);
    if (!Number.isFinite(span)) return [-Infinity, Infinity];
    if (this.cursor === null) {
      c.win = null;
      return [store.lastT - span, Infinity];
    }
    const tc = this.cursor;
    const margin = 0.05 * span;
    if (c.win && c.win[1] - c.win[0] === span && tc >= c.win[0] + margin &&
        tc <= c.win[1] - margin) {
      return c.win;
    }
    const first = Number.isFinite(store.firstT) ? store.firstT : tc - span / 2;
    const last = Number.isFinite(store.lastT) ? store.lastT : tc + span / 2;
    let a = Math.max(first, tc - span / 2);
    const b = Math.min(last, a + span);
    a = Math.max(first, b - span);
    c.win = [a, a + span];
    return c.win;
  }

  // The axis ranges the chart should show now: {axisName: [lo, hi]}; an axis without data is left
  // out (plotly autoranges it).
  _ranges(c, store, data) {
    const prev = c.ranges || {};
    const out = {};
    const sfx = panelAxes(c.fig.panels.length);
    const rights = rightAxes(c.fig);
    if (c.xy) {
      const r = valueRange(prev.xaxis, extent(data.map((d) => d.x), [], false), false);
      if (r) out.xaxis = r;
    } else if (store.count && c.view && c.view.length) {
      const t = c.view.series("t_s");
      const span = this._span(c);
      const first = t[0];
      const last = t[t.length - 1];
      if (c.win) {
        out.xaxis = c.win.slice(); // at the cursor: the window as chosen
      } else {
        const live = STEP_WALL_S * (this.running === false ? 1 : Math.max(1, this.speed));
        // The whole flight steps on in a tenth of its length, at least as often as a window.
        const step = Number.isFinite(span) ? live : niceStep(Math.max(live, (last - first) / 10));
        const shift = c.phase * step;
        const t1 = Math.ceil((last + shift) / step) * step - shift;
        const lo = Number.isFinite(span) ? Math.floor((first + shift) / step) * step - shift
          : Math.floor(first / step) * step;
        // A window: the axis moves once the data fill it. The charts' steps are staggered
        // (`phase`), which would start a flight's axes before t = 0: they start at 0.
        const t0 = Math.max(Number.isFinite(span) ? Math.max(lo, t1 - (span + step)) : lo,
          first >= 0 ? 0 : -Infinity);
        out.xaxis = [t0, Math.max(t1, t0 + step)];
      }
    }
    c.fig.panels.forEach((p, i) => {
      const name = `yaxis${sfx[i]}`;
      const left = data.filter((d) => d.yaxis === `y${sfx[i]}`).map((d) => d.y);
      const extra = [...p.model_lines.map((m) => m.value), ...(i === 0 && c.limitExtra || [])];
      const r = valueRange(prev[name], extent(left, extra, p.log), p.log);
      if (r) out[name] = r;
      if (rights[i]) {
        const rname = `yaxis${rights[i].slice(1)}`;
        const right = data.filter((d) => d.yaxis === rights[i]).map((d) => d.y);
        const rr = valueRange(prev[rname], extent(right, [], false), false);
        if (rr) out[rname] = rr;
      }
    });
    return out;
  }

  _sameRanges(a, b) {
    if (!a || !b) return a === b;
    const ka = Object.keys(a);
    if (ka.length !== Object.keys(b).length) return false;
    return ka.every((k) => b[k] && a[k][0] === b[k][0] && a[k][1] === b[k][1]);
  }

  // The layout with `ranges`. While the user's zoom holds, these are the ranges as they were when
  // the user zoomed: plotly keeps a user's change (uirevision) as long as the layout's own value
  // stays the same.
  _layout(c, ranges) {
    if (!ranges) return c.layout;
    const out = { ...c.layout };
    for (const k of Object.keys(c.layout)) {
      if (!/^[xy]axis\d*$/.test(k) || out[k].matches) continue;
      out[k] = ranges[k]
        ? { ...out[k], range: ranges[k], autorange: false }
        : { ...out[k], autorange: true };
    }
    return out;
  }

  // The fast redraw: the lines drawn from the data through plotly's axis mappings, and the chart's
  // `data` made to match. False when it cannot be done (a layout plotly has not laid out, or one
  // with other traces): then the chart needs Plotly.react.
  _setPaths(c, data) {
    const gd = c.div;
    const axes = this._axes(c, data);
    if (!axes || !gd.data || gd.data.length !== data.length) return false;
    if (!(SVG_LINES ? this._setSvgPaths(gd, data, axes) : this._strokeLines(c, data, axes))) {
      return false;
    }
    // Fresh arrays: the next Plotly.react must see new data (it compares arrays by identity).
    data.forEach((d, i) => {
      gd.data[i].x = d.x.slice();
      gd.data[i].y = d.y.slice();
    });
    return true;
  }

  // Each trace's [x axis, y axis] as plotly laid them out, or null before it has.
  _axes(c, data) {
    const fl = c.div._fullLayout;
    if (!fl) return null;
    const axes = [];
    for (const d of data) {
      const xa = fl[`xaxis${d.xaxis.slice(1)}`];
      const ya = fl[`yaxis${d.yaxis.slice(1)}`];
      if (!xa || !ya || typeof xa.c2p !== "function" || typeof ya.c2p !== "function") return null;
      axes.push([xa, ya]);
    }
    return axes;
  }

  // All of the chart's lines drawn afresh on its canvas.
  _strokeLines(c, data, axes) {
    const fl = c.div._fullLayout;
    const ctx = this._lineCanvas(c, fl);
    if (!ctx) return false;
    ctx.clearRect(0, 0, fl.width, fl.height);
    for (const b of this._bands(c)) fillBand(ctx, b.xa, b.ya, b);
    data.forEach((d, i) => strokeTrace(ctx, axes[i][0], axes[i][1], d));
    if (!c.xy) {
      const panels = this._panelAxes(c);
      for (const v of this._verticals(c)) strokeVertical(ctx, panels, v);
    } else if (this.cursor !== null) {
      this._cursorDots(c, data, axes).forEach((d) => dot(ctx, d));
    }
    return true;
  }

  // Each panel's [x axis, y axis] as plotly laid them out.
  _panelAxes(c) {
    const fl = c.div._fullLayout;
    return panelAxes(c.fig.panels.length).map((sfx) => [fl[`xaxis${sfx}`], fl[`yaxis${sfx}`]])
      .filter(([xa, ya]) => xa && ya && typeof xa.c2p === "function");
  }

  // The bands to shade: per panel with one, the band field's samples (display units) times
  // 1 +- rel, down-sampled as the lines are.
  _bands(c) {
    const fl = c.div._fullLayout;
    if (!fl || !c.view) return [];
    const out = [];
    const sfx = panelAxes(c.fig.panels.length);
    const t = c.view.series("t_s");
    c.fig.panels.forEach((p, i) => {
      if (!p.band) return;
      const tr = p.traces.find((x) => x.field === p.band.field);
      const y = c.view.series(p.band.field, tr ? tr.scale : 1);
      const d = strided(t, y, 2 * (c.buckets || MIN_BUCKETS));
      const xa = fl[`xaxis${sfx[i]}`];
      const ya = fl[`yaxis${sfx[i]}`];
      if (!xa || !ya || typeof ya.c2p !== "function") return;
      out.push({ xa, ya, x: d.x, y: d.y, rel: p.band.rel, colour: p.band.colour, label: p.band.label,
        yaxis: `y${sfx[i]}`, xaxis: `x${sfx[i]}` });
    });
    return out;
  }

  // The vertical lines of the chart: its markers' rises, the timeline's marks and the cursor,
  // each {t, colour, dash, width, label}; a marker's later rises are drawn without a label.
  _verticals(c) {
    const out = [];
    const win = c.ranges && c.ranges.xaxis;
    const inView = (t) => !win || (t >= win[0] && t <= win[1]);
    for (const m of c.fig.markers || []) {
      const rises = this.store ? this.store.events(m) : [];
      rises.forEach((t, k) => {
        if (inView(t)) {
          out.push({ t, colour: m.colour, dash: [4, 3], width: 1.2,
            label: k === 0 ? fill(m.label, this.labels || DEFAULT_LABELS) : "" });
        }
      });
    }
    for (const mk of this.marks) {
      if (inView(mk.t_s)) {
        out.push({ t: mk.t_s, colour: MARK_COLOURS[mk.kind] || MARK_COLOURS.param, dash: [1, 2],
          width: 1, label: "", title: mk.text });
      }
    }
    if (this.cursor !== null) {
      out.push({ t: this.cursor, colour: CURSOR_COLOUR, dash: [], width: 1.5, cursor: true,
        label: `t = ${this.cursor.toFixed(2)} s` });
    }
    return out;
  }

  // At the cursor, on an x-y chart: a dot on each trace at the cursor's sample.
  _cursorDots(c, data, axes) {
    const t = c.view ? c.view.series("t_s") : [];
    const i = nearest(t, this.cursor);
    if (i < 0) return [];
    const out = [];
    c.templates.forEach((tp, k) => {
      const sp = tp.spec;
      if (!sp.x_field) return;
      const x = c.view.series(sp.x_field, sp.x_scale)[i];
      const y = c.view.series(sp.field, sp.scale)[i];
      const [xa, ya] = axes[k];
      out.push({ px: xa._offset + xa.c2p(x), py: ya._offset + ya.c2p(y), colour: sp.colour });
    });
    return out;
  }

  // The legend's values: at the cursor (paused), else the newest (figures marked live).
  _legend(c, store, now) {
    c.legendAt = now;
    c.legendCursor = this.cursor;
    const keys = c.el.querySelectorAll(".key[data-field] b.v");
    const show = this.cursor !== null || c.fig.live;
    c.legendShown = show;
    if (!show) {
      for (const k of keys) k.textContent = "";
      return;
    }
    const byField = new Map(c.templates.map((tp) => [tp.spec.field, tp.spec]));
    let at;
    if (this.cursor !== null) {
      const view = c.view || store.view(this.cursor - 1, this.cursor + 1);
      at = (sp) => {
        const t = view.series("t_s");
        const i = nearest(t, this.cursor);
        if (i < 0) return NaN;
        return (sp.derived ? view.derived(sp.field, sp.derived, sp.scale)
          : view.series(sp.field, sp.scale))[i];
      };
    } else {
      at = (sp) => (sp.derived
        ? derivedValues(sp.derived, (f) => [store.latest(f)])[0]
        : store.latest(sp.field)) * sp.scale;
    }
    for (const k of keys) {
      const sp = byField.get(k.parentElement.dataset.field);
      if (!sp) continue;
      const v = at(sp);
      k.textContent = Number.isFinite(v) ? `${fmtValue(v)}${sp.unit && sp.unit !== "-"
        ? ` ${sp.unit}` : ""}` : "–";
    }
  }

  // --- the cursor, the marks, the windows ----------------------------------------------------
  // The timeline's time (s), or null (live).
  setCursor(t) {
    const v = typeof t === "number" && Number.isFinite(t) ? t : null;
    if (v === this.cursor) return;
    if (v === null) for (const c of this.charts) c.win = null;
    this.cursor = v;
    this.deco++;
  }

  // The timeline's marks: [{t_s, kind, text}].
  setMarks(marks) {
    this.marks = Array.isArray(marks) ? marks.filter((m) => Number.isFinite(m?.t_s)) : [];
    this.deco++;
  }

  // The window of every chart without its own: seconds, or Infinity for the whole flight.
  setWindow(span) {
    const v = Number(span);
    if (!(v > 0)) return;
    this.span = v;
    for (const c of this.charts) c.win = null;
    this.deco++;
  }

  // Every marker of every figure (the store watches their flags as rows arrive).
  markers() {
    const out = new Map();
    for (const c of this.charts) for (const m of c.fig.markers || []) out.set(markerKey(m), m);
    return [...out.values()];
  }

  // The cursor time each chart drew last (null: none), by chart id.
  cursorT() {
    const out = {};
    for (const c of this.charts) out[c.fig.id] = c.drawnCursor;
    return out;
  }

  // The chart as plotly draws it afresh with every line the canvas carries: its traces, its band
  // as a filled trace, its markers, marks and cursor as shapes with their labels. Returns the
  // image as a data URL (and downloads it with `download`).
  async exportChart(id, format = "png", { download = false } = {}) {
    const c = this.charts.find((x) => x.fig.id === id);
    if (!c || !c.div.data) throw new Error(`${id}: no such chart drawn`);
    const gd = c.div;
    const data = gd.data.map((d) => ({ ...d, x: Array.from(d.x), y: Array.from(d.y) }));
    for (const b of this._bands(c)) {
      const hi = Array.from(b.y, (v) => v * (1 + b.rel));
      const lo = Array.from(b.y, (v) => v * (1 - b.rel)).reverse();
      data.unshift({
        type: "scatter", mode: "lines", fill: "toself", fillcolor: withAlpha(b.colour, 0.14),
        line: { width: 0 }, name: b.label, hoverinfo: "skip", xaxis: b.xaxis, yaxis: b.yaxis,
        x: [...Array.from(b.x), ...Array.from(b.x).reverse()], y: [...hi, ...lo],
      });
    }
    const shapes = [...(gd.layout.shapes || [])];
    const annotations = [...(gd.layout.annotations || [])];
    if (!c.xy) {
      const n = c.fig.panels.length;
      for (const v of this._verticals(c)) {
        for (const sfx of panelAxes(n)) {
          shapes.push({ type: "line", xref: `x${sfx}`, x0: v.t, x1: v.t, yref: `y${sfx} domain`,
            y0: 0, y1: 1, line: { color: v.colour, width: v.width,
              dash: v.dash.length ? (v.dash[0] <= 1 ? "dot" : "dash") : "solid" } });
        }
        if (v.label) {
          annotations.push({ xref: "x", x: v.t, yref: "y domain", y: 1, xanchor: "left",
            yanchor: "top", text: escapeHtml(v.label), showarrow: false,
            font: { size: 10, color: v.colour } });
        }
      }
    }
    const tall = c.fig.panels.length > 1;
    const size = { width: EXPORT_PX.width, height: tall ? EXPORT_PX.tallHeight : EXPORT_PX.height };
    const layout = {
      ...gd.layout, shapes, annotations, ...size, showlegend: true,
      legend: { orientation: "h", x: 0, y: -0.18 },
      margin: { ...(gd.layout.margin || {}), t: 36, b: 90 },
      title: { text: escapeHtml(c.fig.title), font: { size: 14 }, x: 0.01 },
    };
    const url = await this.Plotly.toImage({ data, layout }, { format, ...size,
      scale: format === "png" ? 2 : 1 });
    if (download) {
      const a = document.createElement("a");
      a.href = url;
      a.download = `${id}.${format}`;
      document.body.appendChild(a);
      a.click();
      a.remove();
    }
    return url;
  }

  // The chart's line canvas, sized to the chart (made, or made again, when plotly has rebuilt its
  // frame): its 2D context, or null before plotly has laid the chart out.
  _lineCanvas(c, fl) {
    const host = c.div.querySelector(".gl-container"); // plotly keeps it between its two SVGs
    if (!host || !(fl.width > 0 && fl.height > 0)) return null;
    if (!c.canvas || c.canvas.parentNode !== host) {
      c.canvas = document.createElement("canvas");
      c.canvas.className = "chart-lines";
      Object.assign(c.canvas.style, { position: "absolute", left: "0", top: "0",
        pointerEvents: "none" });
      host.appendChild(c.canvas);
      c.ctx = c.canvas.getContext("2d", { willReadFrequently: true });
      c.canvasSize = "";
    }
    const dpr = window.devicePixelRatio || 1;
    const size = `${fl.width}x${fl.height}@${dpr}`;
    if (c.canvasSize !== size) {
      c.canvas.width = Math.round(fl.width * dpr);
      c.canvas.height = Math.round(fl.height * dpr);
      c.canvas.style.width = `${fl.width}px`;
      c.canvas.style.height = `${fl.height}px`;
      c.canvasSize = size;
    }
    c.ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return c.ctx;
  }

  // plotly's own SVG paths set directly (`?lines=svg`).
  _setSvgPaths(gd, data, axes) {
    const paths = new Map();
    for (const g of gd.querySelectorAll("g.trace.scatter")) {
      const cd = g.__data__;
      const index = cd && cd[0] && cd[0].trace ? cd[0].trace.index : -1;
      paths.set(index, g.querySelector("path.js-line"));
    }
    const todo = [];
    for (let i = 0; i < data.length; i++) {
      const path = paths.get(i);
      if (!path && data[i].y.some((v) => Number.isFinite(v))) return false;
      if (path) todo.push([path, i]);
    }
    for (const [path, i] of todo) {
      const [xa, ya] = axes[i];
      let d = "";
      const to = (cmd) => (px, py) => {
        d += `${cmd}${px.toFixed(2)},${py.toFixed(2)}`;
      };
      eachPoint(xa, ya, data[i].x, data[i].y, to("M"), to("L"));
      path.setAttribute("d", d);
    }
    return true;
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
    for (const c of this.charts) if (ids.includes(c.fig.id)) c.boostUntil = until;
  }

  // Every telemetry field the charts plot (y and x), once each.
  fields() {
    const out = new Set();
    for (const c of this.charts) {
      for (const tp of c.templates) {
        for (const f of tp.spec.derived ? tp.spec.derived.fields : [tp.spec.field]) out.add(f);
        if (tp.spec.x_field) out.add(tp.spec.x_field);
      }
      for (const m of c.fig.markers || []) out.add(m.field);
      for (const p of c.fig.panels) if (p.band) out.add(p.band.field);
    }
    return [...out];
  }

  // The time (t_s) of the newest sample each chart plots.
  plottedT() {
    const out = {};
    for (const c of this.charts) out[c.fig.id] = c.drawnT;
    return out;
  }

  // How many times each chart has been redrawn (`full`: with Plotly.react, not only its lines).
  drawCounts(full = false) {
    const out = {};
    for (const c of this.charts) out[c.fig.id] = full ? c.fullDraws : c.draws;
    return out;
  }

  // Total points plotted per chart, as plotly holds them.
  pointCounts() {
    const out = {};
    for (const c of this.charts) {
      let n = 0;
      for (const t of c.div.data || []) n += t.y ? t.y.length : 0;
      out[c.fig.id] = n;
    }
    return out;
  }
}
