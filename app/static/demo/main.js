// The live page: replays a scene's recording, POSTs each step's tracks to /predict, draws the
// answer. window.demoState mirrors what is on screen (read by the browser tests).
//
// URL parameters (all optional): scene, model, step (start step), play=0 (start paused),
// speed, crowd (agents to send), gt=1 (ground truth), ellipse (0.5 | 0.9 | sigma | off),
// timeout_s (per request, default 15).

import { loadImage, requestJSON, retryDelayMs } from "./api.js";
import { TimingChart } from "./chart.js";
import { SceneView } from "./draw.js";
import { Replay, crowdAgents, predictBody } from "./replay.js";

const params = new URLSearchParams(location.search);
const TIMEOUT_MS = Math.max(0.5, Number(params.get("timeout_s")) || 15) * 1000;
const STEP_MS = 400; // the recordings' 2.5 Hz
const PREDICT_URL = "predict";
const $ = (id) => document.getElementById(id);

const state = {
  ready: false, scene: null, model: null, playing: params.get("play") !== "0",
  step: 0, steps: 0, speed: Number(params.get("speed")) || 1,
  crowd: Math.min(1024, Math.max(0, Number(params.get("crowd")) || 0)),
  requests: 0, answered: 0, failures: 0, attempt: 0, retrying: false, error: null,
  inFlight: false, scaleBarM: 0, mapLoaded: false,
  timings: [], // the chart's samples: [{agents, total}]
  sent: null, // the last request: {step, scene, model, agents, ids}
  last: null, // the last answer drawn (see render)
  maxModes: {}, // model name -> max_modes (GET /v1/models)
};
window.demoState = state;

const view = new SceneView($("scene"));
const chart = new TimingChart($("chart"));
const scenes = {}; // scene_id -> GET /v1/scenes entry
let replay = null;
let shown = null; // {step, agents, answers}: what the canvas shows
let timer = null;
let busy = false;
let gen = 0; // bumped by every change that makes an in-flight answer stale
let advanceNext = false;

// -- messages ----------------------------------------------------------------------------

function setStatus(text, cls = "") {
  $("status").textContent = text;
  $("status").className = `status ${cls}`;
}

function showError(err, note) {
  state.error = err.message;
  $("error-title").textContent = err.title || "Error";
  $("error-text").textContent = note ? `${err.message} — ${note}` : err.message;
  $("error").hidden = false;
}

function clearError() {
  state.error = null;
  $("error").hidden = true;
}

// -- the request loop --------------------------------------------------------------------

function kick(ms = 0, advance = false) {
  advanceNext = advance;
  clearTimeout(timer);
  timer = setTimeout(tick, ms);
}

function invalidate() {
  gen++;
  kick(0);
}

function agentsAt(step) {
  const agents = crowdAgents(replay, step, state.crowd);
  for (const a of agents) if (a.copy === 0) a.future = replay.future(a.ti, step);
  return agents;
}

async function tick() {
  timer = null;
  if (busy || !replay) return; // a running tick re-kicks if its answer went stale
  if (advanceNext && state.playing) state.step = (state.step + 1) % replay.length;
  advanceNext = false;
  busy = state.inFlight = true;
  const myGen = gen;
  const step = state.step;
  const t0 = performance.now();
  const agents = agentsAt(step);
  const body = predictBody(replay.sceneId, state.model, agents, modesAsked());
  state.sent = { step, scene: replay.sceneId, model: state.model, agents: agents.length,
    ids: agents.map((a) => a.id) };
  state.requests++;
  let answer = null;
  let error = null;
  try {
    answer = await requestJSON(PREDICT_URL, { method: "POST", body, timeoutMs: TIMEOUT_MS });
  } catch (e) {
    error = e;
  }
  busy = state.inFlight = false;
  if (myGen !== gen) { kick(0); return; }
  if (error) { onFailure(error); return; }
  const recovered = state.retrying;
  state.attempt = 0;
  state.retrying = false;
  state.answered++;
  clearError();
  try {
    render(step, agents, answer, roundTripMs(PREDICT_URL));
  } catch (e) { // an answer this page cannot read: say so rather than stop silently
    state.playing = false;
    updatePlay();
    showError({ title: "Unexpected answer", message: `POST predict: ${e.message}` });
    return;
  }
  if (recovered) refreshModels();
  if (state.playing) kick(Math.max(0, STEP_MS / state.speed - (performance.now() - t0)), true);
}

function onFailure(error) {
  state.failures++;
  if (error.retryable) {
    // the service is restarting, overloaded or gone: try the same step again, later
    const delay = retryDelayMs(state.attempt, error.retryAfterS);
    state.attempt++;
    state.retrying = true;
    showError(error, `retrying in ${(delay / 1000).toFixed(1)} s (attempt ${state.attempt})`);
    setStatus("waiting for the service…", "retrying");
    kick(delay);
    return;
  }
  // the service refused this request: the same request would fail again
  state.retrying = false;
  state.attempt = 0;
  state.playing = false;
  updatePlay();
  showError(error, "playback paused; change a setting or press play to try again");
  setStatus("paused after an error");
}

// -- drawing -----------------------------------------------------------------------------

function drawOpts() {
  return { showGT: $("show-gt").checked, ellipse: $("ellipse").value };
}

// K modes to ask for: the select's value when the chosen model has modes (max_modes), else 0.
function modesAsked() {
  const k = Number($("modes").value) || 0;
  const max = state.maxModes ? state.maxModes[state.model] || 0 : 0;
  return Math.min(k, max);
}

function redraw() {
  if (!shown) return null;
  const counts = view.render(shown.agents, shown.answers, drawOpts());
  state.scaleBarM = view.scaleBarM;
  if (state.last && shown.answers) {
    Object.assign(state.last, counts);
    state.last.fallbackAgents = view.points.filter((p) => p.answer && p.answer.source === "fallback")
      .map((p) => ({ id: p.agent.id, reason: p.answer.reason, x: p.px, y: p.py }));
  }
  return counts;
}

// The round trip of the last POST predict as the browser's network stack timed it (Resource
// Timing: request sent -> last byte of the answer received), so it is measured at the wire as
// the server's timing_ms.total is (arrival -> answer built) and is always the larger of the
// two; null when the browser has no entry. Old entries are dropped now and then.
function roundTripMs(url) {
  const abs = new URL(url, document.baseURI).href;
  const entries = performance.getEntriesByName(abs, "resource");
  const e = entries[entries.length - 1];
  if (performance.getEntriesByType("resource").length > 200) performance.clearResourceTimings();
  if (!e || !(e.requestStart > 0) || !(e.responseEnd >= e.requestStart)) return null;
  return e.responseEnd - e.requestStart;
}

function render(step, agents, answer, clientMs) {
  const answers = answer.scenes[0].agents;
  shown = { step, agents, answers };
  const recorded = agents.filter((a) => a.copy === 0);
  state.last = {
    step, frame: replay.frames[step], scene: replay.sceneId, model: answer.model.name,
    sent: agents.length, answered: answers.length,
    ids: answers.map((a) => a.id), recordedIds: recorded.map((a) => a.id),
    withCovariance: answers.filter((a) => a.covariance).length,
    timing: answer.timing_ms, clientMs,
  };
  redraw();
  $("cov-info").textContent = state.last.withCovariance
    ? `ellipses from the answer's covariance (${state.last.withCovariance} agents)`
    : `${answer.model.name} answers no covariance: no ellipses`;
  chart.add(answer.agent_count, answer.timing_ms, clientMs);
  state.timings = chart.samples.map((c) => ({ agents: c.agents, total: c.timing.total }));
  const t = answer.timing_ms;
  $("timing-info").textContent = `${answer.agent_count} agents: total ${t.total.toFixed(1)} ms ` +
    `(queue ${t.queue.toFixed(1)}, rasterise ${t.rasterise.toFixed(1)}, forward ` +
    `${t.forward.toFixed(1)}, decode ${t.decode.toFixed(1)})` +
    (clientMs == null ? "" : `; round trip ${clientMs.toFixed(1)} ms (request sent → answer received)`);
  const off = state.last.offMap;
  $("cov-info").textContent += off ? ` · ${off} predicted points beyond the map, not drawn` : "";
  const fb = state.last.fallbacks;
  setStatus(`live · ${answer.model.name} ${answer.model.version} · ${answers.length} agents` +
    (fb ? ` · ${fb} fallback${fb > 1 ? "s" : ""}` : ""), "live");
  updateInfo();
}

function showObserved() {
  // the scene before its first answer: the tracks without predictions
  shown = { step: state.step, agents: agentsAt(state.step), answers: null };
  redraw();
  updateInfo();
}

function updateInfo() {
  if (!replay) return;
  const s = state.step;
  $("seek").value = String(s);
  $("frame-info").textContent = `step ${s + 1} / ${replay.length} · frame ${replay.frames[s]} ` +
    `of ${replay.recording} · t = ${(s * replay.stepS).toFixed(1)} s`;
  const rec = replay.byStep[s].length;
  const n = Math.max(rec, state.crowd);
  $("crowd-info").textContent = state.crowd <= rec ? `recording only: ${rec} agents`
    : `${n} agents sent: ${rec} recorded + ${n - rec} shifted copies`;
}

function updatePlay() {
  $("play").textContent = state.playing ? "pause" : "play";
}

// -- hover -------------------------------------------------------------------------------

function onHover(ev) {
  const tip = $("tooltip");
  const c = $("scene");
  const r = c.getBoundingClientRect();
  const hit = view.pick(ev.clientX - r.left - c.clientLeft, ev.clientY - r.top - c.clientTop);
  if (!hit) { tip.hidden = true; return; }
  const a = hit.agent;
  const ans = hit.answer;
  const who = a.copy ? `agent ${a.id} (copy of ${replay.tracks[a.ti].id})` : `agent ${a.id}`;
  let what = "waiting for its prediction";
  if (ans && ans.source === "fallback") what = `fallback: ${ans.reason}`;
  else if (ans) {
    const c = ans.confidence[ans.confidence.length - 1];
    what = `model prediction · confidence at 4.8 s ${c.toFixed(2)}` +
      (ans.covariance ? "" : " · no covariance from this model");
  }
  tip.textContent = `${who} · ${a.positions.length} observed · ${what}`;
  tip.style.left = `${hit.px + c.clientLeft + 14}px`;
  tip.style.top = `${hit.py + c.clientTop + 10}px`;
  tip.hidden = false;
}

// -- scenes and models -------------------------------------------------------------------

function fillModels(list) {
  const sel = $("model-select");
  const want = state.model || params.get("model") || list.default;
  sel.replaceChildren(...list.models.map((m) => {
    const o = document.createElement("option");
    o.value = m.name;
    o.textContent = `${m.name} ${m.version}${m.default ? " (default)" : ""}`;
    return o;
  }));
  if (want && !list.models.some((m) => m.name === want)) {
    const o = document.createElement("option");
    o.value = want;
    o.textContent = `${want} (not served)`;
    sel.append(o);
  }
  sel.value = want;
  state.model = sel.value || null;
  state.maxModes = Object.fromEntries(list.models.map((m) => [m.name, m.max_modes || 0]));
}

async function refreshModels() {
  try { fillModels(await requestJSON("v1/models", { timeoutMs: TIMEOUT_MS })); } catch { /* next time */ }
}

function fillScenes(list) {
  const sel = $("scene-select");
  for (const s of list.scenes) scenes[s.scene_id] = s;
  sel.replaceChildren(...list.scenes.map((s) => {
    const o = document.createElement("option");
    o.value = s.scene_id;
    o.textContent = s.scene_id;
    return o;
  }));
}

async function loadScene(id, attempt = 0) {
  gen++;
  clearTimeout(timer);
  const myGen = gen;
  state.ready = false;
  replay = null;
  shown = null;
  $("scene-select").value = id;
  setStatus(`loading ${id}…`);
  let rep;
  let img;
  try {
    [rep, img] = await Promise.all([
      requestJSON(`demo/scenes/${encodeURIComponent(id)}/replay.json`, { timeoutMs: TIMEOUT_MS }),
      loadImage(`v1/scenes/${encodeURIComponent(id)}/map.png`, TIMEOUT_MS)]);
  } catch (e) {
    if (myGen !== gen) return;
    if (!e.retryable) { showError(e); setStatus(`scene ${id} unavailable`); return; }
    const delay = retryDelayMs(attempt, e.retryAfterS);
    showError(e, `retrying in ${(delay / 1000).toFixed(1)} s`);
    setTimeout(() => { if (myGen === gen) loadScene(id, attempt + 1); }, delay);
    return;
  }
  if (myGen !== gen) return;
  clearError();
  replay = new Replay(rep);
  view.setScene(scenes[id].window, img);
  state.mapLoaded = img.naturalWidth > 0;
  state.scene = id;
  state.steps = replay.length;
  state.step = Math.min(Math.max(0, Number(params.get("step")) || 0), replay.length - 1);
  params.delete("step"); // only for the first scene
  $("seek").max = String(replay.length - 1);
  chart.clear();
  state.timings = [];
  showObserved();
  state.ready = true;
  kick(0);
}

async function boot(attempt = 0) {
  let models;
  let list;
  try {
    [models, list] = await Promise.all([requestJSON("v1/models", { timeoutMs: TIMEOUT_MS }),
      requestJSON("v1/scenes", { timeoutMs: TIMEOUT_MS })]);
  } catch (e) {
    const delay = retryDelayMs(attempt, e.retryAfterS);
    showError(e, `retrying in ${(delay / 1000).toFixed(1)} s`);
    setStatus("waiting for the service…", "retrying");
    setTimeout(() => boot(attempt + 1), delay);
    return;
  }
  clearError();
  fillModels(models);
  fillScenes(list);
  if (!list.scenes.length) { setStatus("the service has no scene bundles"); return; }
  const ids = list.scenes.map((s) => s.scene_id);
  const want = params.get("scene");
  await loadScene(ids.includes(want) ? want : ids.includes("eth") ? "eth" : ids[0]);
}

// -- controls ----------------------------------------------------------------------------

function wire() {
  $("scene-select").addEventListener("change", (e) => loadScene(e.target.value));
  $("model-select").addEventListener("change", (e) => { state.model = e.target.value; invalidate(); });
  $("play").addEventListener("click", () => {
    state.playing = !state.playing;
    updatePlay();
    if (state.playing) kick(0);
    else if (!state.retrying) clearTimeout(timer);
  });
  $("step").addEventListener("click", () => {
    if (!replay) return;
    state.playing = false;
    updatePlay();
    state.step = (state.step + 1) % replay.length;
    updateInfo();
    invalidate();
  });
  $("seek").addEventListener("input", (e) => {
    if (!replay) return;
    state.step = Number(e.target.value);
    updateInfo();
    invalidate();
  });
  $("speed").addEventListener("change", (e) => { state.speed = Number(e.target.value) || 1; });
  $("crowd").addEventListener("input", (e) => {
    state.crowd = Number(e.target.value);
    updateInfo();
    invalidate();
  });
  $("show-gt").addEventListener("change", redraw);
  $("ellipse").addEventListener("change", redraw);
  $("modes").addEventListener("change", invalidate);
  $("error-close").addEventListener("click", () => { $("error").hidden = true; });
  $("scene").addEventListener("mousemove", onHover);
  $("scene").addEventListener("mouseleave", () => { $("tooltip").hidden = true; });
}

function applyParams() {
  $("crowd").value = String(state.crowd);
  if (params.get("gt") === "1") $("show-gt").checked = true;
  if (params.get("ellipse")) $("ellipse").value = params.get("ellipse");
  if (params.get("modes")) $("modes").value = params.get("modes");
  const sp = $("speed");
  if ([...sp.options].some((o) => Number(o.value) === state.speed)) sp.value = String(state.speed);
  updatePlay();
}

wire();
applyParams();
boot();
