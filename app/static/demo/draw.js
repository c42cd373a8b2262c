// The scene canvas: the map in world metres (+x right, +y up), a scale bar, and per agent its
// observed track, predicted track, uncertainty ellipses and (optionally) ground truth.

const COLORS = {
  obs: "#ffffff", obsCopy: "rgba(255,255,255,0.35)", pred: "#ff4fb3",
  predCopy: "rgba(255,79,179,0.45)", fb: "#ff9f1a", gt: "#ffe14d", outline: "rgba(0,0,0,0.7)",
  ellFill: "rgba(255,79,179,0.13)", ellLine: "rgba(255,79,179,0.55)", mode: "#4fd8ff",
};
export const ELLIPSE_STEPS = [3, 7, 11]; // 1.6, 3.2 and 4.8 s ahead (0-based step index)
const MAP_ALPHA = 0.62;

// Squared Mahalanobis radius of the p ellipse: -2 ln(1 - p); "sigma" = 1 (the 1-sigma ellipse).
export function ellipseScale(mode) {
  if (mode === "sigma") return 1;
  const p = Number(mode);
  return p > 0 && p < 1 ? -2 * Math.log(1 - p) : 0;
}

// [sxx, sxy, syy] -> {rx, ry, angle}: semi-axes (m) of the ellipse e^T S^-1 e <= k and the
// angle of the first axis from +x (radians, counter-clockwise in world axes).
export function ellipseAxes([sxx, sxy, syy], k) {
  const m = (sxx + syy) / 2;
  const d = Math.sqrt(((sxx - syy) / 2) ** 2 + sxy ** 2);
  const l1 = Math.max(m + d, 0);
  const l2 = Math.max(m - d, 0);
  return { rx: Math.sqrt(k * l1), ry: Math.sqrt(k * l2), angle: 0.5 * Math.atan2(2 * sxy, sxx - syy) };
}

function niceLength(m) {
  // the largest of 1, 2, 5 x 10^k metres not above m
  const e = 10 ** Math.floor(Math.log10(m));
  return [5, 2, 1].map((f) => f * e).find((v) => v <= m) || e;
}

export class SceneView {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.window = null;
    this.map = null;
    this.points = []; // [{px, py, agent, answer}] of the last render, for hover
    this.scaleBarM = 0;
  }

  setScene(window, mapImage) {
    this.window = window;
    this.map = mapImage;
  }

  get extentM() { return this.window.spec.size * this.window.spec.resolution; }

  // world metres -> canvas pixels (CSS px)
  toPx([x, y]) {
    const s = this.canvas.clientWidth / this.extentM;
    return [(x - this.window.x0) * s, this.canvas.clientHeight - (y - this.window.y0) * s];
  }

  _prepare() {
    const c = this.canvas;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.round(c.clientWidth * dpr);
    const h = Math.round(c.clientHeight * dpr);
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
    this.ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    this.ctx.clearRect(0, 0, c.clientWidth, c.clientHeight);
  }

  _path(points, color, width, dash = []) {
    if (points.length < 2) return;
    const ctx = this.ctx;
    ctx.beginPath();
    points.forEach((p, i) => {
      const [u, v] = this.toPx(p);
      if (i === 0) ctx.moveTo(u, v); else ctx.lineTo(u, v);
    });
    ctx.setLineDash(dash);
    ctx.strokeStyle = color;
    ctx.lineWidth = width;
    ctx.stroke();
    ctx.setLineDash([]);
  }

  _ellipse(center, cov, k) {
    const { rx, ry, angle } = ellipseAxes(cov, k);
    const s = this.canvas.clientWidth / this.extentM;
    const [u, v] = this.toPx(center);
    const ctx = this.ctx;
    ctx.beginPath();
    ctx.ellipse(u, v, Math.max(rx * s, 0.5), Math.max(ry * s, 0.5), -angle, 0, 2 * Math.PI);
    ctx.fill();
    ctx.stroke();
  }

  _scaleBar() {
    const ctx = this.ctx;
    const s = this.canvas.clientWidth / this.extentM;
    const m = niceLength(this.extentM / 5);
    const x = 16;
    const y = this.canvas.clientHeight - 18;
    ctx.fillStyle = "rgba(0,0,0,0.6)";
    ctx.fillRect(x - 8, y - 22, m * s + 16, 32);
    ctx.fillStyle = "#fff";
    ctx.fillRect(x, y, m * s, 4);
    ctx.fillRect(x, y - 5, 2, 9);
    ctx.fillRect(x + m * s - 2, y - 5, 2, 9);
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillText(`${m} m`, x + m * s / 2 - 10, y - 7);
    this.scaleBarM = m;
  }

  _axes() {
    const ctx = this.ctx;
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = "rgba(255,255,255,0.75)";
    const { x0, y0 } = this.window;
    ctx.fillText(`(${x0.toFixed(1)}, ${y0.toFixed(1)}) m`, 6, this.canvas.clientHeight - 48);
    const x1 = x0 + this.extentM;
    const y1 = y0 + this.extentM;
    const label = `(${x1.toFixed(1)}, ${y1.toFixed(1)}) m`;
    ctx.fillText(label, this.canvas.clientWidth - ctx.measureText(label).width - 6, 14);
    ctx.fillText("+x →   +y ↑", 6, 14);
  }

  // agents: [{id, copy, positions, future?}]; answers: the response's agents, same order, or
  // null (not predicted yet). opts: {showGT, ellipse}. Returns what was drawn, counted.
  render(agents, answers, opts) {
    this._prepare();
    const ctx = this.ctx;
    const W = this.canvas.clientWidth;
    if (this.map) {
      ctx.globalAlpha = MAP_ALPHA;
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(this.map, 0, 0, W, this.canvas.clientHeight);
      ctx.globalAlpha = 1;
    }
    const counts = { observed: 0, predicted: 0, ellipses: 0, gt: 0, fallbacks: 0, offMap: 0,
      modes: 0, modeOpacity: [] };
    const k = ellipseScale(opts.ellipse);
    // everything of the scene is drawn inside the map's square only (the window: canvas pixels
    // 0..W from the bottom); what lies beyond it is counted in offMap, not drawn over the edge
    const H = this.canvas.clientHeight;
    ctx.save();
    ctx.beginPath();
    ctx.rect(0, H - W, W, W);
    ctx.clip();
    if (answers) counts.offMap = this._offMap(answers);
    const order = agents.map((a, i) => i).sort((i, j) => agents[j].copy - agents[i].copy);
    ctx.lineCap = "round";
    ctx.lineJoin = "round";
    // ellipses first (under the tracks), copies under the recorded walkers
    if (answers && k > 0) {
      ctx.fillStyle = COLORS.ellFill;
      ctx.strokeStyle = COLORS.ellLine;
      ctx.lineWidth = 1;
      for (const i of order) {
        const ans = answers[i];
        if (!ans || !ans.covariance) continue;
        for (const s of ELLIPSE_STEPS) {
          if (ans.covariance[s]) { this._ellipse(ans.positions[s], ans.covariance[s], k); counts.ellipses++; }
        }
      }
    }
    // modes (when asked): each mode's path, its opacity its probability, under the tracks
    if (answers) {
      for (const i of order) {
        const ans = answers[i];
        if (!ans || !ans.modes) continue;
        const now = agents[i].positions[agents[i].positions.length - 1];
        for (const m of ans.modes) {
          ctx.globalAlpha = Math.max(0.08, Math.min(1, m.probability));
          this._path([now, ...m.positions], COLORS.mode, 1.5);
          counts.modes++;
          if (counts.modeOpacity.length < 24) counts.modeOpacity.push(ctx.globalAlpha);
        }
      }
      ctx.globalAlpha = 1;
    }
    this.points = [];
    for (const i of order) {
      const a = agents[i];
      const ans = answers ? answers[i] : null;
      const copy = a.copy > 0;
      if (!copy) this._path(a.positions, COLORS.outline, 4.5);
      this._path(a.positions, copy ? COLORS.obsCopy : COLORS.obs, copy ? 1.5 : 2.5);
      counts.observed++;
      if (opts.showGT && a.future && a.future.length) {
        this._path([a.positions[a.positions.length - 1], ...a.future], COLORS.gt, 2, [2, 4]);
        counts.gt++;
      }
      if (ans && ans.positions && ans.positions.length) {
        const fb = ans.source === "fallback";
        const now = a.positions[a.positions.length - 1];
        const col = fb ? COLORS.fb : copy ? COLORS.predCopy : COLORS.pred;
        this._path([now, ...ans.positions], col, copy ? 1.5 : 2.5, fb ? [6, 4] : []);
        counts.predicted++;
        if (fb) counts.fallbacks++;
      }
      const [u, v] = this.toPx(a.positions[a.positions.length - 1]);
      ctx.beginPath();
      ctx.arc(u, v, copy ? 2 : 3.5, 0, 2 * Math.PI);
      ctx.fillStyle = ans && ans.source === "fallback" ? COLORS.fb : copy ? COLORS.obsCopy : COLORS.obs;
      ctx.fill();
      if (!copy) { ctx.strokeStyle = COLORS.outline; ctx.lineWidth = 1; ctx.stroke(); }
      this.points.push({ px: u, py: v, agent: a, answer: ans });
    }
    ctx.restore();
    this._axes();
    this._scaleBar();
    return counts;
  }

  // Predicted points (of every answer, all steps) outside the map's window.
  _offMap(answers) {
    const { x0, y0 } = this.window;
    const e = this.extentM;
    let n = 0;
    for (const ans of answers) {
      for (const [x, y] of (ans && ans.positions) || []) {
        if (!(x >= x0 && x <= x0 + e && y >= y0 && y <= y0 + e)) n++;
      }
    }
    return n;
  }

  // The drawn agent nearest to canvas point (u, v) within `radius` px (recorded walkers first).
  pick(u, v, radius = 10) {
    let best = null;
    let bestD = radius * radius;
    for (const p of this.points) {
      const d = (p.px - u) ** 2 + (p.py - v) ** 2 - (p.agent.copy === 0 ? 30 : 0);
      if (d <= bestD) { best = p; bestD = d; }
    }
    return best;
  }
}
