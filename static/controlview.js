// The control view: per channel the closed-loop poles in the z-plane and the unit step responses
// of the designed loop (g = 1), the fixed gain's loop at the current mass (g = M0/M*) and the
// adaptive flight's (g = M/M*), from GET /api/control_view (sim_core/loop_analysis.py).
//
// It polls about once a second while the section is on screen and the tab visible: running, the
// server shares one analysis between its viewers; paused, it answers 304 to the ETag the browser
// revalidates with, and the plots are left as they are.

const PERIOD_MS = 1000;
const FONT = 'system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif';
const CHANNEL_UNITS = { roll: "rad", pitch: "rad", yaw: "rad", alt: "m" };
// Drawn in this order (the design last, dashed, on top of an adaptive loop that sits on it), each
// with its own marker and colour.
const LOOPS = [
  { key: "fixed", label: "fixed gain at this mass", colour: "#d9730d", symbol: "diamond-open", size: 10,
    dash: "solid", width: 1.6 },
  { key: "adaptive", label: "adaptive flight", colour: "#1f5fbf", symbol: "circle-open", size: 10,
    dash: "solid", width: 2.4 },
  { key: "designed", label: "designed", colour: "#1d2125", symbol: "x-thin-open", size: 9,
    dash: "dash", width: 1.4 },
];
const AXIS = { gridcolor: "#e6e8eb", linecolor: "#9aa0a6", zeroline: false, ticks: "outside",
  ticklen: 3, tickcolor: "#9aa0a6", title: { standoff: 4 } };
// The step axis stops here when a loop diverges (the server cuts the response at +-100).
const STEP_Y_MAX = 2.5;
const STEP_Y_MIN = -0.5;

const circle = (() => {
  const n = 181;
  const x = [], y = [];
  for (let i = 0; i < n; i++) {
    const a = (2 * Math.PI * i) / (n - 1);
    x.push(Math.cos(a));
    y.push(Math.sin(a));
  }
  return { x, y };
})();

function fmt(v, digits = 3) {
  if (typeof v !== "number" || !Number.isFinite(v)) return "–";
  return String(Number(v.toPrecision(digits)));
}

function radius(poles) {
  return poles.reduce((m, [re, im]) => Math.max(m, Math.hypot(re, im)), 0);
}

function layoutBase(extra) {
  return {
    font: { family: FONT, size: 11, color: "#1d2125" },
    paper_bgcolor: "#ffffff", plot_bgcolor: "#ffffff",
    margin: { l: 58, r: 12, t: 28, b: 40 },
    legend: { orientation: "h", x: 0, y: -0.2, font: { size: 11 } },
    hovermode: "closest",
    uirevision: "control-view",
    ...extra,
  };
}

function polesFigure(ch, view) {
  const traces = [{
    x: circle.x, y: circle.y, mode: "lines", name: "unit circle |z| = 1",
    line: { color: "#9aa0a6", width: 1 }, hoverinfo: "skip",
  }];
  for (const loop of LOOPS) {
    const l = view.channels[ch].loops[loop.key];
    const p = l.poles_z;
    const s = l.poles_s;
    traces.push({
      x: p.map((q) => q[0]), y: p.map((q) => q[1]), mode: "markers", type: "scatter",
      name: `${loop.label}${l.gain_ratio == null ? "" : `, g = ${fmt(l.gain_ratio)}`}`,
      marker: { symbol: loop.symbol, size: loop.size, color: loop.colour, line: { width: 2 } },
      text: s.map((q) => `s = ${fmt(q[0])} ${q[1] < 0 ? "−" : "+"} ${fmt(Math.abs(q[1]))}j 1/s`),
      hovertemplate: `${loop.label}<br>z = %{x:.4f} %{y:+.4f}j<br>%{text}<extra></extra>`,
    });
  }
  const layout = layoutBase({
    title: { text: `Closed-loop poles, ${ch} (z-plane, T = ${fmt(view.sample_time_s * 1000)} ms)`,
      font: { size: 12 }, x: 0, xanchor: "left" },
    xaxis: { ...AXIS, title: { text: "Re z (dimensionless)", standoff: 4 }, range: [-1.15, 1.15],
      zeroline: true, zerolinecolor: "#dde1e5" },
    yaxis: { ...AXIS, title: { text: "Im z (dimensionless)", standoff: 4 }, range: [-1.15, 1.15],
      scaleanchor: "x", scaleratio: 1, zeroline: true, zerolinecolor: "#dde1e5" },
  });
  return { traces, layout };
}

function stepFigure(ch, view) {
  const unit = CHANNEL_UNITS[ch];
  const traces = [];
  let diverged = false;
  for (const loop of LOOPS) {
    const l = view.channels[ch].loops[loop.key];
    if (!l.stable) diverged = true;
    traces.push({
      x: l.step.t_s, y: l.step.y, mode: "lines", type: "scatter",
      name: `${loop.label}${l.gain_ratio == null ? "" : `, g = ${fmt(l.gain_ratio)}`}` +
        (l.stable ? "" : " (unstable)"),
      line: { color: loop.colour, width: loop.width, dash: loop.dash },
      hovertemplate: `${loop.label}<br>t = %{x:.2f} s<br>y = %{y:.4f} ${unit}/${unit}<extra></extra>`,
    });
  }
  const layout = layoutBase({
    title: { text: `Unit step response, ${ch} (reference step of 1 ${unit})`, font: { size: 12 },
      x: 0, xanchor: "left" },
    xaxis: { ...AXIS, title: { text: "time after the step [s]", standoff: 4 } },
    yaxis: { ...AXIS, title: { text: `${ch} per unit reference [${unit}/${unit}]`, standoff: 4 },
      ...(diverged ? { range: [STEP_Y_MIN, STEP_Y_MAX], autorange: false } : { autorange: true }) },
    shapes: [{ type: "line", xref: "paper", x0: 0, x1: 1, y0: 1, y1: 1,
      line: { color: "#9aa0a6", width: 1, dash: "dot" } }],
  });
  return { traces, layout };
}

function summary(ch, view) {
  const loops = view.channels[ch].loops;
  const part = (key, label) => {
    const l = loops[key];
    if (l.gain_ratio == null) return `${label}: no loop (diverged frame)`;
    return `${label} g = ${fmt(l.gain_ratio)}, max |z| = ${fmt(radius(l.poles_z), 4)}` +
      (l.stable ? "" : " — unstable");
  };
  const mass = typeof view.mass_kg === "number" ? `${fmt(view.mass_kg)} kg` : "–";
  return `t = ${fmt(view.t_s, 5)} s, mass ${mass} · ${part("adaptive", "adaptive")} · ` +
    `${part("fixed", "fixed gain")}`;
}

class ControlView {
  constructor(Plotly, root) {
    this.Plotly = Plotly;
    this.root = root;
    this.select = root.querySelector("#cv-channel");
    this.polesDiv = root.querySelector("#cv-poles");
    this.stepDiv = root.querySelector("#cv-step");
    this.status = root.querySelector("#cv-summary");
    this.view = null;
    this.etag = null;
    this.onScreen = true;
    this.busy = false;
    this.config = { responsive: true, displaylogo: false,
      modeBarButtonsToRemove: ["select2d", "lasso2d"] };
    this.select.addEventListener("change", () => this.draw());
    if ("IntersectionObserver" in window) {
      new IntersectionObserver((entries) => {
        this.onScreen = entries.some((e) => e.isIntersecting);
        if (this.onScreen) this.poll();
      }, { rootMargin: "200px" }).observe(root);
    }
    document.addEventListener("visibilitychange", () => this.poll());
    this.poll();
    setInterval(() => this.poll(), PERIOD_MS);
  }

  async poll() {
    if (this.busy || !this.onScreen || document.visibilityState === "hidden") return;
    this.busy = true;
    try {
      // "no-cache": the browser revalidates with the ETag; an unchanged view comes back from its
      // cache (a 304 on the wire) with the same ETag, and is not drawn again.
      const resp = await fetch("/api/control_view", { cache: "no-cache" });
      if (!resp.ok) {
        this.status.textContent = `control view unavailable (HTTP ${resp.status})`;
        return;
      }
      const etag = resp.headers.get("ETag");
      if (etag && etag === this.etag && this.view) return;
      this.view = await resp.json();
      this.etag = etag;
      this.draw();
    } catch (err) {
      this.status.textContent = "control view unavailable (no connection)";
    } finally {
      this.busy = false;
    }
  }

  draw() {
    const view = this.view;
    if (!view) return;
    const ch = this.select.value in view.channels ? this.select.value : "roll";
    const poles = polesFigure(ch, view);
    const step = stepFigure(ch, view);
    this.Plotly.react(this.polesDiv, poles.traces, poles.layout, this.config);
    this.Plotly.react(this.stepDiv, step.traces, step.layout, this.config);
    this.status.textContent = summary(ch, view);
    this.root.dataset.tS = String(view.t_s);
  }
}

function start() {
  const root = document.getElementById("control-view");
  if (!root || !window.Plotly) return;
  window.tetherlabControlView = new ControlView(window.Plotly, root);
}

if (document.readyState === "loading") {
  document.addEventListener("DOMContentLoaded", start);
} else {
  start();
}
