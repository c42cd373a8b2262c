"""scripts/ablation_table.py: which runs it collects, and the seed mean and spread it prints."""

from __future__ import annotations

import json
from pathlib import Path

from script_modules import load_script

ablation_table = load_script("scripts/ablation_table.py")

COMMAND = ("ssp train --readout agent --split {s} --variant {v} --seed {seed} --epochs 4 "
           "--epoch-windows 1600 --val-windows 300 --batch-size 16 --out runs/x")


def _run(root: Path, name: str, ade: float, fde: float, v: str = "i3", s: str = "eth",
         seed: int = 0) -> None:
    d = root / name / "export"
    d.mkdir(parents=True)
    test = {k: 0.0 for k in ablation_table.KEYS}
    test.update(ade=ade, fde=fde, ade_interact=ade + 0.1, fde_interact=fde + 0.1)
    (d / "manifest.json").write_text(json.dumps({
        "metrics": {"test": test},
        "training": {"epoch": 3, "val": {"ade": 0.4},
                     "command": COMMAND.format(s=s, v=v, seed=seed)}}))


def test_collect_groups_runs_by_trunk_split_and_seed_and_skips_others(tmp_path: Path) -> None:
    _run(tmp_path, "abl-i3-eth-s0", 0.5, 1.0)
    _run(tmp_path, "abl-i3-eth-s1", 0.7, 1.4, seed=1)
    _run(tmp_path, "abl-i3-hotel-agentonly-s0", 0.3, 0.6, s="hotel")
    _run(tmp_path, "agent-i3-eth", 0.1, 0.1)  # a shipped run, not the ablation
    (tmp_path / "abl-ed-univ-s0").mkdir()  # not exported yet
    data = ablation_table.collect(tmp_path)
    assert set(data) == {"i3", "i3-agentonly"}
    assert set(data["i3"]["eth"]) == {"0", "1"}
    assert data["i3-agentonly"]["hotel"]["0"]["ade"] == 0.3
    assert data["i3"]["eth"]["1"]["budget"] == {"epochs": 4, "epoch_windows": 1600,
                                                "batch_size": 16}


def test_two_seeds_print_their_mean_and_half_range_and_the_average_needs_every_split(
        tmp_path: Path) -> None:
    _run(tmp_path, "abl-i3-eth-s0", 0.5, 1.0)
    _run(tmp_path, "abl-i3-eth-s1", 0.7, 1.4, seed=1)
    for s, ade in zip(("hotel", "univ", "zara1", "zara2"), (0.2, 0.3, 0.4, 0.5), strict=True):
        _run(tmp_path, f"abl-ed-{s}-s0", ade, 2 * ade, v="ed", s=s)
    md = ablation_table.markdown(ablation_table.collect(tmp_path))
    i3 = next(line for line in md.splitlines() if line.startswith("| I3 (shipped"))
    assert "0.600±0.100 / 1.200±0.200" in i3
    assert i3.count("not run") == 4 and i3.split(" | ")[-2] == "-"
    ed = next(line for line in md.splitlines() if line.startswith("| ED"))
    assert "not run" in ed and ed.split(" | ")[-2] == "-"  # eth missing: no average
    assert "4 epochs x 1600 training windows (batch 16: 400 optimiser steps)" in md
    interact = md.split("interaction subset")[1]
    assert "0.700±0.100 / 1.300±0.200" in interact


def test_merge_keeps_runs_no_longer_on_disk_and_replaces_rerun_ones() -> None:
    old = {"i3": {"eth": {"0": {"ade": 0.5}}, "hotel": {"0": {"ade": 0.3}, "1": {"ade": 0.31}}},
           "ed": {"univ": {"0": {"ade": 0.52}}}}
    new = {"i3": {"eth": {"1": {"ade": 0.55}}, "hotel": {"1": {"ade": 0.29}}},
           "i4": {"zara1": {"1": {"ade": 0.42}}}}
    merged = ablation_table.merge(old, new)
    assert merged == {
        "i3": {"eth": {"0": {"ade": 0.5}, "1": {"ade": 0.55}},
               "hotel": {"0": {"ade": 0.3}, "1": {"ade": 0.29}}},
        "ed": {"univ": {"0": {"ade": 0.52}}},
        "i4": {"zara1": {"1": {"ade": 0.42}}}}
    assert old["i3"]["hotel"]["1"] == {"ade": 0.31} and "1" not in old["i3"]["eth"]
