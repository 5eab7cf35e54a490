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
const PLOT_CONFIG = {
  responsive: true,
  displaylogo: false,
  modeBarButtonsToRemove: ["select2d", "lasso2d"],
};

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
  const span = hi - lo || Math.max(Math.abs(hi) * 0.1, log ? 0.5 : 1e-9);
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

function legendHtml(fig, labels = DEFAULT_LABELS) {
  const items = [];
  for (const p of fig.panels) {
    for (const t of p.traces) {
      const { label: name, colour: color, dash, field, width_px: width } = t;
      items.push({ name, color, dash, field, width });
    }
    for (const ml of p.model_lines) items.push({ name: ml.label, color: ml.colour, dash: "dash" });
  }
  if (fig.limit) items.push({ name: fig.limit.label, color: fig.limit.colour, dash: "dash" });
  const dashArray = { solid: "", dash: "5 3", dot: "1.5 2.5" };
  return items
    .map((it) => {
      const da = dashArray[it.dash] ? ` stroke-dasharray="${dashArray[it.dash]}"` : "";
      const data = it.field ? ` data-field="${escapeHtml(it.field)}"` : "";
      return (
        `<span class="key"${data}><svg width="22" height="8" aria-hidden="true">` +
        `<line x1="1" y1="4" x2="21" y2="4" stroke="${escapeHtml(it.color)}" ` +
        `stroke-width="${Math.max(2, it.width || 2)}"${da}/></svg>` +
        `${escapeHtml(fill(it.name, labels))}</span>`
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

export class ChartSet {
  // figures: the definitions of GET /api/figures; containers: {group: element}; Plotly: the
  // plotly.js global.
  constructor(Plotly, containers, figures) {
    this.Plotly = Plotly;
    this.figures = figures;
    this.charts = [];
    this.speed = 1; // sim seconds per wall second: sets the time axis's step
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
      el.innerHTML =
        `<figcaption><h3>${escapeHtml(fig.title)}${note}</h3>` +
        `<div class="legend">${legendHtml(fig)}</div></figcaption>` +
        `<div class="chart${fig.panels.length > 1 ? " tall" : ""}" ` +
        `id="${escapeHtml(fig.id)}" role="img" aria-label="${escapeHtml(fig.title)}"></div>`;
      host.appendChild(el);
      const layout = baseLayout(fig);
      this.charts.push({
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
      for (const el of c.el.querySelectorAll(".key[data-field]")) {
        el.classList.toggle("absent", !have.has(el.dataset.field));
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
    const due = [];
    for (const c of this.charts) {
      if (c.drawnVersion === store.version && !c.layoutDirty) continue;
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
      c.hasData = store.count > 0;
      c.drawnT = store.count ? Math.min(store.lastT, upTo) : NaN;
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
        if (c.plotted && this._setPaths(c, data)) done(c, c0, shown);
        continue;
      }
      // The first one creates the plot (with data, when there are any already).
      this.Plotly.react(c.div, data, this._layout(c, ranges), PLOT_CONFIG);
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

  // The chart's traces with their (down-sampled) data, in display units.
  _data(c, store) {
    const buckets = Math.max(MIN_BUCKETS, Math.floor(this._plotWidth(c) / PX_PER_BUCKET));
    const t = store.series("t_s");
    return c.templates.map((tp) => {
      const sp = tp.spec;
      const y = store.series(sp.field, sp.scale);
      const xy = sp.x_field
        ? strided(store.series(sp.x_field, sp.x_scale), y, 2 * buckets)
        : minMax(t, y, buckets);
      return { ...tp.plotly, x: xy.x, y: xy.y };
    });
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
    } else if (store.count) {
      const t = store.series("t_s");
      const step = STEP_WALL_S * Math.max(1, this.speed);
      const shift = c.phase * step;
      const t1 = Math.ceil((store.lastT + shift) / step) * step - shift;
      // The window the store holds (capacity samples), once it is full: then the axis moves.
      const dt = t.length > 1 ? (t[t.length - 1] - t[0]) / (t.length - 1) : 0.02;
      const span = niceStep((store.capacity - 1) * dt) + step;
      const t0 = store.count >= store.capacity
        ? t1 - span
        : Math.floor((t[0] + shift) / step) * step - shift;
      out.xaxis = [t0, Math.max(t1, t0 + step)];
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
    data.forEach((d, i) => strokeTrace(ctx, axes[i][0], axes[i][1], d));
    return true;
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
        out.add(tp.spec.field);
        if (tp.spec.x_field) out.add(tp.spec.x_field);
      }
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
