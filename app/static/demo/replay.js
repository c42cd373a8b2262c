// A scene's replay (GET /demo/scenes/{id}/replay.json, made by tools/build_replay.py) and the
// agents of one request: the recording's walkers at a step, plus shifted copies for a crowd.

export const OBS_STEPS = 8;
export const PRED_STEPS = 12;
// Copy r of the crowd replays the recording r * COPY_SHIFT steps later (co-prime with the
// usual 300 steps, so the copies' time shifts differ), a little displaced so that standing
// walkers do not land on one another.
const COPY_SHIFT = 37;
const JITTER_M = 0.25;

export class Replay {
  constructor(json) {
    this.sceneId = json.scene_id;
    this.recording = json.recording;
    this.frames = json.frames;
    this.stepS = json.step_s || 0.4;
    this.tracks = json.tracks.map((t) => ({ id: String(t.id), start: t.start, xy: t.xy }));
    this.byStep = Array.from({ length: this.frames.length }, () => []);
    this.tracks.forEach((t, ti) => {
      t.xy.forEach((p, k) => { if (p) this.byStep[t.start + k].push(ti); });
    });
  }

  get length() { return this.frames.length; }

  at(ti, step) {
    const t = this.tracks[ti];
    const k = step - t.start;
    return k >= 0 && k < t.xy.length ? t.xy[k] : null;
  }

  // The agent's positions up to `step`, oldest first: the unbroken run ending there, at most
  // `n` (the model observes 8 steps).
  history(ti, step, n = OBS_STEPS) {
    const out = [];
    for (let s = step; s >= 0 && out.length < n; s--) {
      const p = this.at(ti, s);
      if (!p) break;
      out.push(p);
    }
    return out.reverse();
  }

  // Where the agent really went after `step` (up to `n` steps, while it is listed).
  future(ti, step, n = PRED_STEPS) {
    const out = [];
    for (let s = step + 1; s < this.length && out.length < n; s++) {
      const p = this.at(ti, s);
      if (!p) break;
      out.push(p);
    }
    return out;
  }

  // The recording's walkers at `step`: [{id, ti, positions}].
  recorded(step) {
    return this.byStep[step].map((ti) => ({
      id: this.tracks[ti].id, ti, copy: 0, positions: this.history(ti, step),
    }));
  }
}

function gcd(a, b) { return b ? gcd(b, a % b) : a; }

function offset(r) {
  // golden-angle spiral: distinct, deterministic, small; a farther ring per full cycle
  const a = r * 2.39996323;
  return [Math.cos(a) * JITTER_M, Math.sin(a) * JITTER_M];
}

// The agents of one request at `step`: the recorded ones, then copies until `target` agents
// (exactly, if target > recorded). Copies' ids are "<id>+<r>", stable from step to step.
export function crowdAgents(replay, step, target) {
  const agents = replay.recorded(step);
  const n = replay.length;
  const period = n / gcd(COPY_SHIFT, n); // copies r and r + period replay the same steps
  for (let r = 1; agents.length < target && r < n * 8; r++) {
    const s = (step + r * COPY_SHIFT) % n;
    const ring = 1 + Math.floor(r / period);
    const [dx, dy] = offset(r).map((v) => v * ring);
    for (const ti of replay.byStep[s]) {
      if (agents.length >= target) break;
      const positions = replay.history(ti, s).map(([x, y]) => [
        Math.round((x + dx) * 100) / 100, Math.round((y + dy) * 100) / 100]);
      agents.push({ id: `${replay.tracks[ti].id}+${r}`, ti, copy: r, step: s, positions });
    }
  }
  return agents;
}

// The body of POST /predict for these agents.
export function predictBody(sceneId, model, agents, modes = 0) {
  const body = {
    scenes: [{ scene_id: sceneId, agents: agents.map((a) => ({ id: a.id, positions: a.positions })) }],
  };
  if (model) body.model = model;
  if (modes > 0) body.modes = modes; // K weighted modes per agent (models with max_modes)
  return body;
}
