"""The converted OpenTraj datasets (data/opentraj, scripts/convert_opentraj.py) and their windows:
the committed files' format and walking speeds recomputed from them, parts that share no track,
the converter's resampling and time split, windows tiled as the service tiles a request
without a scene_id, and the sampling of the world / lodo-* splits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from script_modules import load_script

from ssp.core.constants import OBS_STEPS, PRED_STEPS
from ssp.core.geometry import DEFAULT_SPEC
from ssp.core.tiling import DEFAULT_MARGIN_M
from ssp.data import opentraj
from ssp.data.windows import (
    SceneWindow,
    opentraj_datasets,
    opentraj_windows,
    placement,
    predicted,
    source_of,
    split_files,
)
from ssp.models.ssp.mixing import epoch_order
from ssp.models.ssp.train_readout import make_track_sample

REPO = Path(__file__).resolve().parents[1]
convert = load_script("scripts/convert_opentraj.py")

INDEX = opentraj.load_index()
NAMES = list(INDEX["datasets"])


def _rows(name: str, part: str) -> list[np.ndarray]:
    return [np.loadtxt(REPO / f, ndmin=2) for f in opentraj.dataset_files(name, part)]


def test_every_dataset_is_converted_small() -> None:
    assert set(NAMES) == set(opentraj.DATASETS)
    files = [REPO / f for d in INDEX["datasets"].values() for p in d["parts"].values() for f in p]
    assert all(f.is_file() for f in files)
    assert sum(f.stat().st_size for f in files) < 6e6
    for name in NAMES:
        png = REPO / "docs" / "opentraj" / f"{name}.png"
        assert png.is_file() and png.stat().st_size < 150e3


@pytest.mark.parametrize("name", opentraj.DATASETS)
def test_format_and_walking_speed(name: str) -> None:
    """Four columns, frame step 10, integer ids, finite metres; walking speed recomputed from the
    files (ids made distinct across files) has its median within 0.8-1.6 m/s."""
    stacked, offset = [], 0
    for part in ("train", "val", "test"):
        rows = _rows(name, part)
        assert rows, f"{name} has no {part} file"
        for r in rows:
            assert r.shape[1] == 4 and np.isfinite(r).all()
            assert (r[:, 0] % opentraj.FRAME_STEP == 0).all()
            assert (r[:, 1] == np.round(r[:, 1])).all()
            frames, agents = r[:, 0], r[:, 1]
            assert len(np.unique(frames * 1e6 + agents)) == len(r)  # one row per agent and frame
            r = r.copy()
            r[:, 1] += offset
            offset = int(r[:, 1].max()) + 1
            stacked.append(r)
    speed = opentraj.walking_speed(np.concatenate(stacked))
    assert 0.8 <= speed["median_m_s"] <= 1.6, speed
    assert speed["tracks"] >= 100
    assert speed["median_m_s"] == pytest.approx(INDEX["datasets"][name]["stats"]["speed"]
                                                ["median_m_s"], abs=1e-9)


@pytest.mark.parametrize("name", opentraj.DATASETS)
def test_parts_share_no_track(name: str) -> None:
    """No file is in two parts, and no track (its first three positions) appears in two parts."""
    parts = INDEX["datasets"][name]["parts"]
    files = [f for p in parts.values() for f in p]
    assert len(files) == len(set(files))
    keys: dict[str, set] = {}
    for part in parts:
        keys[part] = set()
        for r in _rows(name, part):
            for a in np.unique(r[:, 1]):
                t = r[r[:, 1] == a]
                if len(t) >= 3:
                    keys[part].add(tuple(np.round(t[:3, 2:4], 2).ravel()))
    assert not keys["train"] & keys["val"]
    assert not keys["train"] & keys["test"]
    assert not keys["val"] & keys["test"]


def test_resample_onto_the_grid_and_split_at_gaps() -> None:
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 6.0, 6.5, 7.0])
    xy = np.c_[t * 1.2, np.zeros_like(t)]
    pieces = convert.resample([(t, xy)], max_gap_s=1.0)
    assert [k for k, _ in pieces] == [0, 15]  # split at the 4 s gap
    _, p = pieces[0]
    np.testing.assert_allclose(p[:, 0], np.arange(6) * 0.4 * 1.2)  # 0 .. 2.0 s every 0.4 s
    assert len(pieces[1][1]) == 3  # 6.0, 6.4, 6.8 s


def test_time_split_cuts_tracks_and_leaves_a_gap() -> None:
    pieces = [(0, np.zeros((200, 2))), (150, np.ones((100, 2)))]
    parts = convert.by_time(pieces)
    train_end = max(k + len(x) for k, x in parts["train"])
    val_start = min(k for k, _ in parts["val"])
    test_start = min(k for k, _ in parts["test"])
    val_end = max(k + len(x) for k, x in parts["val"])
    assert val_start - train_end >= convert.GAP_STEPS
    assert test_start - val_end >= convert.GAP_STEPS
    assert len(parts["train"]) == 2 and len(parts["test"]) == 1  # the second track was cut


def _window(last: np.ndarray) -> SceneWindow:
    """Agents walking along x at 1 m/s, ending their observation at ``last``."""
    steps = np.arange(OBS_STEPS + PRED_STEPS) - (OBS_STEPS - 1)
    tracks = last[:, None, :] + np.c_[steps * 0.4, np.zeros_like(steps)][None]
    n = len(last)
    return SceneWindow("x/y", "f", opentraj.VIEW, 0, np.arange(n), tracks, np.ones(n, bool))


def test_tiles_follow_the_service_plan() -> None:
    """Agents 40 m apart need two windows; each tile predicts (and scores) only its own agents,
    drawn inside its window with the service's margin; neighbours stay context."""
    w = _window(np.array([[0.0, 0.0], [1.0, 1.0], [40.0, 0.0]]))
    tiles = opentraj.tile_window(w)
    assert len(tiles) == 2
    for t in tiles:
        win = placement(t)
        own = t.assigned
        assert own.any()
        assert win.contains(t.tracks[own, OBS_STEPS - 1], DEFAULT_MARGIN_M).all()
        assert not (t.eval_mask & ~own).any()
        s = make_track_sample(t, {})
        rows = predicted(t, np.isfinite(t.obs).all(-1).all(-1))
        assert len(s.tracks) == int(rows.sum())
        assert ((s.tracks >= 0) & (s.tracks < DEFAULT_SPEC.size)).all()
    assert sorted(int(t.assigned.sum()) for t in tiles) == [1, 2]


def test_windows_of_a_converted_file() -> None:
    ws = opentraj_windows("citr", "test", protocol=True)
    assert ws and all(source_of(w) == "citr" and w.window is not None for w in ws)
    for w in ws[:50]:
        assert w.tracks.shape[1:] == (OBS_STEPS + PRED_STEPS, 2)
        assert w.n_eval >= 1 and np.isfinite(w.tracks[w.eval_mask]).all()
        assert placement(w).contains(w.tracks[w.eval_mask, OBS_STEPS - 1], DEFAULT_MARGIN_M).all()


def test_world_and_lodo_splits() -> None:
    assert opentraj_datasets("world") == opentraj.DATASETS
    assert "gc" not in opentraj_datasets("lodo-gc") and len(opentraj_datasets("lodo-gc")) == 4
    assert opentraj_datasets("all") == ()
    world = split_files("world", "train")
    assert set(split_files("all", "train")) < set(world)
    assert not [f for f in split_files("lodo-gc", "train") if "/gc/" in f]


def test_epoch_order_balances_sources() -> None:
    src = np.array(["ethucy"] * 1000 + ["gc"] * 9000 + ["citr"] * 100)
    order = epoch_order(np.random.default_rng(0), src, 4000, 0.5)
    share = {s: float(np.mean(src[order] == s)) for s in ("ethucy", "gc", "citr")}
    assert share["ethucy"] == pytest.approx(0.5, abs=0.03)
    assert share["gc"] == pytest.approx(0.25, abs=0.03)
    assert share["citr"] == pytest.approx(0.25, abs=0.03)
    one = np.array(["ethucy"] * 10)
    np.testing.assert_array_equal(epoch_order(np.random.default_rng(1), one, 0, 0.5),
                                  np.random.default_rng(1).permutation(10))


def test_observation_noise_moves_only_the_observed_steps() -> None:
    import argparse

    from ssp.models.ssp.train_readout import jitter_draw

    (w,) = opentraj.tile_window(_window(np.array([[0.0, 0.0], [2.0, 1.0]])))
    args = argparse.Namespace(obs_noise=0.1)
    jit = jitter_draw(np.random.default_rng(0), w, args)
    assert jit is not None and jit.shape == (2, OBS_STEPS, 2)
    clean, noisy = make_track_sample(w, {}), make_track_sample(w, {}, jitter_m=jit)
    np.testing.assert_array_equal(clean.future, noisy.future)
    np.testing.assert_allclose(noisy.tracks - clean.tracks, jit / DEFAULT_SPEC.resolution,
                               atol=1e-3)
    assert jitter_draw(np.random.default_rng(0), w, argparse.Namespace(obs_noise=0.0)) is None


def test_fine_tuning_from_an_export_with_the_trunk_frozen() -> None:
    """--init copies an exported model's weights; --freeze-trunk steps move the agent head only."""
    import argparse

    import torch

    from ssp.models.ssp.mixing import load_init
    from ssp.models.ssp.network import NetConfig
    from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet
    from ssp.models.ssp.train_readout import _step

    torch.manual_seed(0)
    net = ReadoutNet(NetConfig(variant="i3"), ReadoutConfig())
    rec = load_init(net, REPO / "model_store" / "ssp-all")
    scripted = torch.jit.load(str(REPO / "model_store" / "ssp-all" / "model.pt"))
    ref = scripted.state_dict()
    assert all(torch.equal(v, ref[k]) for k, v in net.state_dict().items())
    assert len(rec["sha256"]) == 64
    before = {k: v.clone() for k, v in net.state_dict().items()}
    opt = torch.optim.AdamW(net.agent_head.parameters(), lr=1e-2)
    tiles = opentraj.tile_window(_window(np.array([[0.0, 0.0], [2.0, 1.0], [4.0, -1.0]])))
    _step(net, opt, [make_track_sample(t, {}) for t in tiles],
          argparse.Namespace(bf16=False, nll_weight=0.2, freeze_trunk=True))
    after = net.state_dict()
    head = {f"agent_head.{k}" for k, p in net.agent_head.named_parameters() if p.grad is not None}
    assert head and all(not torch.equal(after[k], before[k]) for k in head)
    assert all(torch.equal(after[k], before[k]) for k in after if not k.startswith("agent_head."))
