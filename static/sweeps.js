// The Sweeps view: fly a grid of up to two parameters times seeds, adaptive against fixed gain,
// and see where adaptation pays.
//
// The form starts with the sweep the server proposes (GET /api/sweeps `default`: tether density
// against the motor limit on the heavy-tether preset). A sweep starts from a preset's values or
// from the live flight's (the server takes them when it starts); the axes come from the
// parameter spec (GET /api/spec), titled with their label and unit. A sweep runs on the server,
// outside the 50 Hz loop; its progress arrives as `sweep` messages on the lab's websocket
// (socket.js turns them into `tetherlab:sweep` window events) and shows as flights done out of
// the total. When it is done the map is drawn as a table of coloured cells: the median over
// seeds of the chosen figure. The fixed/adaptive ratio is coloured by the server on a log scale
// centred on 1 (the same colours as the offline report); a cross marks cells where the fixed gain
// diverged in more than half the seeds, hatching the cells whose flights cannot climb to the
// altitude target. Clicking a cell loads the flight that stands for it into the live lab and
// flies it; "show" on a finished sweep draws its map and puts its form back.

const $ = (sel) => document.querySelector(sel);
const CHANNELS = ["roll", "pitch", "yaw", "alt"];
export const METRICS = {
  ratio: "fixed / adaptive RMS (above 1: adaptation pays)",
  adaptive_rms: "adaptive RMS error",
  fixed_rms: "fixed-gain RMS error",
  fixed_diverged_fraction: "fixed gain diverged (fraction of seeds)",
};
// Viridis, five stops: low is dark blue, high is yellow (the linear maps).
const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
// The hatching of a cell that cannot climb to the altitude target: a light and a dark stripe, so
// that it shows on the dark and the light ends of the scale alike.
const HATCH = "repeating-linear-gradient(135deg, rgba(255, 255, 255, 0.7) 0 2px, " +
  "rgba(0, 0, 0, 0.5) 2px 3.5px, transparent 3.5px 8px)";
const LIVE = ""; // the scenario select's value for "the live flight"

// Control requests carry the page's ?token= (a server started with TETHERLAB_TOKEN); the cookie
// set by the first such request works too.
function headers() {
  const token = new URLSearchParams(window.location.search).get("token");
  return { "Content-Type": "application/json", ...(token ? { "X-Tetherlab-Token": token } : {}) };
}

async function api(method, path, body) {
  const r = await fetch(path, {
    method, headers: headers(), cache: "no-store",
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const data = await r.json().catch(() => null);
  if (!r.ok) {
    const msg = data?.detail?.[0]?.msg ?? `${method} ${path}: HTTP ${r.status}`;
    throw new Error(msg);
  }
  return data;
}

function viridis(t) {
  if (!Number.isFinite(t)) return "#dddddd";
  const x = Math.min(Math.max(t, 0), 1) * (VIRIDIS.length - 1);
  const i = Math.min(Math.floor(x), VIRIDIS.length - 2);
  const f = x - i;
  const c = VIRIDIS[i].map((v, k) => Math.round(v + f * (VIRIDIS[i + 1][k] - v)));
  return `rgb(${c[0]}, ${c[1]}, ${c[2]})`;
}

function fmt(v) {
  if (v === null || v === undefined) return "–";
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toPrecision(3);
  return String(v);
}

// "a,b,c" or "start:stop:count" as the API's axis ({values} or {start, stop, count}).
export function parseAxis(name, text, kind) {
  const t = text.trim();
  const range = /^\s*([^:,]+):([^:,]+):(\d+)\s*$/.exec(t);
  if (range && (kind === "number" || kind === "integer")) {
    return { name, start: Number(range[1]), stop: Number(range[2]), count: Number(range[3]) };
  }
  const values = t.split(",").map((s) => s.trim()).filter((s) => s.length).map((s) => {
    if (kind === "boolean") return s === "true" || s === "1" || s === "on";
    if (kind === "choice") return s;
    return Number(s);
  });
  return { name, values };
}

// The text of an axis in the form: the inverse of parseAxis.
export function axisText(axis) {
  if (axis.values) return axis.values.map(String).join(",");
  return `${axis.start}:${axis.stop}:${axis.count}`;
}

function defaultValues(p, live) {
  if (p.kind === "choice") return (p.choices || []).join(",");
  if (p.kind === "boolean") return "true,false";
  const v = live?.[p.name];
  const lo = p.min ?? 0;
  const hi = p.max ?? 1;
  if (hi - lo <= 100) return `${lo}:${hi}:5`;
  return Number.isFinite(v) ? `${v / 2},${v},${v * 2}` : `${lo}`;
}

// An axis value as short as it is exact to four digits: 0.25, 1.75, 2000.
function tick(v) {
  return typeof v === "number" ? String(Number(v.toPrecision(4))) : String(v);
}

function gradient(stops) {
  return `linear-gradient(to right, ${stops.map(([t, c]) => `${c} ${(100 * t).toFixed(1)}%`)
    .join(", ")})`;
}

class SweepsView {
  constructor() {
    this.spec = [];
    this.live = {};
    this.record = null; // the finished sweep shown
    this.map = null;
    this.form = $("#sweep-form");
    this.status = $("#sweep-status");
    this.bar = $("#sweep-bar");
    this.mapBox = $("#sweep-map");
    this.metric = $("#sweep-metric");
    this.channel = $("#sweep-channel");
    this.scenario = $("#sweep-scenario");
    // What the running (or shown) sweep holds fixed: the settings that differ from its preset.
    this.fixed = document.createElement("p");
    this.fixed.id = "sweep-fixed";
    this.fixed.className = "eq";
    this.status.parentElement.after(this.fixed);
  }

  showFixed(spec) {
    if (!spec) return;
    const sets = Object.entries(spec.sets || {}).map(([k, v]) => `${k} = ${fmt(v)}`);
    this.fixed.textContent = `Preset ${spec.scenario}, ${spec.duration_s} s flights, ` +
      `${spec.seeds} seed(s); fixed: ${sets.length ? sets.join(", ") : "the preset's values"}.`;
  }

  async init() {
    for (const [key, label] of Object.entries(METRICS)) this.metric.add(new Option(label, key));
    for (const ch of CHANNELS) this.channel.add(new Option(ch, ch));
    this.metric.addEventListener("change", () => this.draw());
    this.channel.addEventListener("change", () => this.showMap(this.record, false));
    this.form.addEventListener("submit", (ev) => {
      ev.preventDefault();
      this.start();
    });
    $("#sweep-cancel").addEventListener("click", () => this.cancel());
    window.addEventListener("tetherlab:sweep", (ev) => this.onProgress(ev.detail.sweep));
    const [spec, live, presets, listing] = await Promise.all([
      api("GET", "/api/spec"), api("GET", "/api/params"), api("GET", "/api/presets"),
      api("GET", "/api/sweeps")]);
    // Not axes: the twin switch, what is not a flight parameter (`flight: false`, the speed),
    // and a second name of a parameter (`alias_of`: wind_dir_deg is wind_dir_rad in degrees).
    this.spec = spec.filter((p) => p.flight !== false && !p.alias_of
                                   && (p.kind !== "boolean" || p.name !== "twin"));
    this.live = live;
    this.scenario.add(new Option("the live flight", LIVE));
    for (const p of presets.presets) this.scenario.add(new Option(`preset ${p.name}`, p.name));
    for (const which of ["x", "y"]) {
      const select = $(`#sweep-${which}`);
      select.add(new Option("(none)", ""));
      for (const p of this.spec) {
        select.add(new Option(`${p.label}${p.unit ? ` [${p.unit}]` : ""} — ${p.name}`, p.name));
      }
      select.addEventListener("change", () => {
        const p = this.spec.find((q) => q.name === select.value);
        $(`#sweep-${which}-values`).value = p ? defaultValues(p, this.live) : "";
      });
    }
    // The number boxes' ranges are the server's (the request model's constraints).
    for (const [name, id] of [["seeds", "#sweep-seeds"], ["duration_s", "#sweep-duration"]]) {
      const limit = listing.limits?.[name];
      if (!limit) continue;
      const input = $(id);
      input.min = String(limit.min);
      input.max = String(limit.max);
      input.step = limit.step !== undefined ? String(limit.step) : "any";
    }
    this.defaultRequest = listing.default;
    this.fillForm(listing.default);
    this.list(listing.sweeps);
    this.onProgress(listing.current, false);
    if (listing.current.state !== "running" && listing.sweeps.length) {
      this.showMap(listing.sweeps[0], false);
    }
  }

  // Put a sweep's request (the POST body: scenario, axes, seeds, duration_s) into the form.
  fillForm(request) {
    if (!request) return;
    this.scenario.value = request.scenario ?? LIVE;
    const axes = request.axes || [];
    ["x", "y"].forEach((which, i) => {
      $(`#sweep-${which}`).value = axes[i]?.name ?? "";
      $(`#sweep-${which}-values`).value = axes[i] ? axisText(axes[i]) : "";
    });
    $("#sweep-seeds").value = String(request.seeds ?? 1);
    $("#sweep-duration").value = String(request.duration_s ?? 20);
  }

  axes() {
    const out = [];
    for (const which of ["x", "y"]) {
      const name = $(`#sweep-${which}`).value;
      if (!name) continue;
      const p = this.spec.find((q) => q.name === name);
      out.push(parseAxis(name, $(`#sweep-${which}-values`).value, p?.kind));
    }
    return out;
  }

  async start() {
    const body = {
      axes: this.axes(),
      seeds: Number($("#sweep-seeds").value),
      duration_s: Number($("#sweep-duration").value),
    };
    if (this.scenario.value !== LIVE) body.scenario = this.scenario.value;
    try {
      this.onProgress(await api("POST", "/api/sweeps", body));
    } catch (err) {
      this.say(`not started: ${err.message}`);
    }
  }

  async cancel() {
    try {
      this.onProgress(await api("POST", "/api/sweeps/cancel", {}));
    } catch (err) {
      this.say(err.message);
    }
  }

  say(text) {
    this.status.textContent = text;
  }

  // A status from the server (POST answer, GET /api/sweeps or a websocket message).
  onProgress(s, fetchWhenDone = true) {
    if (!s) return;
    this.showFixed(s.spec);
    const running = s.state === "running";
    this.form.dataset.state = s.state;
    this.bar.dataset.done = String(s.done);
    this.bar.dataset.total = String(s.total);
    $("#sweep-start").disabled = running;
    $("#sweep-cancel").disabled = !running;
    this.bar.max = Math.max(s.total, 1);
    this.bar.value = s.done;
    const count = `${s.done} / ${s.total} flights`;
    if (running) {
      const rate = s.elapsed_s > 0 ? s.done / s.elapsed_s : 0;
      const left = rate > 0 ? `, about ${Math.ceil((s.total - s.done) / rate)} s left` : "";
      this.say(`running: ${count}${left}`);
    } else if (s.state === "idle") {
      this.say(`no sweep yet (at most ${s.max_flights} flights)`);
    } else {
      this.say(`${s.state}: ${count} in ${s.elapsed_s.toFixed(1)} s` +
               `${s.error ? ` — ${s.error}` : ""}`);
    }
    if (s.state === "done" && fetchWhenDone && s.id && s.id !== this.record?.id) {
      api("GET", "/api/sweeps").then((listing) => {
        this.list(listing.sweeps);
        const rec = listing.sweeps.find((r) => r.id === s.id);
        if (rec) this.showMap(rec, false);
      }).catch((err) => this.say(err.message));
    }
  }

  list(sweeps) {
    const ul = $("#sweep-list");
    ul.replaceChildren(...sweeps.map((r) => {
      const li = document.createElement("li");
      li.dataset.id = r.id;
      const axes = Object.entries(r.spec.grids).map(([k, v]) => `${k} (${v.length})`).join(" × ");
      const show = document.createElement("button");
      show.type = "button";
      show.className = "small sweep-show";
      show.textContent = "show";
      show.title = "draw this sweep's map and put its settings back in the form";
      show.addEventListener("click", () => this.showMap(r, true));
      const link = document.createElement("a");
      link.href = r.parquet;
      link.download = `sweep-${r.id}.parquet`;
      link.textContent = "Parquet";
      li.append(`${r.id}: ${r.spec.scenario}, ${axes || "no axis"}, ${r.spec.seeds} seeds, ` +
                `${r.flights} flights `, show, " ", link);
      li.title = r.command ? `on the command line: ${r.command}` : "";
      return li;
    }));
  }

  async showMap(record, restoreForm) {
    if (!record) return;
    const axes = Object.keys(record.spec.grids);
    const q = new URLSearchParams({ channel: this.channel.value || "roll" });
    if (axes[0]) q.set("x", axes[0]);
    if (axes[1]) q.set("y", axes[1]);
    try {
      this.map = await api("GET", `/api/sweeps/${record.id}/map?${q}`);
      this.record = record;
      this.showFixed(record.spec);
      if (restoreForm) this.fillForm(record.request);
      $("#sweep-map-controls").hidden = false;
      this.draw();
    } catch (err) {
      this.say(err.message);
    }
  }

  // The colour of each cell and the legend of the chosen metric.
  colouring(key) {
    const m = this.map;
    if (key === "ratio") {
      const s = m.ratio_scale;
      return {
        cell: (iy, ix) => m.ratio_colour[iy][ix] ?? "#dddddd",
        light: (iy, ix) => {
          const v = m.ratio[iy][ix];
          return !(Number.isFinite(v) && Math.abs(Math.log10(v)) > 0.6 * s.decades);
        },
        legend: this.legend(s.colorscale, s.positions, s.labels.map((t, i) =>
          (i === 0 ? `≤ ${t}` : i === s.labels.length - 1 ? `≥ ${t}` : t)),
        "fixed / adaptive RMS, log scale: blue, the fixed gain does better; red, adaptation pays"),
      };
    }
    const flat = m[key].flat().filter(Number.isFinite);
    let [lo, hi] = [Math.min(...flat), Math.max(...flat)];
    if (key === "fixed_diverged_fraction") [lo, hi] = [0, 1];
    const span = hi > lo ? hi - lo : 1;
    const t = (iy, ix) => (Number.isFinite(m[key][iy][ix]) ? (m[key][iy][ix] - lo) / span : NaN);
    const stops = VIRIDIS.map((_, i) => [i / (VIRIDIS.length - 1), viridis(i / (VIRIDIS.length - 1))]);
    return {
      cell: (iy, ix) => viridis(t(iy, ix)),
      light: (iy, ix) => !(t(iy, ix) > 0.6),
      legend: this.legend(stops, [0, 1], [fmt(lo), fmt(hi)], METRICS[key]),
    };
  }

  legend(stops, positions, labels, title) {
    const box = document.createElement("div");
    box.id = "sweep-legend";
    box.className = "sweep-legend";
    box.style.cssText = "margin: 6px 0 2px; max-width: 520px; font-size: 0.8rem;";
    const bar = document.createElement("div");
    bar.className = "sweep-legend-bar";
    bar.style.cssText = `height: 12px; border: 1px solid #999; background: ${gradient(stops)};`;
    const ticks = document.createElement("div");
    ticks.style.cssText = "position: relative; height: 1.3em;";
    positions.forEach((p, i) => {
      const mark = document.createElement("span");
      mark.className = "sweep-legend-tick";
      mark.dataset.position = String(p);
      mark.textContent = labels[i];
      const shift = p <= 0 ? "0" : p >= 1 ? "-100%" : "-50%";
      mark.style.cssText = `position: absolute; left: ${100 * p}%; white-space: nowrap; ` +
        `transform: translateX(${shift});`;
      ticks.append(mark);
    });
    const caption = document.createElement("div");
    caption.textContent = title;
    box.append(bar, ticks, caption);
    return box;
  }

  draw() {
    const m = this.map;
    if (!m) return;
    const key = this.metric.value || "ratio";
    const colours = this.colouring(key);
    const z = m[key];
    const xs = m.x ? m.x.values : ["all"];
    const ys = m.y ? m.y.values : ["all"];
    const table = document.createElement("table");
    table.className = "sweep-heatmap";
    table.id = "sweep-heatmap";
    table.style.borderCollapse = "collapse";
    const caption = document.createElement("p");
    caption.className = "sweep-caption";
    caption.textContent = `${METRICS[key]}, ${m.channel}: median over ${m.seeds} seed(s). ` +
      "× : the fixed gain diverged in more than half. Hatched: the rotors cannot carry the " +
      `tether up to the ${fmt(m.alt_target_m)} m target. Click a cell to fly it live.`;
    // Rows from the highest y value down, like a plot's axis; the y title runs up the left.
    for (let iy = ys.length - 1; iy >= 0; iy--) {
      const tr = table.insertRow();
      if (iy === ys.length - 1) {
        const title = document.createElement("th");
        title.rowSpan = ys.length;
        title.id = "sweep-y-title";
        title.className = "sweep-axis-title";
        title.textContent = m.y ? m.y.title : "";
        title.style.cssText = "writing-mode: vertical-rl; transform: rotate(180deg); " +
          "font-weight: normal; padding: 0 6px;";
        tr.append(title);
      }
      const th = document.createElement("th");
      th.scope = "row";
      th.textContent = m.y ? tick(ys[iy]) : "";
      th.style.cssText = "font-weight: normal; text-align: right; padding-right: 4px;";
      tr.append(th);
      xs.forEach((_, ix) => {
        const td = tr.insertCell();
        td.style.padding = "0";
        const v = z[iy][ix];
        const climbs = !m.cannot_climb[iy][ix];
        const b = document.createElement("button");
        b.type = "button";
        b.className = "sweep-cell";
        b.dataset.ix = String(ix);
        b.dataset.iy = String(iy);
        b.dataset.value = v === null ? "" : String(v);
        b.dataset.ratio = m.ratio[iy][ix] === null ? "" : String(m.ratio[iy][ix]);
        b.dataset.fails = String(Boolean(m.fixed_fails[iy][ix]));
        b.dataset.cannotClimb = String(!climbs);
        const colour = colours.cell(iy, ix);
        b.dataset.colour = colour;
        b.style.backgroundColor = colour;
        if (!climbs) b.style.backgroundImage = HATCH;
        b.style.color = colours.light(iy, ix) ? "#111" : "#fff";
        b.style.cssText += "min-width: 46px; padding: 7px 2px; border: 1px solid #fff; " +
          "font-size: 0.75rem; cursor: pointer;";
        b.textContent = `${fmt(v)}${m.fixed_fails[iy][ix] ? " ×" : ""}`;
        const cell = m.member[iy][ix];
        const ceiling = climbs ? "" : `; cannot climb above ${m.ceiling_m[iy][ix].toFixed(1)} m`;
        b.title = `${Object.entries(cell.params).map(([k, val]) => `${k} = ${fmt(val)}`)
          .join(", ")}${ceiling}; seed ${cell.seed}: fly it live`;
        b.addEventListener("click", () => this.fly(cell));
        td.append(b);
      });
    }
    const foot = table.insertRow();
    foot.append(document.createElement("th"), document.createElement("th"));
    for (const x of xs) {
      const th = document.createElement("th");
      th.scope = "col";
      th.textContent = tick(x);
      th.style.fontWeight = "normal";
      foot.append(th);
    }
    const titleRow = table.insertRow();
    titleRow.append(document.createElement("th"), document.createElement("th"));
    const xTitle = document.createElement("th");
    xTitle.colSpan = xs.length;
    xTitle.id = "sweep-x-title";
    xTitle.className = "sweep-axis-title";
    xTitle.textContent = m.x ? m.x.title : "all flights";
    xTitle.style.fontWeight = "normal";
    titleRow.append(xTitle);
    $("#sweep-download").href = this.record.parquet;
    this.mapBox.replaceChildren(caption, table, colours.legend);
  }

  // Load the flight that stands for a cell into the live lab and fly it: the sweep's settings
  // that differ from the live flight now, the cell's axis values, then a reset to its seed.
  async fly(cell) {
    try {
      const rec = this.record;
      const state = await api("GET", "/api/state");
      if (state.preset !== rec.spec.scenario) {
        await api("POST", "/api/preset", { name: rec.spec.scenario });
      }
      const now = await api("GET", "/api/params");
      const changes = {};
      for (const [k, v] of Object.entries(rec.live)) {
        if (k !== "wind_dir_deg" && k in now && now[k] !== v) changes[k] = v;
      }
      Object.assign(changes, cell.params);
      await api("PATCH", "/api/params", changes);
      await api("POST", "/api/control", { action: "reset", seed: cell.seed });
      await api("POST", "/api/control", { action: "start" });
      this.say(`flying live: ${Object.entries(cell.params)
        .map(([k, v]) => `${k} = ${fmt(v)}`).join(", ")}, seed ${cell.seed}`);
    } catch (err) {
      this.say(`could not load the flight: ${err.message}`);
    }
  }
}

const view = new SweepsView();
view.init().catch((err) => view.say(`sweeps unavailable: ${err.message}`));
