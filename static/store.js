// Telemetry store: the flight as the page holds it, filled from `frames` messages (their rows
// mapped to names by the socket, see socket.js) and from GET /api/telemetry/rows (a page opened
// mid-flight backfills what it missed).
//
// Two buffers, both bounded whatever the flight's length or speed:
// - the recent window: the last `capacity` rows at full rate (3000 rows = 60 s at 50 Hz), one
//   ring buffer per field;
// - the whole flight, decimated: every `stride`-th row, at most `wholeCapacity` rows; when it is
//   full every other row is dropped and the stride doubles (an hour at 50 Hz: stride 64).
// A chart asks for a time window (`view(t0, t1)`): from the recent buffer when the window lies in
// it, else from the whole flight (with the recent rows after its last one). Missing values (JSON
// null) are stored as NaN, which the charts draw as a gap.
//
// Flag fields (faults, the band binding, identification freezing) are watched at full rate as the
// rows arrive: `events(marker)` gives the times they rose, over the whole flight.

const EVENTS_KEEP = 40; // rises kept per watched flag (the charts label the first ones)

// A derived trace's samples (app/figures.py Derived): "sum" = offset + sum(weight * field),
// "rel_error" = 100 (a / b - 1). `get(name)` returns a field's samples.
export function derivedValues(rule, get) {
  const cols = rule.fields.map((f) => get(f));
  const n = cols.length ? cols[0].length : 0;
  const out = new Float64Array(n);
  if (rule.op === "rel_error") {
    const [a, b] = cols;
    for (let i = 0; i < n; i++) out[i] = 100 * (a[i] / b[i] - 1);
    return out;
  }
  const w = rule.weights && rule.weights.length ? rule.weights : cols.map(() => 1);
  out.fill(rule.offset || 0);
  cols.forEach((c, k) => {
    for (let i = 0; i < n; i++) out[i] += w[k] * c[i];
  });
  return out;
}

// The key of a marker's watch (its field, bit mask and rule).
export function markerKey(m) {
  return `${m.field}|${m.bits || 0}|${m.first_only ? 1 : 0}|${m.quiet_s ?? 2}|${m.after_s ?? 0}`;
}

class Ring {
  constructor(capacity) {
    this.capacity = capacity;
    this.cols = new Map();
    this.head = 0;
    this.count = 0;
  }

  col(name) {
    let col = this.cols.get(name);
    if (!col) {
      col = new Float64Array(this.capacity).fill(NaN);
      this.cols.set(name, col);
    }
    return col;
  }

  clear() {
    for (const col of this.cols.values()) col.fill(NaN);
    this.head = 0;
    this.count = 0;
  }

  // Samples [i0, i1) of the field, oldest first (index 0 = the oldest held).
  slice(name, i0, i1) {
    const n = Math.max(0, i1 - i0);
    const out = new Float64Array(n);
    const col = this.cols.get(name);
    if (!col) return out.fill(NaN);
    const start = (this.head - this.count + i0 + this.capacity * 2) % this.capacity;
    const first = Math.min(n, this.capacity - start);
    out.set(col.subarray(start, start + first), 0);
    if (first < n) out.set(col.subarray(0, n - first), first);
    return out;
  }

  at(name, i) {
    const col = this.cols.get(name);
    if (!col || i < 0 || i >= this.count) return NaN;
    return col[(this.head - this.count + i + this.capacity * 2) % this.capacity];
  }
}

// The whole flight, decimated (see the top of the file). Rows are appended in time order.
class Whole {
  constructor(capacity) {
    this.capacity = capacity;
    this.cols = new Map();
    this.count = 0;
    this.stride = 1; // source rows per kept row
    this.since = Infinity; // source rows since the last kept one
  }

  clear() {
    this.cols.clear();
    this.count = 0;
    this.stride = 1;
    this.since = Infinity;
  }

  // One row of `fields` (its cells as given), worth `weight` source rows (a backfilled row of
  // the server's stride is worth that stride).
  push(fields, row, weight = 1) {
    this.since += weight;
    if (this.since < this.stride) return;
    this.since = 0;
    if (this.count >= this.capacity) this._halve();
    const i = this.count++;
    for (let j = 0; j < fields.length; j++) {
      let col = this.cols.get(fields[j]);
      if (!col) {
        col = new Float64Array(this.capacity).fill(NaN);
        this.cols.set(fields[j], col);
      }
      const v = row[j];
      col[i] = typeof v === "number" ? v : NaN;
    }
  }

  _halve() {
    const n = this.count;
    for (const col of this.cols.values()) {
      for (let i = 0, k = 0; i < n; i += 2, k++) col[k] = col[i];
      col.fill(NaN, Math.ceil(n / 2));
    }
    // The last kept row was dropped when n is even: the rows since the newest one held grow.
    if (n % 2 === 0) this.since += this.stride;
    this.count = Math.ceil(n / 2);
    this.stride *= 2;
  }

  slice(name, i0, i1) {
    const col = this.cols.get(name);
    const out = new Float64Array(Math.max(0, i1 - i0));
    if (!col) return out.fill(NaN);
    out.set(col.subarray(i0, i1));
    return out;
  }
}

// The first index of sorted `get(i)`, i in [0, n), with a value >= t.
function lowerBound(get, n, t) {
  let lo = 0;
  let hi = n;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (get(mid) < t) lo = mid + 1;
    else hi = mid;
  }
  return lo;
}

export class Store {
  constructor(capacity = 3000, wholeCapacity = 4000) {
    this.capacity = capacity;
    this.recent = new Ring(capacity);
    this.whole = new Whole(wholeCapacity);
    this.version = 0; // bumped on every change; keys the caches
    this.totalRows = 0;
    this.lastT = -Infinity;
    this._views = new Map();
    this._viewsVersion = -1;
    this._fieldsKey = "";
    this._fieldsRef = null;
    this._fieldCols = [];
    this._absent = [];
    this._watch = new Map(); // marker key -> {m, on, lastOnT, rises}
  }

  get count() {
    return this.recent.count;
  }

  // The time of the oldest row held (the whole flight's first, when it has one).
  get firstT() {
    const w = this.whole.count ? this.whole.cols.get("t_s")?.[0] : NaN;
    const r = this.recent.at("t_s", 0);
    return Number.isFinite(w) ? Math.min(w, Number.isFinite(r) ? r : Infinity) : r;
  }

  clear() {
    this.recent.clear();
    this.whole.clear();
    this.lastT = -Infinity;
    this._fieldsKey = "";
    this._fieldsRef = null;
    for (const w of this._watch.values()) Object.assign(w, { on: false, lastOnT: -Infinity,
      rises: [] });
    this.version++;
  }

  // Watch the flag fields of these markers (app/figures.py Marker) from now on.
  watch(markers) {
    const fresh = [];
    for (const m of markers) {
      const key = markerKey(m);
      if (!this._watch.has(key)) {
        const w = { m, on: false, lastOnT: -Infinity, rises: [] };
        this._watch.set(key, w);
        fresh.push(w);
      }
    }
    this._fieldsKey = ""; // the next push looks the watched fields up again
    if (!fresh.length || !this.count) return;
    // The rows already held (the whole flight's, decimated): their rises, as well as they show.
    const v = this.view(-Infinity, Infinity);
    const t = v.series("t_s");
    for (const w of fresh) {
      const y = v.series(w.m.field);
      for (let i = 0; i < t.length; i++) this._edge(w, y[i], t[i]);
    }
  }

  // The times the marker's flag rose (see app/figures.py Marker), oldest first.
  events(m) {
    return this._watch.get(markerKey(m))?.rises || [];
  }

  _layout(fields) {
    const key = fields === this._fieldsRef ? this._fieldsKey : fields.join(",");
    this._fieldsRef = fields;
    if (key === this._fieldsKey) return;
    this._fieldsKey = key;
    this._fieldCols = fields.map((f) => this.recent.col(f));
    // Fields absent from this layout keep NaN from now on.
    const present = new Set(fields);
    this._absent = [...this.recent.cols.keys()]
      .filter((f) => !present.has(f))
      .map((f) => this.recent.cols.get(f));
    this._watchIdx = [...this._watch.values()].map((w) => [w, fields.indexOf(w.m.field)]);
  }

  // Append rows laid out as `fields`, each worth `weight` source rows (a backfill's stride).
  // Returns true when the time column went backwards, i.e. the run was reset or the server
  // restarted, in which case the old samples were dropped first.
  push(fields, rows, weight = 1) {
    // The socket hands the same names array with every message of one layout: compare it first,
    // and join the names only when a different array comes.
    this._layout(fields);
    const cols = this._fieldCols;
    const absent = this._absent;
    const ring = this.recent;
    const ti = fields.indexOf("t_s");
    let reset = false;
    for (const row of rows) {
      let t = NaN;
      if (ti >= 0) {
        t = row[ti];
        if (typeof t === "number" && t < this.lastT - 1e-9) {
          this.clear();
          this._layout(fields);
          reset = true;
        }
        if (typeof t === "number") this.lastT = t;
      }
      const h = ring.head;
      for (let j = 0; j < cols.length; j++) {
        const v = row[j];
        cols[j][h] = typeof v === "number" ? v : NaN;
      }
      for (const col of absent) col[h] = NaN;
      ring.head = (h + 1) % ring.capacity;
      if (ring.count < ring.capacity) ring.count++;
      this.whole.push(fields, row, weight);
      for (const [w, j] of this._watchIdx) if (j >= 0) this._edge(w, row[j], t);
    }
    this.totalRows += rows.length;
    this.version++;
    return reset;
  }

  _edge(w, v, t) {
    const bits = w.m.bits || 0;
    const on = typeof v === "number" && v === v && (bits ? ((v | 0) & bits) !== 0 : v > 0.5);
    if (on && !w.on && !(w.m.first_only && w.rises.length) && !(t < (w.m.after_s ?? 0)) &&
        t - w.lastOnT >= (w.m.quiet_s ?? 2) && w.rises.length < EVENTS_KEEP) {
      w.rises.push(t);
    }
    if (on) w.lastOnT = t;
    w.on = on;
  }

  // The rows held within [t0, t1]: an object whose `series(name, scale)` and `derived(rule,
  // scale)` return the samples (oldest first, fresh typed arrays, cached until the next push).
  view(t0 = -Infinity, t1 = Infinity) {
    if (this._viewsVersion !== this.version) {
      this._views.clear();
      this._viewsVersion = this.version;
    }
    const key = `${t0},${t1}`;
    let v = this._views.get(key);
    if (!v) {
      v = this._makeView(t0, t1);
      this._views.set(key, v);
    }
    return v;
  }

  _makeView(t0, t1) {
    const ring = this.recent;
    const rt = (i) => ring.at("t_s", i);
    const recentFirst = ring.count ? rt(0) : Infinity;
    const parts = []; // [source, i0, i1]
    // The recent rows when they hold the whole flight (the buffer is not full yet) or nearly all
    // of the window (a window as long as the buffer starts a sample before its oldest row).
    const end = Math.min(t1, this.lastT);
    const useRecent = !this.whole.count || ring.count < ring.capacity ||
      (Number.isFinite(t0) && t0 >= recentFirst - 0.05 * Math.max(0, end - t0));
    if (useRecent) {
      parts.push([ring, lowerBound(rt, ring.count, t0), lowerBound(rt, ring.count, t1 + 1e-9)]);
    } else {
      const wt = this.whole.cols.get("t_s");
      const wn = this.whole.count;
      const wget = (i) => wt[i];
      const a = lowerBound(wget, wn, t0);
      const b = lowerBound(wget, wn, t1 + 1e-9);
      parts.push([this.whole, a, b]);
      const last = wn ? wt[wn - 1] : -Infinity;
      // The recent rows after the whole flight's newest one (it keeps every stride-th only).
      const r0 = lowerBound(rt, ring.count, Math.max(last + 1e-9, t0));
      const r1 = lowerBound(rt, ring.count, t1 + 1e-9);
      if (r1 > r0) parts.push([ring, r0, r1]);
    }
    const cache = new Map();
    const length = parts.reduce((n, [, i0, i1]) => n + Math.max(0, i1 - i0), 0);
    const view = {
      length,
      series(name, scale = 1) {
        const k = scale === 1 ? name : `${name}*${scale}`;
        let out = cache.get(k);
        if (out) return out;
        if (scale !== 1) {
          out = Float64Array.from(view.series(name), (x) => x * scale);
        } else {
          out = new Float64Array(length);
          let at = 0;
          for (const [src, i0, i1] of parts) {
            const s = src.slice(name, i0, i1);
            out.set(s, at);
            at += s.length;
          }
        }
        cache.set(k, out);
        return out;
      },
      derived(name, rule, scale = 1) {
        const k = `=${name}*${scale}`;
        let out = cache.get(k);
        if (out) return out;
        out = derivedValues(rule, (f) => view.series(f));
        if (scale !== 1) for (let i = 0; i < out.length; i++) out[i] *= scale;
        cache.set(k, out);
        return out;
      },
    };
    return view;
  }

  // The field's samples of the recent window, oldest first, optionally multiplied by `scale`.
  series(name, scale = 1) {
    return this._recentView().series(name, scale);
  }

  _recentView() {
    const t0 = this.recent.count ? this.recent.at("t_s", 0) : -Infinity;
    return this.view(t0, Infinity);
  }

  latest(name) {
    return this.recent.at(name, this.recent.count - 1);
  }

  // The value of `name` (or of a derived rule) at the row nearest time `t`, from the rows held.
  valueAt(name, t, rule = null) {
    const v = this.view(t - 0.5, t + 0.5);
    const ts = v.series("t_s");
    if (!ts.length) return NaN;
    let best = 0;
    for (let i = 1; i < ts.length; i++) if (Math.abs(ts[i] - t) < Math.abs(ts[best] - t)) best = i;
    const ys = rule ? v.derived(name, rule) : v.series(name);
    return ys[best];
  }
}
