// The Sweeps view: fly a grid of up to two live parameters times seeds, adaptive against fixed
// gain, and see where adaptation pays.
//
// The axes come from the server's parameter spec (GET /api/spec); every other parameter is the
// live flight's at the moment the sweep starts (the server takes them). A sweep runs on the
// server, outside the 50 Hz loop; its progress arrives as `sweep` messages on the lab's websocket
// (socket.js turns them into `tetherlab:sweep` window events). When it is done the map is drawn as
// a table of coloured cells: the median over seeds of the chosen figure, a cross where the fixed
// gain diverged in more than half the seeds. Clicking a cell loads the flight that stands for it
// (its parameters and seed) into the live lab and flies it.

const $ = (sel) => document.querySelector(sel);
const CHANNELS = ["roll", "pitch", "yaw", "alt"];
const METRICS = {
  adaptive_rms: "adaptive RMS error",
  fixed_rms: "fixed-gain RMS error",
  ratio: "fixed / adaptive RMS (above 1: adaptation pays)",
  fixed_diverged_fraction: "fixed gain diverged (fraction of seeds)",
};
// Viridis, five stops: low is dark blue, high is yellow.
const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];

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

function colour(t) {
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

function defaultValues(p, live) {
  if (p.kind === "choice") return (p.choices || []).join(",");
  if (p.kind === "boolean") return "true,false";
  const v = live?.[p.name];
  const lo = p.min ?? 0;
  const hi = p.max ?? 1;
  if (hi - lo <= 100) return `${lo}:${hi}:5`;
  return Number.isFinite(v) ? `${v / 2},${v},${v * 2}` : `${lo}`;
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
    // What the running (or shown) sweep holds fixed: the live settings that differ from its preset.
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
    this.channel.addEventListener("change", () => this.showMap(this.record));
    this.form.addEventListener("submit", (ev) => {
      ev.preventDefault();
      this.start();
    });
    $("#sweep-cancel").addEventListener("click", () => this.cancel());
    window.addEventListener("tetherlab:sweep", (ev) => this.onProgress(ev.detail.sweep));
    const [spec, live] = await Promise.all([api("GET", "/api/spec"), api("GET", "/api/params")]);
    this.spec = spec.filter((p) => p.kind !== "boolean" || p.name !== "twin");
    this.live = live;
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
    $("#sweep-x").value = "tether_density_kg_per_m";
    $("#sweep-x").dispatchEvent(new Event("change"));
    const listing = await api("GET", "/api/sweeps");
    this.list(listing.sweeps);
    this.onProgress(listing.current, false);
    if (listing.current.state !== "running" && listing.sweeps.length) {
      this.showMap(listing.sweeps[0]);
    }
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
    $("#sweep-start").disabled = running;
    $("#sweep-cancel").disabled = !running;
    this.bar.max = Math.max(s.total, 1);
    this.bar.value = s.done;
    if (running) {
      const rate = s.elapsed_s > 0 ? s.done / s.elapsed_s : 0;
      const left = rate > 0 ? `, ${Math.ceil((s.total - s.done) / rate)} s left` : "";
      this.say(`running: ${s.done} of ${s.total} flights${left}`);
    } else if (s.state === "idle") {
      this.say(`no sweep yet (at most ${s.max_flights} flights)`);
    } else {
      this.say(`${s.state}: ${s.done} of ${s.total} flights in ${s.elapsed_s.toFixed(1)} s` +
               `${s.error ? ` — ${s.error}` : ""}`);
    }
    if (s.state === "done" && fetchWhenDone && s.id && s.id !== this.record?.id) {
      api("GET", "/api/sweeps").then((listing) => {
        this.list(listing.sweeps);
        const rec = listing.sweeps.find((r) => r.id === s.id);
        if (rec) this.showMap(rec);
      }).catch((err) => this.say(err.message));
    }
  }

  list(sweeps) {
    const ul = $("#sweep-list");
    ul.replaceChildren(...sweeps.map((r) => {
      const li = document.createElement("li");
      const axes = Object.entries(r.spec.grids).map(([k, v]) => `${k} (${v.length})`).join(" × ");
      const show = document.createElement("button");
      show.type = "button";
      show.className = "small";
      show.textContent = "show";
      show.addEventListener("click", () => this.showMap(r));
      const link = document.createElement("a");
      link.href = r.parquet;
      link.download = `sweep-${r.id}.parquet`;
      link.textContent = "Parquet";
      li.append(`${r.id}: ${axes || "no axis"}, ${r.spec.seeds} seeds, ${r.flights} flights `,
                show, " ", link);
      return li;
    }));
  }

  async showMap(record) {
    if (!record) return;
    const axes = Object.keys(record.spec.grids);
    const q = new URLSearchParams({ channel: this.channel.value || "roll" });
    if (axes[0]) q.set("x", axes[0]);
    if (axes[1]) q.set("y", axes[1]);
    try {
      this.map = await api("GET", `/api/sweeps/${record.id}/map?${q}`);
      this.record = record;
      this.showFixed(record.spec);
      $("#sweep-map-controls").hidden = false;
      this.draw();
    } catch (err) {
      this.say(err.message);
    }
  }

  draw() {
    const m = this.map;
    if (!m) return;
    const key = this.metric.value || "adaptive_rms";
    const z = m[key];
    const flat = z.flat().filter(Number.isFinite);
    let lo = Math.min(...flat);
    let hi = Math.max(...flat);
    if (key === "fixed_diverged_fraction") [lo, hi] = [0, 1];
    const span = hi > lo ? hi - lo : 1;
    const xs = m.x ? m.x.values : ["all"];
    const ys = m.y ? m.y.values : ["all"];
    const table = document.createElement("table");
    table.className = "sweep-heatmap";
    table.id = "sweep-heatmap";
    const caption = document.createElement("p");
    caption.className = "sweep-caption";
    caption.textContent = `${METRICS[key]}, ${m.channel}: median over ${m.seeds} seed(s). ` +
      "× : the fixed gain diverged in more than half. Click a cell to fly it live.";
    // Rows from the highest y value down, like a plot's axis.
    for (let iy = ys.length - 1; iy >= 0; iy--) {
      const tr = table.insertRow();
      const th = document.createElement("th");
      th.scope = "row";
      th.textContent = m.y ? fmt(ys[iy]) : "";
      tr.append(th);
      xs.forEach((_, ix) => {
        const td = tr.insertCell();
        const v = z[iy][ix];
        const b = document.createElement("button");
        b.type = "button";
        b.className = "sweep-cell";
        b.dataset.ix = String(ix);
        b.dataset.iy = String(iy);
        b.dataset.value = v === null ? "" : String(v);
        const t = Number.isFinite(v) ? (v - lo) / span : NaN;
        b.style.background = colour(t);
        b.style.color = t > 0.6 ? "#111" : "#fff";
        b.style.minWidth = "64px";
        b.style.padding = "8px 4px";
        b.style.border = "1px solid #fff";
        b.textContent = `${fmt(v)}${m.fixed_fails[iy][ix] ? " ×" : ""}`;
        const cell = m.member[iy][ix];
        b.title = `${Object.entries(cell.params).map(([k, val]) => `${k} = ${fmt(val)}`)
          .join(", ")}; seed ${cell.seed}: fly it live`;
        b.addEventListener("click", () => this.fly(cell));
        td.append(b);
      });
    }
    const foot = table.insertRow();
    foot.append(document.createElement("th"));
    for (const x of xs) {
      const th = document.createElement("th");
      th.scope = "col";
      th.textContent = fmt(x);
      foot.append(th);
    }
    const axisNote = document.createElement("p");
    axisNote.className = "eq";
    axisNote.textContent = `x: ${m.x ? m.x.name : "–"}; y: ${m.y ? m.y.name : "–"}; ` +
      `colour from ${fmt(lo)} to ${fmt(hi)}.`;
    $("#sweep-download").href = this.record.parquet;
    this.mapBox.replaceChildren(caption, table, axisNote);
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
