// Follows a job's event log over the WebSocket stream (service/STREAMS.md), resuming after a
// dropped connection from the last sequence number seen, so no event is missed or repeated.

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

export class JobStream {
  /**
   * handlers: onEvent(head, sections), onConnection(state: "connecting"|"live"|"reconnecting"|"closed", info),
   * onGone(message) for an unknown job.
   */
  constructor(jobId, handlers) {
    this.jobId = jobId;
    this.h = handlers;
    this.lastSeq = 0;
    this.finished = false;
    this.stopped = false;
    this.attempt = 0;
    this.ws = null;
    this.timer = null;
    this.reconnects = 0;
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

  connect() {
    clearTimeout(this.timer);
    if (this.stopped || this.finished) return;
    this.h.onConnection?.(this.attempt ? "reconnecting" : "connecting", { attempt: this.attempt });
    let ws;
    try { ws = new WebSocket(this.url()); } catch (e) { this.retry(); return; }
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    ws.onopen = () => { this.attempt = 0; this.h.onConnection?.("live", {}); };
    ws.onmessage = (m) => {
      if (ws !== this.ws || !(m.data instanceof ArrayBuffer)) return;
      let frame;
      try { frame = parseFrame(m.data); } catch (e) { console.warn(e); return; }
      const { head } = frame;
      if (head.seq !== null && head.seq !== undefined) {
        if (head.seq <= this.lastSeq) return; // already seen (at-least-once across reconnects)
        this.lastSeq = head.seq;
      }
      if (head.kind === "final") this.finished = true;
      this.h.onEvent(head, frame.sections);
    };
    ws.onclose = (ev) => {
      if (ws !== this.ws) return;
      this.ws = null;
      if (ev.code === 4404) { this.finished = true; this.h.onGone?.(ev.reason || "no such job"); return; }
      if (this.finished || this.stopped) { this.h.onConnection?.("closed", {}); return; }
      this.retry();
    };
    ws.onerror = () => { /* onclose follows and reconnects */ };
  }

  retry() {
    this.attempt++;
    this.reconnects++;
    const delay = Math.min(500 * 2 ** Math.min(this.attempt - 1, 4), 5000);
    this.h.onConnection?.("reconnecting", { attempt: this.attempt, delay });
    this.timer = setTimeout(() => this.connect(), delay);
  }

  /** Drop the socket as a network failure would (the stream reconnects and resumes). */
  drop() {
    if (this.ws) this.ws.close(4000, "dropped");
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) { const ws = this.ws; this.ws = null; ws.close(1000); }
  }
}
