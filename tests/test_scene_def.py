"""`ssp scene build`: a scene of one's own from a definition file (examples/my_scene.json)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ssp.cli import EXIT_USAGE, UserError, main
from ssp.core.constants import CLASSES
from ssp.data.scene_def import build, build_bundle, load_definition, world_to_image_of
from ssp.data.semantics import labels_at, list_scene_bundles

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "my_scene.json"


def _classes_at(bundle, xy: tuple[float, float]) -> set[str]:
    row = labels_at(bundle.mask, bundle.window, np.array([xy]))[0]
    return {c for c, on in zip(CLASSES, row, strict=True) if on}


def test_metric_frame_puts_the_classes_at_their_world_positions() -> None:
    b = build_bundle(load_definition(EXAMPLE))
    # 20 x 15 m plan, window centred on it
    assert np.allclose(b.window.center, [10.0, 7.5])
    assert _classes_at(b, (10.0, 8.5)) == {"non_drivable"}  # the fountain
    assert _classes_at(b, (5.0, 1.0)) == {"drivable"}  # the street, y 0-2.5 m
    assert _classes_at(b, (3.0, 12.0)) == {"walkable", "vegetation"}  # the lawn
    assert _classes_at(b, (15.0, 5.0)) == {"walkable", "sidewalk"}  # the plaza
    assert _classes_at(b, (-1.0, 5.0)) == set()  # off the plan: unknown


def test_homography_frame_gives_the_same_mask() -> None:
    d = load_definition(EXAMPLE)
    h = world_to_image_of(d["frame"])
    # image pixel (u, v) of world (x, y): u = x / 0.05, v = 300 - y / 0.05
    assert np.allclose(h @ [10.0, 7.5, 1.0], [200.0, 150.0, 1.0])
    by_h = build_bundle({**d, "frame": {"image_to_world": np.linalg.inv(h).tolist()}})
    assert np.array_equal(by_h.mask, build_bundle(d).mask)


def test_build_writes_a_bundle_and_refuses_to_replace_it(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    assert main(["scene", "build", str(EXAMPLE), "--store", str(tmp_path),
                 "--map", str(tmp_path / "map.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scene_id"] == "my-plaza" and out["class_shares"]["non_drivable"] > 0
    (b,) = list_scene_bundles(tmp_path)
    assert b.scene_id == "my-plaza" and b.view == "custom"
    assert b.extra["frame"] == {"metres_per_pixel": 0.05, "origin_uv": [0, 300]}
    assert (tmp_path / "map.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["scene", "build", str(EXAMPLE), "--store", str(tmp_path)]) == EXIT_USAGE
    assert "--force" in capsys.readouterr().err
    assert main(["scene", "build", str(EXAMPLE), "--store", str(tmp_path), "--force"]) == 0


@pytest.mark.parametrize("change, message", [
    ({"scene_id": "My Plaza"}, "scene_id"),
    ({"frame": {"metres_per_pixel": 0}}, "metres_per_pixel"),
    ({"frame": {"world_to_image": [[1, 0], [0, 1]]}}, "3 x 3"),
    ({"polygons": [{"class": "lava", "points": [[0, 0], [1, 0], [1, 1]]}]}, "lava"),
])
def test_bad_definitions_are_refused(tmp_path: Path, change: dict, message: str) -> None:
    d = {**json.loads(EXAMPLE.read_text()), **change}
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(d))
    with pytest.raises(UserError, match=message):
        build(path, tmp_path)
    assert not (tmp_path / "scenes").exists()


def test_annotation_file_reference(tmp_path: Path) -> None:
    d = json.loads(EXAMPLE.read_text())
    ann = {k: d.pop(k) for k in ("image_size_wh", "polygons")}
    (tmp_path / "ann.json").write_text(json.dumps(ann))
    (tmp_path / "scene.json").write_text(json.dumps({**d, "annotation": "ann.json"}))
    bundle, _ = build(tmp_path / "scene.json", tmp_path)
    assert np.array_equal(bundle.mask, build_bundle(load_definition(EXAMPLE)).mask)
