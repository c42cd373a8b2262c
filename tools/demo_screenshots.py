"""Screenshots of the live page (``GET /demo``) on each scene, for the docs: ``docs/demo/<id>.png``.

Usage (a running service, e.g. ``make serve``; headless Chromium from ``make browser-deps``)::

    python tools/demo_screenshots.py                       # http://127.0.0.1:8000
    python tools/demo_screenshots.py --url http://127.0.0.1:9000 --scenes eth

Each picture shows the page paused at the step of the scene's replay where the most walkers
have a full 3.2 s history and 4.8 s of ground truth, with the ground truth drawn. With
``--crowd``, ``docs/demo/crowd.png`` too: students played while the crowd slider goes from the
recording alone to 1024 agents, so the timing chart shows the cost per stage as the crowd grows.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]
LEAD = 20  # steps played before the one shown


def best_step(replay: dict, obs: int = 8, pred: int = 12) -> int:
    """The first step with the most walkers listed ``obs`` steps up to it and ``pred`` after."""
    n = len(replay["frames"])
    counts = [0] * n
    for t in replay["tracks"]:
        ok = [p is not None for p in t["xy"]]
        for k in range(obs - 1, len(ok) - pred):
            if all(ok[k - obs + 1:k + pred + 1]):
                counts[t["start"] + k] += 1
    return max(range(n), key=lambda s: (counts[s], -s))


def crowd_shot(page, url: str, path: Path) -> None:
    """Students at 0, 256, 512 and 1024 agents, 8 answers each, then paused."""
    page.goto(f"{url}/demo?scene=students&speed=4")
    for n in (0, 256, 512, 1024):
        page.locator("#crowd").fill(str(n))
        done = page.evaluate("window.demoState.answered") + 8
        page.wait_for_function(f"window.demoState.answered >= {done}"
                               f" && window.demoState.last.sent >= {n}")
    page.click("#play")
    page.wait_for_function("!window.demoState.playing && !window.demoState.inFlight")
    page.mouse.move(0, 0)
    page.screenshot(path=str(path))
    t = page.evaluate("window.demoState.last.timing")
    print(f"{path}: 1024 agents, total {t['total']:.1f} ms")


def main(argv: list[str] | None = None) -> int:
    from playwright.sync_api import sync_playwright

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--store", type=Path, default=REPO / "model_store")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "demo")
    ap.add_argument("--scenes", nargs="*", default=["eth", "hotel", "students", "zara"])
    ap.add_argument("--crowd", action="store_true", help="also docs/demo/crowd.png")
    ap.add_argument("--chromium", default=os.environ.get("SSP_CHROMIUM", "/usr/bin/chromium"))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=args.chromium, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1160, "height": 880})
        page.set_default_timeout(60_000)
        for sid in args.scenes:
            rep = json.loads((args.store / "scenes" / sid / "replay.json").read_text())
            step = best_step(rep)
            # play up to the step (the timing chart fills), then pause there
            page.goto(f"{args.url}/demo?scene={sid}&step={max(0, step - LEAD)}&speed=4&gt=1")
            page.wait_for_function(f"window.demoState.last && window.demoState.last.step >= {step}")
            page.click("#play")
            page.wait_for_function("!window.demoState.playing && !window.demoState.inFlight")
            page.mouse.move(0, 0)
            st = page.evaluate("window.demoState")
            if st["error"]:
                raise SystemExit(f"{sid}: the page shows an error: {st['error']}")
            path = args.out / f"{sid}.png"
            page.screenshot(path=str(path))
            last = st["last"]
            print(f"{path}: step {last['step']}, {last['predicted']} agents predicted "
                  f"({last['fallbacks']} fallbacks), model {last['model']}")
        if args.crowd:
            crowd_shot(page, args.url, args.out / "crowd.png")
        browser.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
