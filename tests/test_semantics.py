"""Scene semantics: annotation rasterisation, alignment with the view transforms, bundles."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from ssp.core.geometry import Window, dihedral_array, dihedral_pixels
from ssp.data.ethucy import REPO_ROOT, VIEWS, load_scenes, view_window
from ssp.data.semantics import (
    CLASSES,
    SceneBundle,
    labels_at,
    list_scene_bundles,
    load_annotation,
    load_scene_bundle,
    load_view_mask,
    pack_mask,
    rasterize_annotation,
    render_map_png,
    save_scene_bundle,
    unpack_mask,
)


def _annotation(polys: list[tuple[str, list[list[float]]]], size_wh=(720, 576)) -> dict:
    return {"view": "test", "image": "none.png", "image_size_wh": list(size_wh),
            "classes": list(CLASSES),
            "polygons": [{"class": c, "points": p, "note": ""} for c, p in polys]}


def _apply(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.asarray(h, dtype=np.float64) @ np.array([xy[0], xy[1], 1.0])
    return p[:2] / p[2]


def test_classes_are_the_papers_five_in_fixed_order() -> None:
    assert CLASSES == ("walkable", "vegetation", "drivable", "non_drivable", "sidewalk")


def test_exact_conventions_with_a_scaling_transform() -> None:
    # 10 image px per metre, so one window pixel (0.1 m) is one image pixel; offsets avoid ties.
    h = np.array([[10.0, 0.0, 100.2], [0.0, 10.0, 50.2], [0.0, 0.0, 1.0]])
    window = Window(0.0, 0.0)
    # image pixels (cols 120..130, rows 60..70) filled; pixel centres are at integer coords
    ann = _annotation([("vegetation", [[120, 60], [130, 60], [130, 70], [120, 70]])])
    mask = rasterize_annotation(ann, None, window, world_to_image=h)
    assert mask.shape == (5, 256, 256) and mask.dtype == np.uint8
    # window pixel (col i, row j) centre -> u = i + 100.7 -> image col i + 101, row j + 51
    expected = np.zeros((256, 256), np.uint8)
    expected[60 - 51:70 - 51 + 1, 120 - 101:130 - 101 + 1] = 1
    np.testing.assert_array_equal(mask[1], expected)
    assert mask[[0, 2, 3, 4]].sum() == 0


@pytest.mark.parametrize("view,landmark", [
    ("eth", (330, 250)), ("eth", (300, 60)), ("hotel", (400, 400)), ("hotel", (250, 300)),
    ("zara", (300, 350)), ("zara", (600, 150)), ("students", (200, 400)),
    ("students", (600, 100)),
])
def test_landmark_pixel_lands_in_its_world_cell(view: str, landmark: tuple[int, int]) -> None:
    v = load_scenes()["views"][view]
    window = view_window(view)
    world = _apply(np.array(v["image_to_world"]), np.array(landmark, dtype=np.float64))
    i, j = np.floor(window.world_to_pixel(world)).astype(int)
    assert 0 <= i < 256 and 0 <= j < 256
    u, w = landmark
    # A box around the landmark reaching 0.075-0.14 m in the world: it holds the centre of the
    # window pixel (at most 0.071 m away) and no pixel centre two pixels away (>= 0.15 m).
    hi = np.array(v["image_to_world"])
    m_u = np.linalg.norm(_apply(hi, np.array([u + 1.0, w])) - world)
    m_v = np.linalg.norm(_apply(hi, np.array([u, w + 1.0])) - world)
    ru, rv = int(np.ceil(0.075 / m_u)), int(np.ceil(0.075 / m_v))
    assert max(ru * m_u, rv * m_v) < 0.14
    ann = _annotation([("sidewalk", [[u - ru, w - rv], [u + ru, w - rv], [u + ru, w + rv],
                                     [u - ru, w + rv]])], v["image_size_wh"])
    mask = rasterize_annotation(ann, view, window)
    assert mask[4, j, i] == 1  # indexed [row = v (+y), col = u (+x)]
    rows, cols = np.nonzero(mask[4])
    assert np.abs(rows - j).max() <= 1 and np.abs(cols - i).max() <= 1
    assert mask[:4].sum() == 0


def test_obstacles_clear_walkable_sidewalk_and_drivable() -> None:
    h = np.array([[10.0, 0.0, 0.2], [0.0, 10.0, 0.2], [0.0, 0.0, 1.0]])
    big = [[0, 0], [255, 0], [255, 255], [0, 255]]
    ann = _annotation([("walkable", big), ("sidewalk", big), ("drivable", big),
                       ("vegetation", big),
                       ("non_drivable", [[100, 100], [110, 100], [110, 110], [100, 110]])])
    m = rasterize_annotation(ann, None, Window(0.0, 0.0), world_to_image=h)
    assert m[3, 105, 105] == 1 and m[1, 105, 105] == 1
    assert m[[0, 2, 4], 105, 105].sum() == 0
    assert m[[0, 1, 2, 4], 50, 50].tolist() == [1, 1, 1, 1] and m[3, 50, 50] == 0


def test_polygons_may_extend_past_the_frame_but_nothing_else_does() -> None:
    h = np.array([[10.0, 0.0, -500.2], [0.0, 10.0, -500.2], [0.0, 0.0, 1.0]])
    ann = _annotation([("walkable", [[-30, -30], [100, -30], [100, 100], [-30, 100]]),
                       ("drivable", [[200, 200], [300, 200], [300, 300], [200, 300]])],
                      (720, 576))
    m = rasterize_annotation(ann, None, Window(49.0, 49.0), world_to_image=h)
    # window pixel i -> world 49 + 0.1 i + 0.05 -> image u = i - 10 + 0.3 -> col i - 10
    assert m[0, 5, 5] == 1  # image pixel (-5, -5): outside the frame, inside the polygon
    assert m[0, 50, 50] == 1 and m[0, 111, 111] == 0
    assert m[2, 215, 215] == 1 and m[2, 5, 5] == 0


def test_points_behind_the_camera_are_empty() -> None:
    # w = 1 - x: x > 1 is behind the camera and must not wrap onto the image
    h = np.array([[100.0, 0.0, 100.0], [0.0, 100.0, 100.0], [-1.0, 0.0, 1.0]])
    ann = _annotation([("walkable", [[-700, -500], [1400, -500], [1400, 1100], [-700, 1100]])])
    m = rasterize_annotation(ann, None, Window(-12.8, -12.8), world_to_image=h)
    world_x = Window(-12.8, -12.8).pixel_to_world(np.c_[np.arange(256) + 0.5,
                                                         np.zeros(256)])[:, 0]
    assert m[0][:, world_x > 1.0].sum() == 0
    assert m[0][:, world_x < 0.5].sum() > 0


@pytest.mark.parametrize("k", range(4))
@pytest.mark.parametrize("flip", [False, True])
def test_semantics_rotate_with_the_world(k: int, flip: bool) -> None:
    """Rasterising in the rotated/flipped world == rotating/flipping the rasterised mask."""
    view = "eth"  # a true homography, not just an affine map
    ann = load_annotation(REPO_ROOT / "annotations" / f"{view}.json")
    window = view_window(view)
    h = np.asarray(load_scenes()["views"][view]["world_to_image"], dtype=np.float64)
    size = window.spec.size
    # affine matrix of the symmetry T on window pixel coords, from three points
    src = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    dst = dihedral_pixels(src, k, flip, size)
    t = np.eye(3)
    t[:2, 2] = dst[0]
    t[:2, 0], t[:2, 1] = dst[1] - dst[0], dst[2] - dst[0]
    res = window.spec.resolution
    w2p = np.array([[1 / res, 0, -window.x0 / res], [0, 1 / res, -window.y0 / res], [0, 0, 1]])
    # a point of the moved world sits where T put the original one: H' = H W2P^-1 T^-1 W2P
    h_moved = h @ np.linalg.inv(w2p) @ np.linalg.inv(t) @ w2p
    moved = rasterize_annotation(ann, None, window, world_to_image=h_moved)
    orig = rasterize_annotation(ann, view, window)
    assert orig.sum() > 0
    np.testing.assert_array_equal(moved, dihedral_array(orig, k, flip))


def test_pack_unpack_round_trip() -> None:
    rng = np.random.default_rng(3)
    m = (rng.random((5, 256, 256)) < 0.3).astype(np.uint8)
    packed = pack_mask(m)
    assert packed.shape == (256, 256) and packed.max() < 32
    np.testing.assert_array_equal(unpack_mask(packed), m)


def test_bundle_save_load_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    mask = (rng.random((5, 256, 256)) < 0.4).astype(np.uint8)
    window = Window(-3.3, 7.1)
    b = SceneBundle("s1", "zara", window, list(CLASSES), mask, preview="docs/x.png",
                    annotation="annotations/zara.json")
    d = save_scene_bundle(b, tmp_path / "scenes" / "s1")
    meta = json.loads((d / "scene.json").read_text())
    assert meta["window"] == window.to_dict() and meta["classes"] == list(CLASSES)
    assert meta["mask_sha256"] == b.sha256 and meta["annotation"] == "annotations/zara.json"
    assert (d / meta["mask"]).stat().st_size < 60_000
    b2 = load_scene_bundle(d)
    np.testing.assert_array_equal(b2.mask, mask)
    assert b2.window == window and b2.classes == list(CLASSES)
    assert (b2.scene_id, b2.view, b2.preview) == ("s1", "zara", "docs/x.png")
    assert [x.scene_id for x in list_scene_bundles(tmp_path)] == ["s1"]
    np.testing.assert_array_equal(load_view_mask("zara", tmp_path), mask)
    assert load_view_mask("hotel", tmp_path) is None
    # a tampered mask is refused
    meta["mask_sha256"] = "0" * 64
    (d / "scene.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="sha256"):
        load_scene_bundle(d)


def test_committed_bundles_are_listed_and_up_to_date() -> None:
    bundles = list_scene_bundles(REPO_ROOT / "model_store")
    assert sorted(b.scene_id for b in bundles) == sorted(VIEWS)
    for b in bundles:
        assert b.view == b.scene_id and b.classes == list(CLASSES)
        assert b.window == view_window(b.view)
        assert b.preview == f"docs/scenes/{b.view}.png" and (REPO_ROOT / b.preview).is_file()
        # the committed mask is what the committed annotation rasterises to
        ann = load_annotation(REPO_ROOT / b.annotation)
        np.testing.assert_array_equal(b.mask, rasterize_annotation(ann, b.view, b.window))
        assert b.mask[0].any() and b.mask[4].any()  # every view has walkable ground


def test_committed_masks_hold_the_walkers() -> None:
    """Most ground-truth points of each view fall on walkable or sidewalk pixels."""
    from ssp.data.ethucy import data_dir, load_recording

    scenes = load_scenes()
    root = data_dir()
    for view in VIEWS:
        mask = load_view_mask(view)
        assert mask is not None
        recs = [r for r, v in scenes["recording_view"].items() if v == view]
        pts = np.concatenate([load_recording(root / "trajectories" / f"{r}.txt")[:, 2:4]
                              for r in recs])
        lab = labels_at(mask, view_window(view), pts)
        share = (lab[:, 0] | lab[:, 4]).mean()
        assert share > 0.97, (view, share)
        # and the obstacles really are avoided: far fewer points there than their area share
        assert lab[:, 3].mean() < 0.02


def test_render_map_png_is_a_png_with_y_up() -> None:
    mask = np.zeros((5, 256, 256), np.uint8)
    mask[0, :10, :] = 1  # walkable at the lowest y rows (array row 0 = lowest y)
    b = SceneBundle("t", "eth", Window(0.0, 0.0), list(CLASSES), mask)
    data = render_map_png(b)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (512, 512, 3)
    assert img[-1].max() > 0 and img[-20:].min() > 0  # low y drawn at the bottom
    assert img[:400].max() == 0  # nothing elsewhere


def test_bad_annotations_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown class"):
        rasterize_annotation(_annotation([("road", [[0, 0], [1, 0], [1, 1]])]), None,
                             Window(0, 0), world_to_image=np.eye(3))
    with pytest.raises(ValueError, match="3"):
        rasterize_annotation(_annotation([("walkable", [[0, 0], [1, 0]])]), None,
                             Window(0, 0), world_to_image=np.eye(3))
    bad = _annotation([])
    bad["classes"] = ["walkable"]
    with pytest.raises(ValueError, match="classes"):
        rasterize_annotation(bad, None, Window(0, 0), world_to_image=np.eye(3))
