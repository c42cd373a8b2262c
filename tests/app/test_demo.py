"""GET /demo in a real headless Chromium (the OS package) against a real uvicorn process.

The service runs the synthetic models of app_testlib (``ssp-all``: a read-out model with
covariances; ``ssp-field``: a field model without) on the real scene bundles and their replay
recordings. uvicorn serves a listening socket this test holds (``--fd``): the port is known
without a find-then-bind race, and a restarted server answers on the same address.

Chromium: ``/usr/bin/chromium`` (``SSP_CHROMIUM`` to override); ``make test`` installs it
(``make browser-deps``). Without it these tests fail, they are not skipped.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from app_testlib import REPO, SyntheticSSP, write_model, write_readout_model
from playwright.sync_api import Browser, Page, Playwright, sync_playwright

CHROMIUM = os.environ.get("SSP_CHROMIUM", "/usr/bin/chromium")
# Headless, as root, on a machine without outside network: no sandbox, no GPU, and none of
# Chromium's own background connections.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]
SCENES = ("eth", "hotel", "students", "zara")
WAIT_MS = 20_000


def replay(scene_id: str) -> dict:
    return json.loads((REPO / "model_store" / "scenes" / scene_id / "replay.json").read_text())


def present(rep: dict, step: int) -> dict[str, int]:
    """Agent id -> positions observed up to ``step`` (the unbroken run, at most 8)."""
    out = {}
    for t in rep["tracks"]:
        n = 0
        for s in range(step, max(step - 8, -1), -1):
            k = s - t["start"]
            if not (0 <= k < len(t["xy"])) or t["xy"][k] is None:
                break
            n += 1
        if n:
            out[t["id"]] = n
    return out


class DemoServer:
    """``uvicorn app.main:app --fd N`` on a socket bound once; start/stop at will."""

    def __init__(self, store: Path) -> None:
        self.store = store
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(256)
        self.sock.set_inheritable(True)
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        self.proc: subprocess.Popen | None = None

    def start(self, **settings: str) -> None:
        env = {**os.environ, "SSP_MODEL_STORE": str(self.store), "SSP_LOAD_MODELS": "*",
               "SSP_BACKGROUND_LOAD": "false", "SSP_WARMUP_PASSES": "1",
               "SSP_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1", "SSP_LOG_LEVEL": "warning",
               **{f"SSP_{k.upper()}": v for k, v in settings.items()}}
        fd = self.sock.fileno()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "app.main:app", "--fd", str(fd),
             "--log-level", "warning", "--no-access-log"],
            cwd=REPO, env=env, pass_fds=(fd,), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                out = self.proc.stdout.read().decode() if self.proc.stdout else ""
                raise AssertionError(f"uvicorn exited ({self.proc.returncode}):\n{out}")
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise AssertionError("uvicorn not ready within 60 s")

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.proc = None


@pytest.fixture(scope="module")
def demo_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    store = tmp_path_factory.mktemp("demo_store")
    write_readout_model(store, "ssp-all")  # the default model: covariances
    write_model(store, "ssp-field", SyntheticSSP(0.25))  # covariance null
    for sid in SCENES:  # the real bundles, with the replays the page plays
        assert (REPO / "model_store" / "scenes" / sid / "replay.json").is_file(), sid
        shutil.copytree(REPO / "model_store" / "scenes" / sid, store / "scenes" / sid)
    return store


@pytest.fixture(scope="module")
def server(demo_store: Path) -> Iterator[DemoServer]:
    srv = DemoServer(demo_store)
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()
        srv.sock.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    if not Path(CHROMIUM).is_file():
        pytest.fail(f"Chromium not found at {CHROMIUM}: `make browser-deps` installs it")
    pw: Playwright = sync_playwright().start()
    try:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, timeout=30_000)
        yield b
        b.close()
    finally:
        pw.stop()


@pytest.fixture
def page(browser: Browser) -> Iterator[Page]:
    # bypass_csp: the tests read the page's state with string predicates (eval), which the
    # page's Content-Security-Policy refuses; test_the_page_runs_under_its_own_csp runs without
    ctx = browser.new_context(viewport={"width": 1200, "height": 860}, bypass_csp=True)
    pg = ctx.new_page()
    pg.set_default_timeout(WAIT_MS)
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    yield pg
    ctx.close()
    assert not errors, f"JavaScript errors on the page: {errors}"


def state(pg: Page) -> dict:
    return pg.evaluate("window.demoState")


def settle(pg: Page) -> dict:
    """Pause playback and wait for the request in flight; the state of what is drawn."""
    if state(pg)["playing"]:
        pg.click("#play")
    pg.wait_for_function("!window.demoState.playing && !window.demoState.inFlight")
    return state(pg)


def test_the_page_runs_under_its_own_csp(server: DemoServer, browser: Browser) -> None:
    """The Content-Security-Policy of /demo enforced: the page loads its scripts, plays and
    predicts, and the browser reports no violation."""
    ctx = browser.new_context(viewport={"width": 1200, "height": 860})
    pg = ctx.new_page()
    problems: list[str] = []
    pg.on("pageerror", lambda e: problems.append(str(e)))
    pg.on("console", lambda m: problems.append(m.text)
          if m.type == "error" and "Content Security Policy" in m.text else None)
    try:
        with pg.expect_response(lambda r: r.url.endswith("/predict") and r.status == 200,
                                timeout=WAIT_MS):
            resp = pg.goto(f"{server.url}/demo?scene=eth&speed=4")
        assert "script-src 'self'" in resp.headers["content-security-policy"]
        pg.wait_for_timeout(500)
    finally:
        ctx.close()
    assert not problems, problems


def test_page_plays_a_scene_and_predicts_every_recorded_agent(server: DemoServer,
                                                              page: Page) -> None:
    page.goto(f"{server.url}/demo?scene=eth&speed=4")
    page.wait_for_function("window.demoState.answered >= 4")
    st = settle(page)
    assert st["error"] is None and st["mapLoaded"] and st["scene"] == "eth"
    last = st["last"]
    assert last["step"] >= 3  # it played: one step per answer from step 0
    assert page.locator("#play").inner_text() == "play"
    # every walker the recording has at this step was sent and came back predicted and drawn
    want = present(replay("eth"), last["step"])
    assert sorted(last["recordedIds"]) == sorted(want) and len(want) >= 1
    assert last["ids"] == st["sent"]["ids"] and sorted(last["ids"]) == sorted(want)
    assert last["predicted"] == last["observed"] == len(want)
    assert last["model"] == "ssp-all" and last["withCovariance"] == len(want)
    assert last["ellipses"] == 3 * len(want)  # at 1.6, 3.2 and 4.8 s
    assert st["scaleBarM"] == 5  # 25.6 m across: a 5 m bar
    assert len(st["timings"]) == st["answered"] and all(t["total"] > 0 for t in st["timings"])
    # the map is drawn under the tracks (most of the canvas is not the empty background)
    lit = page.evaluate("""() => { const c = document.getElementById('scene');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 0; i < d.length; i += 4) n += (d[i] + d[i+1] + d[i+2]) > 120;
        return n / (d.length / 4); }""")
    assert lit > 0.3, lit
    # step: one step on, predicted at once, still paused
    page.click("#step")
    page.wait_for_function(f"window.demoState.last.step === {last['step'] + 1}")
    assert not state(page)["playing"]


def _new_walker_step(rep: dict) -> tuple[int, str]:
    """The first step after 0 at which a walker appears while others are already there."""
    for t in rep["tracks"]:
        s = t["start"]
        if s > 0 and len(present(rep, s)) >= 2:
            return s, t["id"]
    raise AssertionError("no such step")


def test_fallbacks_ground_truth_and_models_without_covariance(server: DemoServer,
                                                              page: Page) -> None:
    rep = replay("eth")
    step, new_id = _new_walker_step(rep)
    page.goto(f"{server.url}/demo?scene=eth&play=0&step={step}")
    page.wait_for_function("window.demoState.answered >= 1")
    st = settle(page)
    assert st["last"]["step"] == step and not st["playing"]
    # one observed point: the service's fallback; its reason shows on hover
    fb = {a["id"]: a for a in st["last"]["fallbackAgents"]}
    assert new_id in fb and fb[new_id]["reason"]
    box = page.locator("#scene").bounding_box()
    assert box is not None
    page.mouse.move(box["x"] + fb[new_id]["x"], box["y"] + fb[new_id]["y"])
    tip = page.locator("#tooltip")
    tip.wait_for(state="visible")
    assert f"agent {new_id}" in tip.inner_text() and fb[new_id]["reason"] in tip.inner_text()
    # ground truth: drawn for every walker the recording shows after this step
    assert st["last"]["gt"] == 0
    page.check("#show-gt")
    with_future = [t for t in rep["tracks"] if t["id"] in present(rep, step)
                   and step + 1 - t["start"] < len(t["xy"])
                   and t["xy"][step + 1 - t["start"]] is not None]
    assert len(with_future) >= 1
    assert state(page)["last"]["gt"] == len(with_future)
    # a model without covariances: predictions, no ellipses
    page.select_option("#model-select", "ssp-field")
    page.wait_for_function("window.demoState.last.model === 'ssp-field'")
    last = settle(page)["last"]
    assert last["step"] == step and last["withCovariance"] == 0 and last["ellipses"] == 0
    assert last["predicted"] == len(present(rep, step))


def test_crowd_slider_sends_1024_agents(server: DemoServer, page: Page) -> None:
    page.goto(f"{server.url}/demo?scene=students&play=0&step=40")
    page.wait_for_function("window.demoState.answered >= 1")
    recorded = len(present(replay("students"), 40))
    assert settle(page)["last"]["sent"] == recorded
    assert page.locator("#crowd").get_attribute("max") == "1024"

    def has_1024(req) -> bool:
        if not req.url.endswith("/predict") or req.method != "POST":
            return False
        return len(json.loads(req.post_data or "{}")["scenes"][0]["agents"]) == 1024

    with page.expect_request(has_1024) as req_info:
        page.locator("#crowd").fill("1024")
    body = json.loads(req_info.value.post_data or "{}")
    agents = body["scenes"][0]["agents"]
    assert body["scenes"][0]["scene_id"] == "students"
    assert len({a["id"] for a in agents}) == 1024  # copies have ids of their own
    assert all(1 <= len(a["positions"]) <= 8 for a in agents)
    page.wait_for_function("window.demoState.last.sent === 1024")
    last = settle(page)["last"]
    assert last["answered"] == last["predicted"] == 1024 and last["step"] == 40
    assert sorted(last["recordedIds"]) == sorted(present(replay("students"), 40))
    assert f"1024 agents sent: {recorded} recorded" in page.locator("#crowd-info").inner_text()
    assert "1024 agents: total" in page.locator("#timing-info").inner_text()
    assert state(page)["timings"][-1]["agents"] == 1024
    # and it plays on with the crowd
    page.click("#play")
    page.wait_for_function("window.demoState.last.step >= 42"
                           " && window.demoState.last.sent === 1024")


def test_a_service_error_is_shown_and_the_page_recovers(server: DemoServer, page: Page) -> None:
    page.goto(f"{server.url}/demo?scene=hotel&speed=4")
    page.wait_for_function("window.demoState.answered >= 2")
    banner = page.locator("#error")
    assert banner.is_hidden()
    # a model the service does not serve (a stale list after a restart): its 404 detail
    page.evaluate("""() => { const s = document.getElementById('model-select');
        s.add(new Option('ssp-gone', 'ssp-gone')); s.value = 'ssp-gone';
        s.dispatchEvent(new Event('change')); }""")
    banner.wait_for(state="visible")
    text = banner.inner_text()
    assert "HTTP 404" in text and "unknown model 'ssp-gone'" in text and "ssp-all" in text
    st = settle(page)
    assert not st["playing"] and "unknown model" in st["error"]
    assert page.locator("#play").inner_text() == "play"
    answered = st["answered"]
    page.select_option("#model-select", "ssp-all")
    page.wait_for_function(f"window.demoState.answered > {answered}")
    assert banner.is_hidden() and state(page)["error"] is None


def test_page_helpers_ellipses_errors_and_crowd(server: DemoServer, page: Page) -> None:
    """The page's own modules, run in the browser: the ellipse of a covariance, the error line
    of each kind of service error, the retry delays and the crowd's copies."""
    page.goto(f"{server.url}/demo?play=0")
    page.wait_for_function("window.demoState.ready")
    got = page.evaluate("""async () => {
        const d = await import('./demo/static/draw.js');
        const a = await import('./demo/static/api.js');
        const r = await import('./demo/static/replay.js');
        const rep = new r.Replay(await (await fetch('demo/scenes/hotel/replay.json')).json());
        const crowd = r.crowdAgents(rep, 5, 1024);
        return {
          k50: d.ellipseScale('0.5'), k90: d.ellipseScale('0.9'), k1: d.ellipseScale('sigma'),
          off: d.ellipseScale('off'),
          axisX: d.ellipseAxes([4, 0, 1], 1), axisY: d.ellipseAxes([1, 0, 4], 1),
          diag: d.ellipseAxes([2.5, 1.5, 2.5], 1),
          e404: a.describeDetail({detail: "unknown model 'x'"}),
          e422: a.describeDetail({detail: [{loc: ['body', 'scenes', 0, 'agents'], msg: 'too many'},
                                           {loc: ['body'], msg: 'bad'}]}),
          eOip: a.describeDetail({error: 'oops'}),
          delays: [0, 1, 2, 3, 4, 5, 9].map((i) => a.retryDelayMs(i)),
          delayRA: a.retryDelayMs(0, 3),
          retryable: [0, 404, 422, 429, 500, 503].map((s) => new a.ServiceError(s, '').retryable),
          n: crowd.length, ids: new Set(crowd.map((c) => c.id)).size,
          recorded: crowd.filter((c) => c.copy === 0).length, atStep: rep.byStep[5].length,
          maxHist: Math.max(...crowd.map((c) => c.positions.length)),
          again: JSON.stringify(r.crowdAgents(rep, 5, 1024)) === JSON.stringify(crowd),
          small: r.crowdAgents(rep, 5, 1).length,
        };
    }""")
    assert got["k50"] == pytest.approx(1.3863, abs=1e-4)
    assert got["k90"] == pytest.approx(4.6052, abs=1e-4)
    assert got["k1"] == 1 and got["off"] == 0
    assert got["axisX"] == {"rx": 2, "ry": 1, "angle": 0}
    assert got["axisY"]["rx"] == 2 and got["axisY"]["ry"] == 1
    assert got["axisY"]["angle"] == pytest.approx(1.5708, abs=1e-4)  # the long axis along +y
    # eigenvalues 4 and 1 along the diagonals
    assert got["diag"]["rx"] == pytest.approx(2) and got["diag"]["ry"] == pytest.approx(1)
    assert got["diag"]["angle"] == pytest.approx(0.7854, abs=1e-4)
    assert got["e404"] == "unknown model 'x'"
    assert got["e422"] == "scenes.0.agents: too many; bad"
    assert got["eOip"] == "oops"
    assert got["delays"] == [500, 1000, 2000, 4000, 8000, 8000, 8000]
    assert got["delayRA"] == 3000
    assert got["retryable"] == [True, False, False, True, True, True]
    assert got["n"] == got["ids"] == 1024 and got["recorded"] == got["atStep"]
    assert got["maxHist"] == 8 and got["again"]
    assert got["small"] == got["atStep"]  # never fewer than the recording's walkers


# last: it restarts the module's server with other settings
def test_round_trip_is_timed_at_the_wire_and_drawing_stays_on_the_map(server: DemoServer,
                                                                      page: Page) -> None:
    """The page's round trip is the browser's own timing of the POST (request sent -> answer
    received), so it is never below the server's total of the same answer; predicted points
    beyond the map's window are counted, and the drawing is clipped to the map."""
    page.goto(f"{server.url}/demo?scene=students&play=0&step=40")
    page.wait_for_function("window.demoState.answered >= 1")
    settle(page)
    with page.expect_response(lambda r: r.url.endswith("/predict")) as resp_info:
        page.locator("#crowd").fill("1024")
    answer = resp_info.value.json()
    page.wait_for_function("window.demoState.last.sent === 1024")
    last = settle(page)["last"]
    wire = page.evaluate("""() => { const e = performance.getEntriesByName(
        new URL('predict', document.baseURI).href, 'resource');
        const x = e[e.length - 1]; return x.responseEnd - x.requestStart; }""")
    assert abs(last["clientMs"] - wire) < 0.01
    assert last["clientMs"] >= answer["timing_ms"]["total"] - 0.5
    text = page.locator("#timing-info").inner_text()
    assert f"round trip {last['clientMs']:.1f} ms (request sent → answer received)" in text


def test_predictions_beyond_the_map_are_counted_not_drawn_over_its_edge(server: DemoServer,
                                                                       page: Page) -> None:
    """An answer whose first agent ends 40 m beyond the window (the service's answer, moved
    on its way to the page): its 12 points are counted and said, the rest drawn as before."""
    def moved(route) -> None:
        resp = route.fetch()
        body = resp.json()
        first = body["scenes"][0]["agents"][0]
        first["positions"] = [[x + 40.0, y] for x, y in first["positions"]]
        route.fulfill(response=resp, json=body)

    page.route("**/predict", moved)
    page.goto(f"{server.url}/demo?scene=eth&play=0&step=20")
    page.wait_for_function("window.demoState.answered >= 1")
    last = settle(page)["last"]
    assert last["offMap"] == 12 and last["predicted"] == last["answered"]
    assert "12 predicted points beyond the map, not drawn" in \
        page.locator("#cov-info").inner_text()


def test_the_page_keeps_working_when_the_service_restarts(server: DemoServer,
                                                          page: Page) -> None:
    page.goto(f"{server.url}/demo?scene=zara&speed=4&timeout_s=2")
    page.wait_for_function("window.demoState.answered >= 2")
    server.stop()
    banner = page.locator("#error")
    banner.wait_for(state="visible")
    page.wait_for_function("window.demoState.retrying")
    assert "retrying in" in banner.inner_text()
    answered = state(page)["answered"]
    # back, with a lower agent limit: the page goes on by itself, then shows the 422's detail
    server.start(max_agents_per_scene="64")
    page.wait_for_function(f"window.demoState.answered > {answered} && !window.demoState.retrying",
                           timeout=40_000)
    assert banner.is_hidden()
    page.locator("#crowd").fill("1024")
    banner.wait_for(state="visible")
    text = banner.inner_text()
    assert "HTTP 422" in text and "scenes.0.agents: List should have at most 64 items" in text
    assert not settle(page)["playing"]
