"""ETH/UCY windows (against a brute-force reference and the README table) and the baselines."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ssp.core.baselines import constant_velocity, linear_fit
from ssp.core.constants import SEQ_LEN
from ssp.data.ethucy import SPLITS, load_recording
from ssp.data.windows import windows_for_file, windows_for_split

# The README's reference table (windows, agents of the split's test files).
README_COUNTS = {"eth": (70, 181), "hotel": (301, 1053), "univ": (947, 24334),
                 "zara1": (602, 2253), "zara2": (921, 5833)}


@pytest.mark.parametrize("split", SPLITS)
def test_protocol_counts_match_readme(split: str, data_root: Path) -> None:
    ws = windows_for_split(split, "test", data_root, protocol=True)
    assert (len(ws), sum(w.n_eval for w in ws)) == README_COUNTS[split]


def _reference_windows(rows: np.ndarray, protocol: bool) -> list[tuple[int, set, set]]:
    """Per-window loop straight from the protocol text: (frame0, listed ids, full ids)."""
    frames = np.unique(rows[:, 0])
    out = []
    for s in range(len(frames) - SEQ_LEN + 1):
        fr = frames[s:s + SEQ_LEN]
        ids = {}
        for step, f in enumerate(fr):
            for a in rows[rows[:, 0] == f, 1]:
                ids.setdefault(int(a), set()).add(step)
        full = {a for a, st in ids.items() if len(st) == SEQ_LEN}
        if protocol:
            keep = len(full) >= 2
        else:
            keep = any(7 in st and max(st) >= 8 for st in ids.values())
        if keep:
            out.append((int(fr[0]), set(ids), full))
    return out


@pytest.mark.parametrize("protocol", [True, False])
def test_windows_match_bruteforce(protocol: bool, data_root: Path) -> None:
    rel = "trajectories/biwi_eth_val.txt"
    rows = load_recording(data_root / rel)
    ref = _reference_windows(rows, protocol)
    got = windows_for_file(rel, data_root, protocol=protocol)
    assert len(got) == len(ref) > 10
    for w, (f0, ids, full) in zip(got, ref, strict=True):
        assert w.frame0 == f0
        assert set(w.agent_ids.tolist()) == ids
        assert set(w.agent_ids[w.eval_mask].tolist()) == full


def test_window_contents(data_root: Path) -> None:
    rel = "trajectories/crowds_zara01.txt"
    rows = load_recording(data_root / rel)
    ws = windows_for_file(rel, data_root)
    frames = np.unique(rows[:, 0])
    lookup = {(int(f), int(a)): (x, y) for f, a, x, y in rows}
    for w in ws[::50]:
        assert (w.recording, w.file, w.view) == ("crowds_zara01", rel, "zara")
        assert w.tracks.shape == (w.n_agents, SEQ_LEN, 2) and w.tracks.dtype == np.float64
        assert w.obs.shape == (w.n_agents, 8, 2) and w.fut.shape == (w.n_agents, 12, 2)
        s = int(np.searchsorted(frames, w.frame0))
        for i, a in enumerate(w.agent_ids):
            for t in range(SEQ_LEN):
                xy = lookup.get((int(frames[s + t]), int(a)))
                if xy is None:
                    assert np.isnan(w.tracks[i, t]).all()
                else:
                    np.testing.assert_array_equal(w.tracks[i, t], xy)
        assert np.isfinite(w.tracks[w.eval_mask]).all()
        assert not np.isfinite(w.tracks[~w.eval_mask]).all(axis=(1, 2)).any()
        assert np.isfinite(w.tracks).all(-1).any(1).all()  # every agent listed somewhere


def test_windows_are_independent_copies(data_root: Path) -> None:
    a = windows_for_split("eth", "test", data_root)
    a[0].tracks[:] = 0.0
    b = windows_for_split("eth", "test", data_root)
    assert not np.allclose(b[0].tracks[b[0].eval_mask], 0.0)


def test_training_windows_superset(data_root: Path) -> None:
    prot = windows_for_split("hotel", "train", data_root, protocol=True)
    train = windows_for_split("hotel", "train", data_root, protocol=False)
    assert len(train) > len(prot)
    keys = {(w.file, w.frame0) for w in train}
    assert {(w.file, w.frame0) for w in prot} <= keys
    for w in train:
        at7 = np.isfinite(w.tracks[:, 7]).all(-1)
        fut = np.isfinite(w.fut).all(-1).any(-1)
        assert (at7 & fut).any()


def test_bad_arguments(data_root: Path) -> None:
    with pytest.raises(ValueError):
        windows_for_split("eth", "testing", data_root)
    with pytest.raises(KeyError):
        windows_for_split("mars", "test", data_root)


# --- baselines ------------------------------------------------------------------------------

def _line(n: int, t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    p0 = rng.uniform(-5, 5, (n, 1, 2))
    v = rng.uniform(-1, 1, (n, 1, 2))
    t = np.arange(20, dtype=np.float64)[None, :, None] + t0
    tr = p0 + v * t
    return tr[:, :8], tr[:, 8:]


@pytest.mark.parametrize("fn", [constant_velocity, linear_fit])
def test_baselines_exact_on_straight_lines(fn) -> None:
    obs, fut = _line(50)
    pred = fn(obs)
    assert pred.shape == (50, 12, 2)
    np.testing.assert_allclose(pred, fut, atol=1e-9)


def test_constant_velocity_known_values() -> None:
    obs = np.zeros((1, 8, 2))
    obs[0, 6] = [1.0, 1.0]
    obs[0, 7] = [2.0, 3.0]  # last displacement (1, 2)
    pred = constant_velocity(obs)
    np.testing.assert_allclose(pred[0, 0], [3.0, 5.0])
    np.testing.assert_allclose(pred[0, 11], [2.0 + 12, 3.0 + 24])


def test_linear_fit_matches_polyfit() -> None:
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(20, 8, 2)).cumsum(1)
    pred = linear_fit(obs)
    t = np.arange(8)
    for i in range(20):
        for d in range(2):
            coef = np.polyfit(t, obs[i, :, d], 1)
            np.testing.assert_allclose(pred[i, :, d], np.polyval(coef, np.arange(8, 20)),
                                       atol=1e-9)
    # not the same as constant velocity on curved input
    assert not np.allclose(pred, constant_velocity(obs))


def test_baselines_with_gaps() -> None:
    obs = np.full((4, 8, 2), np.nan)
    obs[0, 5] = [0.0, 0.0]
    obs[0, 7] = [2.0, 0.0]  # gap of 2 steps: velocity (1, 0)
    obs[1, 7] = [4.0, 4.0]  # single observation: stands still
    obs[2, 3] = [1.0, 1.0]  # last seen at step 3
    obs[2, 1] = [0.0, 1.0]
    cv = constant_velocity(obs)
    np.testing.assert_allclose(cv[0, :3], [[3, 0], [4, 0], [5, 0]])
    np.testing.assert_allclose(cv[1], np.tile([4.0, 4.0], (12, 1)))
    np.testing.assert_allclose(cv[2, 0], [1.5, 1.0])
    assert np.isnan(cv[3]).all()
    lin = linear_fit(obs)
    np.testing.assert_allclose(lin[0, 0], [3.0, 0.0])  # line through (5,0), (7,2) at t=8
    np.testing.assert_allclose(lin[1], np.tile([4.0, 4.0], (12, 1)))
    assert np.isnan(lin[3]).all()
    with pytest.raises(ValueError):
        constant_velocity(np.zeros((3, 8)))
