// Telemetry store: one fixed-size ring buffer per field, filled from `frames` messages (their rows
// mapped to names by the socket, see socket.js).
//
// The ring holds the last `capacity` samples (1000 samples = 20 s at the 50 Hz sample rate), so
// every chart trace is bounded to `capacity` points whatever the run's length or speed. Missing
// values (JSON null) are stored as NaN, which plotly draws as a gap.

export class Store {
  constructor(capacity = 1000) {
    this.capacity = capacity;
    this.cols = new Map(); // field name -> Float64Array(capacity)
    this.head = 0; // index of the next write
    this.count = 0; // valid samples, <= capacity
    this.version = 0; // bumped on every change; keys the series cache
    this.totalRows = 0;
    this.lastT = -Infinity;
    this._cache = new Map();
    this._cacheVersion = -1;
    this._fieldsKey = "";
    this._fieldsRef = null;
    this._fieldCols = [];
    this._absent = [];
  }

  clear() {
    for (const col of this.cols.values()) col.fill(NaN);
    this.head = 0;
    this.count = 0;
    this.lastT = -Infinity;
    this.version++;
  }

  _col(name) {
    let col = this.cols.get(name);
    if (!col) {
      col = new Float64Array(this.capacity).fill(NaN);
      this.cols.set(name, col);
    }
    return col;
  }

  // Append rows laid out as `fields`. Returns true when the time column went backwards, i.e. the
  // run was reset or the server restarted, in which case the old samples were dropped first.
  push(fields, rows) {
    // The socket hands the same names array with every message of one layout: compare it first,
    // and join the names only when a different array comes.
    const key = fields === this._fieldsRef ? this._fieldsKey : fields.join(",");
    this._fieldsRef = fields;
    if (key !== this._fieldsKey) {
      this._fieldsKey = key;
      this._fieldCols = fields.map((f) => this._col(f));
      // Fields absent from this layout keep NaN from now on.
      const present = new Set(fields);
      this._absent = [...this.cols.keys()]
        .filter((f) => !present.has(f))
        .map((f) => this.cols.get(f));
    }
    const cols = this._fieldCols;
    const absent = this._absent;
    const ti = fields.indexOf("t_s");
    let reset = false;
    for (const row of rows) {
      if (ti >= 0) {
        const t = row[ti];
        if (typeof t === "number" && t < this.lastT - 1e-9) {
          this.clear();
          reset = true;
        }
        if (typeof t === "number") this.lastT = t;
      }
      const h = this.head;
      for (let j = 0; j < cols.length; j++) {
        const v = row[j];
        cols[j][h] = typeof v === "number" ? v : NaN;
      }
      for (const col of absent) col[h] = NaN;
      this.head = (h + 1) % this.capacity;
      if (this.count < this.capacity) this.count++;
    }
    this.totalRows += rows.length;
    this.version++;
    return reset;
  }

  // The field's samples, oldest first, optionally multiplied by `scale` (e.g. rad -> deg). The
  // result is a fresh typed array (plotly takes typed arrays); it is cached until the next push.
  series(name, scale = 1) {
    if (this._cacheVersion !== this.version) {
      this._cache.clear();
      this._cacheVersion = this.version;
    }
    const key = scale === 1 ? name : `${name}*${scale}`;
    let out = this._cache.get(key);
    if (out) return out;
    const col = this.cols.get(name);
    const n = this.count;
    out = new Float64Array(n);
    if (!col) {
      out.fill(NaN);
    } else {
      const start = (this.head - n + this.capacity) % this.capacity;
      const first = Math.min(n, this.capacity - start);
      out.set(col.subarray(start, start + first), 0);
      if (first < n) out.set(col.subarray(0, n - first), first);
      if (scale !== 1) for (let i = 0; i < n; i++) out[i] *= scale;
    }
    this._cache.set(key, out);
    return out;
  }

  latest(name) {
    const col = this.cols.get(name);
    if (!col || this.count === 0) return NaN;
    return col[(this.head - 1 + this.capacity) % this.capacity];
  }
}
