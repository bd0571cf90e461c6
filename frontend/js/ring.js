// A bounded ring buffer of ticks: one Float32Array per kept channel (t_s a Float64Array: in float32
// ticks 2 ms apart blur after about an hour of uptime), the oldest ticks overwritten. Memory is
// fixed at construction, however long the page streams.

export class Ring {
  /** @param {string[]} channels  names of the record columns to keep; "t_s" must be first */
  constructor(channels, capacity) {
    this.channels = channels;
    this.capacity = capacity;
    this.data = {};
    for (const c of channels) {
      this.data[c] = c === "t_s" ? new Float64Array(capacity) : new Float32Array(capacity);
    }
    this.written = 0; // ticks ever pushed
    this._map = null;
    this._mapKey = "";
  }

  get size() {
    return Math.min(this.written, this.capacity);
  }

  clear() {
    this.written = 0;
  }

  /** Append a frame's rows (a Float32Array of n × columns.length values); `t`, the ticks' times
   * in float64, replaces the t_s column where given. */
  push(rows, n, columns, t) {
    const key = columns.join(",");
    if (key !== this._mapKey) {
      this._mapKey = key;
      this._map = this.channels.map((c) => columns.indexOf(c));
    }
    const w = columns.length;
    const cap = this.capacity;
    const map = this._map;
    for (let k = 0; k < this.channels.length; k++) {
      const j = map[k];
      const dst = this.data[this.channels[k]];
      let at = this.written % cap;
      if (t && this.channels[k] === "t_s") {
        for (let i = 0; i < n; i++) { dst[at] = t[i]; at = at + 1 === cap ? 0 : at + 1; }
        continue;
      }
      if (j < 0) {
        for (let i = 0; i < n; i++) { dst[at] = NaN; at = at + 1 === cap ? 0 : at + 1; }
        continue;
      }
      for (let i = 0; i < n; i++) {
        dst[at] = rows[i * w + j];
        at = at + 1 === cap ? 0 : at + 1;
      }
    }
    this.written += n;
  }

  /** Physical index of the i-th oldest tick kept (0 ≤ i < size). */
  at(i) {
    const start = this.written > this.capacity ? this.written % this.capacity : 0;
    return (start + i) % this.capacity;
  }

  get(channel, i) {
    return this.data[channel][this.at(i)];
  }

  first(channel = "t_s") {
    return this.size ? this.get(channel, 0) : NaN;
  }

  last(channel = "t_s") {
    return this.size ? this.get(channel, this.size - 1) : NaN;
  }

  /** Logical index of the first tick with t ≥ t0 (time is monotonic inside the ring). */
  lowerBound(t0) {
    const t = this.data.t_s;
    let lo = 0;
    let hi = this.size;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (t[this.at(mid)] < t0) lo = mid + 1;
      else hi = mid;
    }
    return lo;
  }

  /**
   * The min/max envelope of each signal over `bins` equal columns of [t0, t1]: a one-tick spike
   * survives however many ticks share a pixel. A signal is a channel name or a function
   * (ring data, physical index) → value. Empty columns are null (a gap).
   * Returns {x, lo: [[]...], hi: [[]...], ticks}.
   */
  envelope(signals, t0, t1, bins, out) {
    const nS = signals.length;
    if (!out || out.x.length !== bins || out.lo.length !== nS) {
      out = { x: new Array(bins), lo: [], hi: [], mins: [], maxs: [], ticks: 0 };
      for (let s = 0; s < nS; s++) {
        out.lo.push(new Array(bins));
        out.hi.push(new Array(bins));
        out.mins.push(new Float64Array(bins));
        out.maxs.push(new Float64Array(bins));
      }
    }
    const dx = (t1 - t0) / bins;
    for (let b = 0; b < bins; b++) out.x[b] = t0 + (b + 0.5) * dx;
    const mins = out.mins;
    const maxs = out.maxs;
    for (let s = 0; s < nS; s++) {
      mins[s].fill(Infinity);
      maxs[s].fill(-Infinity);
    }
    const t = this.data.t_s;
    const d = this.data;
    const fns = signals.map((s) => (typeof s === "function" ? s : null));
    const arrs = signals.map((s) => (typeof s === "string" ? d[s] : null));
    const n = this.size;
    let ticks = 0;
    for (let i = this.lowerBound(t0); i < n; i++) {
      const p = this.at(i);
      const ti = t[p];
      if (ti > t1) break;
      let b = Math.floor((ti - t0) / dx);
      if (b >= bins) b = bins - 1;
      ticks++;
      for (let s = 0; s < nS; s++) {
        const v = arrs[s] ? arrs[s][p] : fns[s](d, p);
        if (v !== v) continue; // NaN
        if (v < mins[s][b]) mins[s][b] = v;
        if (v > maxs[s][b]) maxs[s][b] = v;
      }
    }
    for (let s = 0; s < nS; s++) {
      const lo = out.lo[s];
      const hi = out.hi[s];
      for (let b = 0; b < bins; b++) {
        const ok = mins[s][b] !== Infinity;
        lo[b] = ok ? mins[s][b] : null;
        hi[b] = ok ? maxs[s][b] : null;
      }
    }
    out.ticks = ticks;
    return out;
  }
}
