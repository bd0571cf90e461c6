// The two websockets. Each connects with a fresh single-use ticket (POST /api/v1/ws-ticket),
// reconnects by itself when it closes, and decodes msgpack. Telemetry frames carry every tick
// since the last frame as a float32 block: the block is copied before it is viewed as a
// Float32Array (the decoder's view may start at any byte, a Float32Array needs 4-byte alignment).

import { post } from "./api.js";

const decode = (bytes) => globalThis.MessagePack.decode(bytes);

export class Socket {
  /**
   * @param {string} path            "/ws/telemetry" or "/ws/events"
   * @param {(msg: object) => void} onMessage
   * @param {(state: object) => void} onState  {state: "connecting"|"live"|"lost"|"signed-out", attempt, reason}
   */
  constructor(path, onMessage, onState) {
    this.path = path;
    this.onMessage = onMessage;
    this.onState = onState;
    this.ws = null;
    this.attempt = 0;
    this.stopped = false;
    this.timer = null;
  }

  start() {
    this.stopped = false;
    this._connect();
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close();
  }

  async _connect() {
    if (this.stopped) return;
    this.onState({ state: this.attempt ? "lost" : "connecting", attempt: this.attempt });
    const t = await post("/api/v1/ws-ticket");
    if (this.stopped) return;
    if (t.status === 401) {
      this.onState({ state: "signed-out", attempt: this.attempt, reason: t.error });
      return;
    }
    if (!t.ok) {
      this._retry(`no ticket: ${t.error}`);
      return;
    }
    const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}${this.path}` +
      `?ticket=${encodeURIComponent(t.data.ticket)}`;
    const ws = new WebSocket(url);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    ws.onopen = () => {
      this.attempt = 0;
      this.onState({ state: "live", attempt: 0 });
    };
    ws.onmessage = (ev) => {
      let msg;
      try {
        msg = decode(new Uint8Array(ev.data));
      } catch (e) {
        console.warn(`${this.path}: a frame that does not decode`, e);
        return;
      }
      this.onMessage(msg);
    };
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      this._retry(ev.reason || `closed (${ev.code})`);
    };
  }

  _retry(reason) {
    if (this.stopped) return;
    this.attempt += 1;
    this.onState({ state: "lost", attempt: this.attempt, reason });
    const wait = Math.min(5000, 250 * 2 ** Math.min(this.attempt, 5));
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this._connect(), wait);
  }
}

/**
 * A telemetry frame as rows: {seq, n, columns, rows: Float32Array(n × columns.length),
 * t: Float64Array(n) (each tick's cell time: float32 cannot tell ticks apart after hours),
 * droppedTicks}. Null for anything that is not one.
 */
export function frameRows(msg) {
  if (!msg || msg.type !== "telemetry") return null;
  if (msg.dtype !== "<f4") {
    console.warn(`telemetry: dtype ${msg.dtype} is not little-endian float32`);
    return null;
  }
  const src = msg.data; // a Uint8Array view into the message, at any offset
  const copy = new Uint8Array(src.byteLength);
  copy.set(src);
  const rows = new Float32Array(copy.buffer, 0, msg.n * msg.columns.length);
  let t;
  if (msg.t && msg.t_dtype === "<f8") {
    const tc = new Uint8Array(msg.t.byteLength);
    tc.set(msg.t);
    t = new Float64Array(tc.buffer, 0, msg.n);
  } else {
    const w = msg.columns.length;
    const it = msg.columns.indexOf("t_s");
    t = new Float64Array(msg.n);
    for (let i = 0; i < msg.n; i++) t[i] = rows[i * w + it];
  }
  return {
    seq: msg.seq,
    n: msg.n,
    columns: msg.columns,
    rows,
    t,
    droppedTicks: msg.dropped_ticks || 0,
    sentMs: Number.isFinite(msg.sent_ms) ? msg.sent_ms : null, // the server's wall clock at send
  };
}

/** Counts what arrives and what is lost (gaps in the frames' seq numbers). */
export class FrameStats {
  constructor() {
    this.frames = 0;
    this.ticks = 0;
    this.lost = 0;
    this.droppedTicks = 0;
    this.lastSeq = null;
    this.recent = []; // [wall ms, ticks, latency ms] of the last frames
    this.minOffset = Infinity;
    this.transit = []; // [wall ms, ms from the server's send to this handler] of the last 10 s
  }

  note(frame, lastT) {
    const now = performance.now();
    if (this.lastSeq !== null && frame.seq > this.lastSeq + 1) this.lost += frame.seq - this.lastSeq - 1;
    this.lastSeq = frame.seq;
    this.frames += 1;
    this.ticks += frame.n;
    this.droppedTicks += frame.droppedTicks;
    // Latency above the quickest frame seen lately: wall clock minus the last tick's cell time.
    const offset = now - lastT * 1000;
    this.recent.push([now, frame.n, offset]);
    while (this.recent.length && now - this.recent[0][0] > 10000) this.recent.shift();
    // The quickest of the last 2 s: a cell slightly slower than real time drifts little in 2 s.
    let min = Infinity;
    for (let i = this.recent.length - 1; i >= 0 && now - this.recent[i][0] <= 2000; i--) {
      if (this.recent[i][2] < min) min = this.recent[i][2];
    }
    this.minOffset = min;
    // Measured latency, where the frame says when it left the server: Date.now() and the server's
    // clock agree on one machine (or under NTP); an answer far outside [−50 ms, 60 s] means they
    // do not, and the estimate above stands in.
    if (frame.sentMs !== null) {
      const d = Date.now() - frame.sentMs;
      if (d > -50 && d < 60000) this.transit.push([now, Math.max(0, d)]);
      while (this.transit.length && now - this.transit[0][0] > 10000) this.transit.shift();
    }
  }

  /** p50/p95/max of the measured send-to-handler latency over the last 10 s, or null. */
  transitStats() {
    if (!this.transit.length) return null;
    const d = this.transit.map((x) => x[1]).sort((a, b) => a - b);
    const q = (p) => d[Math.min(d.length - 1, Math.floor(p * d.length))];
    return { p50: q(0.5), p95: q(0.95), max: d[d.length - 1], n: d.length };
  }

  /** Frames/s, ticks/s and the latency (ms above the quickest) over the last 10 s. */
  rates() {
    const r = this.recent;
    if (r.length < 2) return { fps: 0, tps: 0, latency: 0, gapMs: 0 };
    const span = (r[r.length - 1][0] - r[0][0]) / 1000;
    let ticks = 0;
    for (let i = 1; i < r.length; i++) ticks += r[i][1];
    let gap = 0;
    for (let i = 1; i < r.length; i++) gap = Math.max(gap, r[i][0] - r[i - 1][0]);
    return {
      gapMs: gap,
      fps: (r.length - 1) / span,
      tps: ticks / span,
      latency: r[r.length - 1][2] - this.minOffset,
    };
  }
}
