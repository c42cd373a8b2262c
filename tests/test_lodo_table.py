"""scripts/lodo_table.py: the table it renders from its JSON and the block it writes into a doc."""

from __future__ import annotations

from pathlib import Path

from script_modules import load_script

lodo_table = load_script("scripts/lodo_table.py")


def _m(ade: float) -> dict:
    return {"ade": ade, "fde": 2 * ade, "windows": 10, "agents": 20}


DATA = {"baseline_commit": "abc", "ssp_all_split": "world",
        "datasets": {"gc": {"cv": _m(1.0), "baseline": _m(1.05), "lodo": _m(0.8),
                            "ssp_all": _m(0.7)},
                     "citr": {"cv": _m(0.5), "baseline": _m(0.5), "ssp_all": _m(0.4)}},
        "ethucy_val": {"baseline": {"ade": 0.437, "fde": 0.953},
                       "ssp_all": {"ade": 0.430, "fde": 0.940}}}


def test_render_rows_and_percentages() -> None:
    text = lodo_table.render(DATA)
    gc = next(ln for ln in text.splitlines() if ln.startswith("| gc |"))
    assert "1.000 / 2.000" in gc and "0.800 / 1.600" in gc
    assert "-20.0 %" in gc  # LODO vs CV
    assert "-23.8 %" in gc  # LODO vs the previous ssp-all (0.8 / 1.05)
    citr = next(ln for ln in text.splitlines() if ln.startswith("| citr |"))
    assert "not trained" in citr
    assert "| shipped ssp-all (ETH/UCY + OpenTraj) | 0.430 | 0.940 |" in text
    for name in lodo_table.opentraj.DATASETS:  # the datasets section lists every dataset
        assert f"| {name} (" in text


def test_write_block_replaces_only_the_block(tmp_path: Path) -> None:
    doc = tmp_path / "a.md"
    doc.write_text("# title\n\nkept\n")
    lodo_table.write_block(doc, "first-block")
    lodo_table.write_block(doc, "second-block")
    text = doc.read_text()
    assert text.startswith("# title\n\nkept\n")
    assert text.count(lodo_table.BEGIN) == 1
    assert "second-block" in text and "first-block" not in text


def test_render_world_candidate_beside_an_eth_ucy_only_ssp_all() -> None:
    data = {**DATA, "ssp_all_split": "all",
            "datasets": {k: {**v, "world": _m(0.9)} for k, v in DATA["datasets"].items()},
            "ethucy_val": {**DATA["ethucy_val"], "world": {"ade": 0.45, "fde": 0.99},
                           "world_training": {"epoch": 16}}}
    text = lodo_table.render(data)
    gc = next(ln for ln in text.splitlines() if ln.startswith("| gc |"))
    assert gc.endswith("| 0.900 / 1.800 | -10.0 % |")  # the world model vs CV (1.0)
    assert "world model (not held out)" in text
    assert "shipped ssp-all (not held out)" not in text  # it is the previous model
    assert "| world model (ETH/UCY + OpenTraj, not shipped) | 0.450 | 0.990 |" in text
    assert "scores 0.450 m ADE against the shipped model's 0.430" in text
    assert "(`runs/world`, split `world`" in text  # the run it came from (default: world)
    data["ethucy_val"]["world_training"]["run"] = "world-v2"
    assert "(`runs/world-v2`, split `world`" in lodo_table.render(data)
    # shipped as the world model: its own column and row, no candidate
    shipped = lodo_table.render(DATA)
    assert "world vs CV" not in shipped and "not shipped" not in shipped
    assert "shipped ssp-all (not held out)" in shipped


def test_target_line_counts_the_datasets_at_least_ten_percent_below_cv() -> None:
    # gc's LODO model is 20 % below CV, citr has none: 1 of 2
    assert "not met (1 of 2 datasets; LODO vs CV -20.0% to -20.0% in ADE)" in \
        lodo_table.target_text(DATA)
    near = {**DATA, "datasets": {"gc": {**DATA["datasets"]["gc"], "lodo": _m(0.905)}}}
    assert "not met (0 of 1" in lodo_table.target_text(near)  # 9.5 % below CV
    both = {**DATA, "datasets": {"gc": DATA["datasets"]["gc"]}}
    assert lodo_table.target_text(both).startswith(
        "Target: every held-out dataset's ADE at least 10% below CV: met (1 of 1")
