// A small live chart of POST /predict's timing_ms per stage, with the agents sent beneath.

export const STAGES = [
  ["total", "#ffffff"], ["forward", "#ff4fb3"], ["rasterise", "#4fc3ff"],
  ["decode", "#7ee081"], ["queue", "#ff9f1a"],
];
const MAX_SAMPLES = 90;

function niceCeil(v) {
  if (!(v > 0)) return 1;
  const e = 10 ** Math.floor(Math.log10(v));
  return [1, 2, 5, 10].map((f) => f * e).find((c) => c >= v);
}

export class TimingChart {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.samples = []; // [{agents, timing, client}]
  }

  add(agents, timing, clientMs) {
    this.samples.push({ agents, timing, client: clientMs });
    if (this.samples.length > MAX_SAMPLES) this.samples.shift();
    this.draw();
  }

  clear() { this.samples = []; this.draw(); }

  draw() {
    const c = this.canvas;
    const dpr = window.devicePixelRatio || 1;
    const W = c.clientWidth;
    const H = c.clientHeight;
    if (c.width !== Math.round(W * dpr)) { c.width = Math.round(W * dpr); c.height = Math.round(H * dpr); }
    const ctx = this.ctx;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, W, H);
    const L = 34;
    const R = W - 8;
    const top = 8;
    const bottom = H - 48; // timings above, agent count in a strip below
    const stripTop = H - 36;
    const stripBottom = H - 18;
    const xs = (i) => L + (R - L) * (i / Math.max(MAX_SAMPLES - 1, 1));
    const ymax = niceCeil(Math.max(1, ...this.samples.map((s) => s.timing.total)));
    const ys = (v) => bottom - (bottom - top) * Math.min(v / ymax, 1);
    ctx.font = "10px system-ui, sans-serif";
    ctx.strokeStyle = "#2e3440";
    ctx.fillStyle = "#9aa3ad";
    ctx.lineWidth = 1;
    for (const f of [0, 0.5, 1]) {
      const y = ys(ymax * f);
      ctx.beginPath(); ctx.moveTo(L, y); ctx.lineTo(R, y); ctx.stroke();
      ctx.fillText(`${ymax * f}`, 2, y + 3);
    }
    ctx.fillText("ms", 2, top + 14);
    for (const [stage, color] of STAGES) {
      ctx.beginPath();
      this.samples.forEach((s, i) => {
        const y = ys(s.timing[stage] || 0);
        if (i === 0) ctx.moveTo(xs(i), y); else ctx.lineTo(xs(i), y);
      });
      ctx.strokeStyle = color;
      ctx.lineWidth = stage === "total" ? 2 : 1.5;
      ctx.stroke();
      const n = this.samples.length;
      if (n) { // the latest value, as a dot (a single sample has no line)
        ctx.fillStyle = color;
        ctx.beginPath();
        ctx.arc(xs(n - 1), ys(this.samples[n - 1].timing[stage] || 0), 2.5, 0, 2 * Math.PI);
        ctx.fill();
      }
    }
    const amax = Math.max(1, ...this.samples.map((s) => s.agents));
    ctx.fillStyle = "rgba(154,163,173,0.55)";
    this.samples.forEach((s, i) => {
      const h = (stripBottom - stripTop) * (s.agents / amax);
      ctx.fillRect(xs(i) - 1.5, stripBottom - h, 3, h);
    });
    ctx.fillStyle = "#9aa3ad";
    ctx.fillText(`agents (max ${amax})`, L, stripTop - 2);
    let x = L;
    for (const [stage, color] of STAGES) {
      ctx.fillStyle = color;
      ctx.fillRect(x, H - 9, 10, 3);
      ctx.fillStyle = "#c8ced6";
      ctx.fillText(stage, x + 13, H - 5);
      x += ctx.measureText(stage).width + 24;
    }
  }
}
