// The websocket to the lab server: same host, path /ws, JSON messages both ways.
//
// Reconnects by itself with exponential backoff (100 ms doubling up to 2 s) and starts over from
// the server's `hello` after every (re)connect.
//
// `frames` messages carry rows only (values in schema order) and the number of the layout they
// were written in (`schema_id`); the names travel once, in `hello` and in `schema` (sent whenever
// they change). LabSocket maps them back: each `frames` message is handed on with `fields` set to
// the names of its layout, so the rest of the page reads `{fields, rows}` as before.

const BACKOFF_FIRST_MS = 100;
const BACKOFF_MAX_MS = 2000;

// ws(s)://<this host>/ws; a ?token=... on the page's address (servers started with
// TETHERLAB_TOKEN) is passed on.
export function socketUrl(loc = window.location) {
  const scheme = loc.protocol === "https:" ? "wss:" : "ws:";
  const token = new URLSearchParams(loc.search).get("token");
  return `${scheme}//${loc.host}/ws${token ? `?token=${encodeURIComponent(token)}` : ""}`;
}

// The field names of each layout the server announced (only the latest is kept: messages arrive
// in order, and the server announces a layout before its first row).
export class RowLayout {
  constructor() {
    this.id = undefined;
    this.names = null;
    this.unmatched = 0; // frames messages dropped: their layout's names were not known
  }

  // Learn the names from a `hello` or `schema` message.
  learn(msg) {
    if (!Array.isArray(msg.schema)) return;
    this.names = msg.schema.map((f) => f.name);
    this.id = msg.schema_id;
  }

  // The names of a `frames` message's rows, or null: a row is never read with another layout's
  // names (or with a count of names that differs from its length).
  fieldsOf(msg) {
    const rows = msg.rows;
    if (!this.names || msg.schema_id !== this.id || !Array.isArray(rows)) return null;
    if (rows.length && (!Array.isArray(rows[0]) || rows[0].length !== this.names.length)) {
      return null;
    }
    return this.names;
  }
}

export class LabSocket {
  // onMessage(msg) for every parsed message; onStatus({connected, retryInMs}) on every change.
  constructor({ url = socketUrl(), onMessage, onStatus }) {
    this.url = url;
    this.onMessage = onMessage;
    this.onStatus = onStatus;
    this.ws = null;
    this.connected = false;
    this.backoffMs = BACKOFF_FIRST_MS;
    this._timer = null;
    this._closedByUs = false;
    this.layout = new RowLayout();
  }

  open() {
    this._closedByUs = false;
    this._connect();
  }

  close() {
    this._closedByUs = true;
    clearTimeout(this._timer);
    if (this.ws) this.ws.close();
  }

  // Send one message; returns false (and drops it) while disconnected: the controls are brought
  // back in line with the server's parameters by the next `hello` anyway.
  send(msg) {
    if (!this.ws || this.ws.readyState !== WebSocket.OPEN) return false;
    this.ws.send(JSON.stringify(msg));
    return true;
  }

  _connect() {
    clearTimeout(this._timer);
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch {
      this._retry();
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.connected = true;
      this.onStatus?.({ connected: true, retryInMs: 0 });
    };
    ws.onmessage = (ev) => {
      let msg;
      try {
        msg = JSON.parse(ev.data);
      } catch {
        return; // not JSON: ignore rather than break the page
      }
      if (!msg || typeof msg !== "object") return;
      if (msg.type === "hello") this.backoffMs = BACKOFF_FIRST_MS;
      if (msg.type === "hello" || msg.type === "schema") {
        this.layout.learn(msg);
      } else if (msg.type === "frames") {
        const fields = this.layout.fieldsOf(msg);
        if (!fields) {
          this.layout.unmatched++;
          return;
        }
        msg.fields = fields;
      }
      if (msg?.type === "sweep") window.dispatchEvent(new CustomEvent("tetherlab:sweep", { detail: msg })); // the Sweeps view (sweeps.js)
      this.onMessage?.(msg);
    };
    ws.onerror = () => {
      // onclose follows; the browser has already logged the failure.
    };
    ws.onclose = () => {
      if (this.ws !== ws) return;
      this.ws = null;
      this.connected = false;
      if (!this._closedByUs) this._retry();
      else this.onStatus?.({ connected: false, retryInMs: null });
    };
  }

  _retry() {
    const wait = this.backoffMs;
    this.backoffMs = Math.min(this.backoffMs * 2, BACKOFF_MAX_MS);
    this.onStatus?.({ connected: false, retryInMs: wait });
    this._timer = setTimeout(() => this._connect(), wait);
  }
}
