// The embedded 3D view: viser's own page, served by the lab server under /viser/, in an iframe.
//
// The iframe's src is in the markup, so it starts loading with the page. Once it has loaded, what
// it loaded is checked (same origin): a JSON error body (e.g. the 404 of a server without the 3D
// view) or a browser error page instead of viser's HTML means "unavailable", as does no load
// within LOAD_TIMEOUT_MS. The frame is then hidden and "3D view unavailable" shown, and /viser/
// is probed again with a backoff (and whenever the dashboard's websocket reconnects, see
// recheck()); the frame is reloaded once it answers. The probe is a GET abandoned as soon as the
// status is known (the route may not answer HEAD, and a 405 would log a console error).
//
// The view can be switched off (hide(): the frame is emptied, which stops its rendering and its
// websocket) and on again (show()); main.js wires that to a button, `?view3d=0` and a remembered
// choice.
//
// Under software WebGL (SwiftShader, llvmpipe: no GPU), every frame of the 3D view costs the CPU
// that the charts need, and a busy compositor starves the page's own animation frames. Then
// - the view's frame rate is capped (the frame is same-origin: its requestAnimationFrame is
//   wrapped), by default at SOFTWARE_FPS, and it does not render at all while scrolled out of view;
//   `maxFps` (`?view3d_fps=N` on the page's address, 0: no cap) overrides the default;
// - its pixel ratio is fixed at SOFTWARE_DPR through viser's own `?fixedDpr=` (its adaptive
//   resolution would only step down to 3/4, after seconds of slow frames): a quarter of the
//   pixels to shade. `pixelRatio` (`?view3d_dpr=R`, 0: viser's own) overrides it;
// - the cookie `tetherlab_render=software` (path /viser) goes with the view's websocket, and the
//   server then leaves the shadow passes out of that client's scene (app/view3d.py).
// Whatever the renderer, the frame is its own compositing layer with its paint contained
// (`will-change: transform; contain: strict`). Without that, under SwiftShader the mere presence
// of the view's WebGL canvas and panel stalled the whole page: with the simulation paused and the
// view drawing once in 4 s, the page got 0.25-0.5 animation frames a second, against 30-40 with
// the frame promoted (and 35 without the view).
//
// The viser client connects its own websocket to /viser (it drops the page's query string); the
// server puts the access token in a cookie when the dashboard is opened with a valid ?token=, so
// that websocket carries it without anything done here.

const SRC = "/viser/";
const RETRY_FIRST_MS = 5000;
const RETRY_MAX_MS = 60000;
const LOAD_TIMEOUT_MS = 20000;
const SOFTWARE_FPS = 8;
const SOFTWARE_DPR = 0.5;
const RENDER_COOKIE = "tetherlab_render";

// Is WebGL drawn on the CPU here? (null: no WebGL at all.)
export function softwareWebGL() {
  try {
    const canvas = document.createElement("canvas");
    const gl = canvas.getContext("webgl2") || canvas.getContext("webgl");
    if (!gl) return null;
    const info = gl.getExtension("WEBGL_debug_renderer_info");
    const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    gl.getExtension("WEBGL_lose_context")?.loseContext();
    return /swiftshader|llvmpipe|softpipe|software|basic render/i.test(name);
  } catch {
    return null;
  }
}

// Wrap a window's requestAnimationFrame so that its callbacks run at most `fps` times a second,
// and not at all while `active()` is false (they wait, in order, until it is true again).
function capFrameRate(win, fps, active) {
  if (!win || win.__tetherlabCapped || !(fps > 0)) return false;
  const raf = win.requestAnimationFrame.bind(win);
  const gap = 1000 / fps;
  const waiting = new Map(); // id -> callback
  let nextId = 1;
  let last = -Infinity;
  let timer = null;
  const run = () => {
    timer = null;
    if (!active()) {
      timer = setTimeout(run, 250);
      return;
    }
    raf((ts) => {
      last = performance.now();
      const due = [...waiting.values()];
      waiting.clear();
      for (const cb of due) cb(ts);
    });
  };
  win.requestAnimationFrame = (cb) => {
    const id = nextId++;
    waiting.set(id, cb);
    if (timer === null) timer = setTimeout(run, Math.max(0, last + gap - performance.now()));
    return id;
  };
  win.cancelAnimationFrame = (id) => {
    waiting.delete(id);
  };
  win.__tetherlabCapped = true;
  return true;
}

export class View3D {
  // panel: the element whose data-state follows the state (for the stylesheet).
  // onChange(state, detail) on every change: "loading" | "ok" | "unavailable" | "off".
  constructor({ frame, fallback, reason, panel, onChange, enabled = true, offDetail = "",
    maxFps = null, pixelRatio = null }) {
    this.frame = frame;
    this.fallback = fallback;
    this.reason = reason;
    this.panel = panel;
    this.onChange = onChange;
    this.state = "loading";
    this.detail = "";
    this.retryMs = RETRY_FIRST_MS;
    this._timer = null;
    this._loadTimer = null;
    this._probing = false;
    this._loaded = false;
    this.maxFps = maxFps; // null: SOFTWARE_FPS under software WebGL, else no cap
    this.capped = 0; // the frame rate cap in force (0: none)
    this._software = softwareWebGL(); // null: no WebGL at all
    let dpr = pixelRatio;
    if (dpr === null || dpr === undefined) {
      const query = new URLSearchParams(window.location.search).get("view3d_dpr");
      dpr = query === null ? null : Number(query);
    }
    if (dpr === null || Number.isNaN(dpr)) {
      dpr = this._software ? SOFTWARE_DPR : 0;
    }
    this.pixelRatio = dpr > 0 ? dpr : 0; // the fixed pixel ratio asked of viser (0: its own)
    // Before the frame's websocket opens (a cookie already set by an earlier page is refreshed).
    document.cookie = this._software
      ? `${RENDER_COOKIE}=software; path=/viser; SameSite=Strict`
      : `${RENDER_COOKIE}=; path=/viser; max-age=0; SameSite=Strict`;
    this.src = this.pixelRatio ? `${SRC}?fixedDpr=${this.pixelRatio}` : SRC;
    frame.style.willChange = "transform";
    frame.style.contain = "strict";
    this.onScreen = true;
    if ("IntersectionObserver" in window) {
      new IntersectionObserver((entries) => {
        for (const e of entries) this.onScreen = e.isIntersecting;
      }).observe(frame);
    }
    frame.addEventListener("load", () => this._onLoad());
    frame.addEventListener("error", () => this._unavailable("the frame failed to load"));
    if (!enabled) {
      this.hide(offDetail);
      return;
    }
    if (this.panel) this.panel.dataset.state = this.state;
    if (this.src !== SRC) {
      // The markup's src started loading with the page: load it again with the pixel ratio.
      this.reload();
      return;
    }
    // The load event may have fired before this module ran.
    if (this._frameDocumentReady()) this._onLoad();
    this._armLoadTimeout();
  }

  _set(state, detail = "") {
    if (state === this.state && detail === this.detail) return;
    this.state = state;
    this.detail = detail;
    const down = state === "unavailable" || state === "off";
    this.frame.hidden = down;
    if (this.panel) this.panel.dataset.state = state;
    if (this.fallback) {
      this.fallback.hidden = !down;
      this.fallback.firstElementChild.textContent =
        state === "off" ? "3D view off" : "3D view unavailable";
    }
    if (this.reason) this.reason.textContent = detail;
    this.onChange?.(state, detail);
  }

  _clearTimers() {
    clearTimeout(this._timer);
    clearTimeout(this._loadTimer);
    this._timer = null;
    this._loadTimer = null;
  }

  _frameDocumentReady() {
    try {
      const doc = this.frame.contentDocument;
      return !!doc && doc.readyState === "complete" && doc.URL !== "about:blank";
    } catch {
      return false;
    }
  }

  _armLoadTimeout() {
    clearTimeout(this._loadTimer);
    this._loaded = false;
    this._loadTimer = setTimeout(() => {
      if (!this._loaded && this.state === "loading") this._unavailable("no answer from /viser/");
    }, LOAD_TIMEOUT_MS);
  }

  // What did the frame load? Same origin, so its document can be looked at.
  _onLoad() {
    if (this.state === "off") return;
    let doc = null;
    try {
      doc = this.frame.contentDocument;
    } catch {
      doc = null; // a browser error page is another origin
    }
    if (!doc) {
      this._unavailable("the frame could not load /viser/");
      return;
    }
    if (doc.URL === "about:blank") return; // not navigated yet
    this._loaded = true;
    clearTimeout(this._loadTimer);
    if (doc.contentType && doc.contentType !== "text/html") {
      this._unavailable(`/viser/ answered ${doc.contentType}, not the 3D viewer`);
      return;
    }
    this.retryMs = RETRY_FIRST_MS;
    this._cap();
    this._set("ok");
  }

  _cap() {
    let fps = this.maxFps;
    if (fps === null || fps === undefined) {
      fps = this._software ? SOFTWARE_FPS : 0;
    }
    try {
      if (capFrameRate(this.frame.contentWindow, fps, () => this.onScreen && !document.hidden)) {
        this.capped = fps;
      }
    } catch {
      // the frame is not ours to touch (it should be: same origin): leave it uncapped
    }
  }

  _unavailable(detail) {
    if (this.state === "off") return;
    const pending = this.state === "unavailable" && this._timer !== null;
    this._set("unavailable", detail);
    if (pending) return; // the probe and the frame's load both noticed: one retry
    const wait = this.retryMs;
    this.retryMs = Math.min(this.retryMs * 2, RETRY_MAX_MS);
    this._timer = setTimeout(() => {
      this._timer = null;
      this.probe();
    }, wait);
  }

  // Is /viser/ there (again)? If so, reload the frame.
  async probe() {
    if (this.state === "off" || this._probing) return;
    this._probing = true;
    let status = 0;
    const abort = new AbortController();
    try {
      const res = await fetch(SRC, { cache: "no-store", signal: abort.signal });
      status = res.status;
    } catch {
      status = 0;
    } finally {
      abort.abort(); // the status is enough: leave the body
      this._probing = false;
    }
    if (this.state === "off") return;
    if (status < 200 || status >= 300) {
      this._unavailable(status ? `/viser/ answered HTTP ${status}` : "/viser/ did not answer");
    } else if (this.state === "unavailable") {
      this.reload();
    }
  }

  // Call when the lab server may have come back (the dashboard's websocket reconnected).
  recheck() {
    if (this.state === "unavailable") {
      clearTimeout(this._timer);
      this._timer = null;
      this.retryMs = RETRY_FIRST_MS;
      this.probe();
    }
  }

  reload() {
    this._clearTimers();
    this._set("loading");
    this._armLoadTimeout();
    this.frame.src = this.src;
  }

  // Switch the view off: the frame is emptied (its rendering and websocket stop).
  hide(detail = "") {
    this._clearTimers();
    this._set("off", detail);
    this.frame.src = "about:blank";
  }

  show() {
    if (this.state === "off") this.reload();
  }
}
