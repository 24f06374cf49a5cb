// Follows a job's event log over the WebSocket stream (service/STREAMS.md), resuming after a
// dropped connection from the last sequence number seen, so no event is missed or repeated.
// Where WebSockets never open (a proxy or firewall that blocks them), it falls back to the
// Server-Sent Events stream of the same log, which is plain HTTP.
//
// A stream that the server ends with an `error` event (it cannot go on: a damaged or failed store) is not
// retried: the page says why, and `resume()` tries again when the user asks. A `final` ends the stream too;
// `resume()` follows a job that was continued after it (its refinement is logged after that final).

const MAGIC = "TSF1";

export function parseFrame(buf) {
  const bytes = new Uint8Array(buf);
  if (bytes.length < 8 || String.fromCharCode(...bytes.subarray(0, 4)) !== MAGIC) throw new Error("not a Tessera stream frame");
  const dv = new DataView(buf);
  const h = dv.getUint32(4, true);
  const head = JSON.parse(new TextDecoder().decode(bytes.subarray(8, 8 + h)));
  const sections = {};
  let off = 8 + h;
  for (const [name, len] of head.sections || []) {
    sections[name] = buf.slice(off, off + len);
    off += len;
  }
  return { head, sections };
}

function b64(s) {
  const bin = atob(s);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out.buffer;
}

/** The (head, sections) of an SSE event's JSON data, shaped like a WebSocket frame's. */
export function parseSse(kind, text) {
  const head = JSON.parse(text);
  head.kind = head.kind || kind;
  if (head.seq === undefined) head.seq = null;
  const sections = {};
  for (const [key, name] of [["rgba", "rgba8"], ["samples_i32", "samples_i32"], ["capped_u8", "capped_u8"], ["error_f32", "error_f32"]]) {
    if (typeof head[key] === "string") { sections[name] = b64(head[key]); delete head[key]; }
  }
  return { head, sections };
}

// WebSocket attempts that never opened, in a row, before the stream switches to SSE.
const WS_FAILURES_BEFORE_SSE = 2;
const SSE_KINDS = ["state", "tile", "progress", "final"];

export class JobStream {
  /**
   * handlers: onEvent(head, sections), onConnection(state: "connecting"|"live"|"reconnecting"|"closed", info),
   * onGone(message) for an unknown job. The server's `error` event reaches onEvent (kind "error", `detail`) and
   * stops the stream.
   */
  constructor(jobId, handlers) {
    this.jobId = jobId;
    this.h = handlers;
    this.lastSeq = 0;
    this.finished = false;
    this.failed = null; // the server's error event: why the stream cannot go on
    this.stopped = false;
    this.attempt = 0;
    this.ws = null;
    this.timer = null;
    this.reconnects = 0;
    this.transport = "websocket"; // or "sse" once WebSockets proved blocked
    this.wsFailures = 0; // consecutive WebSocket attempts that never opened
    this.es = null;
  }

  url() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    return `${proto}//${location.host}/v1/jobs/${encodeURIComponent(this.jobId)}/stream?after=${this.lastSeq}`;
  }

  start() {
    this.stopped = false;
    this.connect();
    return this;
  }

  /** Follow the log again from the last event seen: after a `final` (a continued job) or the server's `error`. */
  resume() {
    if (this.stopped || (!this.finished && !this.failed && (this.ws || this.es))) return; // following it already
    if (this.ws) { const ws = this.ws; this.ws = null; ws.close(1000); } // the socket of a final not yet closed
    this.closeSse();
    clearTimeout(this.timer);
    this.finished = false;
    this.failed = null;
    this.attempt = 0;
    this.connect();
  }

  /** Hand one decoded event to the page, once: events already seen (by seq) are dropped. */
  deliver(head, sections) {
    if (head.seq !== null && head.seq !== undefined) {
      if (head.seq <= this.lastSeq) return; // already seen (at-least-once across reconnects)
      this.lastSeq = head.seq;
    }
    if (head.kind === "final") this.finished = true;
    if (head.kind === "error") this.fail(head.detail || "the server ended the stream");
    this.h.onEvent(head, sections);
  }

  /** The server said the stream cannot go on: close it, and reconnect only when asked (resume). */
  fail(detail) {
    this.failed = detail;
    clearTimeout(this.timer);
    if (this.ws) { const ws = this.ws; this.ws = null; ws.close(1000); }
    this.closeSse();
    this.h.onConnection?.("failed", { transport: this.transport, detail });
  }

  connect() {
    clearTimeout(this.timer);
    if (this.stopped || this.finished || this.failed) return;
    if (this.transport === "sse") { this.connectSse(); return; }
    this.h.onConnection?.(this.attempt ? "reconnecting" : "connecting", { attempt: this.attempt, transport: this.transport });
    let ws;
    try { ws = new WebSocket(this.url()); } catch (e) { this.wsFailed(); return; }
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    let opened = false;
    ws.onopen = () => { opened = true; this.attempt = 0; this.wsFailures = 0; this.h.onConnection?.("live", { transport: "websocket" }); };
    ws.onmessage = (m) => {
      if (ws !== this.ws || !(m.data instanceof ArrayBuffer)) return;
      let frame;
      try { frame = parseFrame(m.data); } catch (e) { console.warn(e); return; }
      this.deliver(frame.head, frame.sections);
    };
    ws.onclose = (ev) => {
      if (ws !== this.ws) return;
      this.ws = null;
      if (ev.code === 4404) { this.finished = true; this.h.onGone?.(ev.reason || "no such job"); return; }
      if (this.failed) return;
      if (this.finished || this.stopped) { this.h.onConnection?.("closed", {}); return; }
      if (!opened) { this.wsFailed(); return; }
      this.retry();
    };
    ws.onerror = () => { /* onclose follows and reconnects */ };
  }

  wsFailed() {
    this.wsFailures++;
    if (this.wsFailures >= WS_FAILURES_BEFORE_SSE && typeof EventSource !== "undefined") {
      this.transport = "sse";
      console.info(`Tessera: WebSocket blocked after ${this.wsFailures} attempts; following the job over Server-Sent Events`);
      this.reconnects++;
      this.connect();
      return;
    }
    this.retry();
  }

  sseUrl() {
    return `/v1/jobs/${encodeURIComponent(this.jobId)}/events?after=${this.lastSeq}`;
  }

  connectSse() {
    this.h.onConnection?.(this.attempt ? "reconnecting" : "connecting", { attempt: this.attempt, transport: "sse" });
    const es = new EventSource(this.sseUrl());
    this.es = es;
    es.onopen = () => { this.attempt = 0; this.h.onConnection?.("live", { transport: "sse" }); };
    for (const kind of SSE_KINDS) {
      es.addEventListener(kind, (m) => {
        if (es !== this.es) return;
        let ev;
        try { ev = parseSse(kind, m.data); } catch (e) { console.warn(e); return; }
        this.deliver(ev.head, ev.sections);
        if (this.finished) { this.closeSse(); this.h.onConnection?.("closed", {}); }
      });
    }
    // "error" is both the server's event (a MessageEvent with data) and EventSource's own connection error
    es.addEventListener("error", (m) => {
      if (es !== this.es || !(m instanceof MessageEvent) || typeof m.data !== "string") return;
      let ev;
      try { ev = parseSse("error", m.data); } catch (e) { console.warn(e); return; }
      this.deliver(ev.head, ev.sections);
    });
    es.onerror = (m) => {
      if (es !== this.es || m instanceof MessageEvent) return;
      // EventSource reconnects by itself with Last-Event-ID; reopen ourselves only once it gave up,
      // or when the job is unknown (a 404 closes it: ask the page whether the job still exists).
      if (es.readyState === EventSource.CLOSED) {
        this.closeSse();
        if (this.finished || this.stopped) return;
        this.h.onSseClosed?.();
        this.retry();
      } else this.h.onConnection?.("reconnecting", { attempt: this.attempt + 1, transport: "sse" });
    };
  }

  closeSse() {
    if (this.es) { const es = this.es; this.es = null; es.close(); }
  }

  retry() {
    this.attempt++;
    this.reconnects++;
    const delay = Math.min(500 * 2 ** Math.min(this.attempt - 1, 4), 5000);
    this.h.onConnection?.("reconnecting", { attempt: this.attempt, delay });
    this.timer = setTimeout(() => this.connect(), delay);
  }

  /** Drop the connection as a network failure would (the stream reconnects and resumes). */
  drop() {
    if (this.ws) this.ws.close(4000, "dropped");
    if (this.es) { this.closeSse(); this.retry(); }
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) { const ws = this.ws; this.ws = null; ws.close(1000); }
    this.closeSse();
  }
}
