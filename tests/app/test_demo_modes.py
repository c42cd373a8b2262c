"""GET /demo drawing K weighted modes (headless Chromium against a real uvicorn, as
``test_demo.py``): the page asks for the modes the select says when the model has them, draws
every agent's K paths with the opacity of their probability, and asks for none otherwise."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from app_testlib import REPO, write_readout_model
from modes_testlib import write_modes_model
from playwright.sync_api import Page
from test_demo import SCENES, DemoServer, browser, page, present, replay, settle  # noqa: F401

LOGITS = np.array([2.0, 1.0, 0.0])  # the known mode head's (modes_testlib), temperature 1


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DemoServer]:
    store: Path = tmp_path_factory.mktemp("demo_modes_store")
    write_modes_model(store, "ssp-modes")
    write_readout_model(store, "ssp-all")  # no modes
    for sid in SCENES:
        shutil.copytree(REPO / "model_store" / "scenes" / sid, store / "scenes" / sid)
    srv = DemoServer(store)
    srv.start(default_model="ssp-modes")
    try:
        yield srv
    finally:
        srv.stop()
        srv.sock.close()


def test_modes_are_drawn_with_the_opacity_of_their_probability(server: DemoServer,
                                                               page: Page) -> None:  # noqa: F811
    step = 5
    page.goto(f"{server.url}/demo?scene=eth&play=0&step={step}&model=ssp-modes&modes=3")
    page.wait_for_function("window.demoState.answered >= 1")
    last = settle(page)["last"]
    walkers = present(replay("eth"), step)
    assert last["model"] == "ssp-modes" and last["step"] == step
    assert last["predicted"] == len(walkers) >= 1
    assert last["modes"] == 3 * len(walkers)  # every agent, fallbacks too, K paths each
    p = np.exp(LOGITS) / np.exp(LOGITS).sum()
    want = np.maximum(0.08, p)  # the page's floor keeps a faint mode visible
    got = np.asarray(last["modeOpacity"][:3])
    np.testing.assert_allclose(got, want, atol=1e-6)  # most probable first, the most opaque
    # modes off: the same scene without them
    page.select_option("#modes", "0")
    page.wait_for_function("window.demoState.last && window.demoState.last.modes === 0 "
                           "&& !window.demoState.inFlight")
    assert settle(page)["last"]["predicted"] == len(walkers)


def test_a_model_without_modes_is_asked_for_none(server: DemoServer,
                                                 page: Page) -> None:  # noqa: F811
    page.goto(f"{server.url}/demo?scene=eth&play=0&step=5&model=ssp-all&modes=6")
    page.wait_for_function("window.demoState.answered >= 1")
    st = settle(page)
    assert st["error"] is None and st["last"]["model"] == "ssp-all"
    assert st["last"]["modes"] == 0 and st["last"]["predicted"] >= 1
