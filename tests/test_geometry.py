"""Raster geometry: exact world <-> pixel <-> cell transforms and square symmetries."""

import numpy as np
import pytest

from ssp.core.geometry import (
    DEFAULT_SPEC,
    RasterSpec,
    Window,
    dihedral_array,
    dihedral_pixels,
    dihedral_vectors,
)


def test_spec_derived_sizes() -> None:
    assert DEFAULT_SPEC.field_size == 64
    assert DEFAULT_SPEC.extent_m == pytest.approx(25.6)
    assert DEFAULT_SPEC.cell_m == pytest.approx(0.4)
    assert RasterSpec.from_dict(DEFAULT_SPEC.to_dict()) == DEFAULT_SPEC
    with pytest.raises(ValueError):
        RasterSpec(size=250, field_stride=4)


def test_round_trips_and_known_values() -> None:
    w = Window(-3.0, 2.0)
    rng = np.random.default_rng(1)
    xy = rng.uniform(-50, 50, (100, 2))
    np.testing.assert_allclose(w.pixel_to_world(w.world_to_pixel(xy)), xy, atol=1e-9)
    np.testing.assert_allclose(w.cell_to_world(w.world_to_cell(xy)), xy, atol=1e-9)
    # the origin corner is pixel (0, 0); 1 m is 10 px and 2.5 cells
    np.testing.assert_allclose(w.world_to_pixel([-3.0, 2.0]), [0.0, 0.0])
    np.testing.assert_allclose(w.world_to_pixel([-2.0, 4.0]), [10.0, 20.0])
    np.testing.assert_allclose(w.world_to_cell([-2.0, 4.0]), [2.5, 5.0])
    np.testing.assert_allclose(Window.centered((1.0, 1.0)).center, [1.0, 1.0])


def test_contains_and_covering() -> None:
    pts = np.array([[0.0, 0.0], [10.0, 5.0], [np.nan, np.nan]])
    w = Window.covering(pts)
    np.testing.assert_allclose(w.center, [5.0, 2.5])
    assert w.contains(pts[:2]).all()
    assert not w.contains(np.array([[5.0, 16.0]]))[0]
    assert not w.contains(pts[2:])[0]


@pytest.mark.parametrize("k", range(4))
@pytest.mark.parametrize("flip", [False, True])
def test_dihedral_points_match_arrays(k: int, flip: bool) -> None:
    """Moving a marked pixel with dihedral_pixels lands where dihedral_array moves it."""
    size = 16
    rng = np.random.default_rng(k + 10 * flip)
    for _ in range(10):
        col, row = rng.integers(0, size, 2)
        a = np.zeros((size, size))
        a[row, col] = 1
        b = dihedral_array(a, k, flip)
        centre = np.array([col + 0.5, row + 0.5])
        moved = dihedral_pixels(centre, k, flip, size)
        r2, c2 = np.argwhere(b == 1)[0]
        np.testing.assert_allclose(moved, [c2 + 0.5, r2 + 0.5])


def test_dihedral_vectors_are_the_linear_part() -> None:
    p, q = np.array([3.0, 4.0]), np.array([7.5, 1.25])
    for k in range(4):
        for flip in (False, True):
            d = dihedral_pixels(q, k, flip, 256) - dihedral_pixels(p, k, flip, 256)
            np.testing.assert_allclose(d, dihedral_vectors(q - p, k, flip))


SMALL = RasterSpec(size=64, resolution=0.05, field_stride=4, diamond_radius=3)  # 3.2 m


def test_spec_rejects_a_size_that_is_not_a_multiple_of_the_stride_with_a_reason() -> None:
    with pytest.raises(ValueError, match="^size must be a multiple of field_stride$"):
        RasterSpec(size=66, field_stride=4)


def test_windows_keep_their_spec_and_round_trip_through_dicts() -> None:
    w = Window.centered((1.0, -2.0), SMALL)
    assert w.spec == SMALL and (w.x0, w.y0) == (1.0 - 1.6, -2.0 - 1.6)
    assert Window.from_dict(w.to_dict()) == w
    assert Window.from_dict({"x0": 3, "y0": -4, "spec": SMALL.to_dict()}) == Window(3.0, -4.0,
                                                                                      SMALL)


def test_covering_centres_on_the_bounding_box_per_axis() -> None:
    w = Window.covering(np.array([[2.0, -3.0], [10.0, 5.0], [4.0, 0.0]]), SMALL)
    np.testing.assert_allclose(w.center, [6.0, 1.0])
    assert w.spec == SMALL
    one = Window.covering(np.array([[7.5, -1.25]]))  # a single point is its own centre
    np.testing.assert_allclose(one.center, [7.5, -1.25])
    # no finite point: centred on the origin, still with the spec asked for
    none = Window.covering(np.full((3, 2), np.nan), SMALL)
    assert none.spec == SMALL and (none.x0, none.y0) == (-1.6, -1.6)
    # float32 input is centred in float64: (2^24 + 2^24 + 2) / 2 is not representable in float32
    big = np.array([[2.0 ** 24, 0.0], [2.0 ** 24 + 2.0, 0.0]], dtype=np.float32)
    assert Window.covering(big).center[0] == 2.0 ** 24 + 1.0


def test_pixel_and_cell_to_world_are_float64_for_float32_input() -> None:
    w = Window(-3.0, 2.0, RasterSpec(size=63, resolution=0.1, field_stride=3))
    uv = np.array([[123.456, 7.89]], dtype=np.float32)
    np.testing.assert_array_equal(w.pixel_to_world(uv), uv.astype(np.float64) * 0.1 + [-3.0, 2.0])
    np.testing.assert_array_equal(w.cell_to_world(uv),
                                  uv.astype(np.float64) * 3 * 0.1 + [-3.0, 2.0])


def test_contains_edges_margins_and_shapes() -> None:
    w = Window(0.0, 0.0)  # 25.6 m, edges exact in binary: [0, 25.6)
    pts = np.array([[0.0, 5.0], [25.6, 5.0], [5.0, 25.6], [0.5, 5.0], [25.0, 5.0]])
    np.testing.assert_array_equal(w.contains(pts), [True, False, False, True, True])
    np.testing.assert_array_equal(w.contains(pts, margin_m=1.0), [False] * 5)
    np.testing.assert_array_equal(w.contains(np.array([[1.0, 1.0], [24.5, 24.5]]), 1.0),
                                  [True, True])
    tracks = np.array([[[1.0, 1.0], [2.0, 2.0], [30.0, 1.0]],
                       [[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]])  # [2 agents, 3 steps, 2]
    np.testing.assert_array_equal(w.contains(tracks), [[True, True, False], [True, True, True]])


@pytest.mark.parametrize("k,same_as", [(4, 0), (5, 1), (6, 2), (-1, 3), (7, 3)])
def test_dihedral_turns_count_modulo_4(k: int, same_as: int) -> None:
    uv = np.array([[3.5, 1.25], [0.0, 9.0]])
    for flip in (False, True):
        np.testing.assert_array_equal(dihedral_pixels(uv, k, flip, 16),
                                      dihedral_pixels(uv, same_as, flip, 16))
        np.testing.assert_array_equal(dihedral_vectors(uv, k, flip),
                                      dihedral_vectors(uv, same_as, flip))
        a = np.arange(12.0).reshape(3, 4)
        np.testing.assert_array_equal(dihedral_array(a, k, flip), dihedral_array(a, same_as, flip))


def test_dihedral_transforms_leave_their_input_alone_and_work_in_float() -> None:
    uv = np.array([[3.0, 4.0]])
    d = np.array([[1.5, -2.0]])
    dihedral_pixels(uv, 1, True, 16)
    dihedral_vectors(d, 1, True)
    np.testing.assert_array_equal(uv, [[3.0, 4.0]])
    np.testing.assert_array_equal(d, [[1.5, -2.0]])
    # integer pixels, fractional window size: the mirror is not truncated to an integer
    np.testing.assert_array_equal(dihedral_pixels(np.array([3, 4]), 0, True, 7.5), [4.5, 4.0])
    np.testing.assert_array_equal(dihedral_pixels(np.array([3, 4]), 1, False, 7.5), [4.0, 4.5])
    for k in range(4):
        assert dihedral_pixels(np.array([3, 4]), k, False, 8).dtype == np.float64
        assert dihedral_vectors(np.array([3, 4]), k, True).dtype == np.float64


def test_single_points_and_batches_convert_alike_both_ways() -> None:
    """A single point ``[2]`` (the general path) and batches ``[N, 2]``, ``[N, T, 2]`` (the
    per-axis path) give the same known values: 1 m is 10 px from the origin corner."""
    w = Window(-3.0, 2.0)
    np.testing.assert_allclose(w.pixel_to_world([10.0, 20.0]), [-2.0, 4.0])
    np.testing.assert_allclose(w.pixel_to_world([0.0, 0.0]), [-3.0, 2.0])
    np.testing.assert_allclose(w.cell_to_world([2.5, 5.0]), [-2.0, 4.0])
    uv = np.array([[[10.0, 20.0], [0.0, 0.0]], [[-30.0, 5.0], [1.0, 2.0]], [[0.5, 0.5], [7, 8]]])
    xy = uv * 0.1 + [-3.0, 2.0]
    np.testing.assert_allclose(w.pixel_to_world(uv), xy)
    np.testing.assert_allclose(w.world_to_pixel(xy), uv, atol=1e-12)
    for a, b in zip(uv.reshape(-1, 2), xy.reshape(-1, 2), strict=True):
        np.testing.assert_allclose(w.pixel_to_world(a), b)
        np.testing.assert_allclose(w.world_to_pixel(b), a, atol=1e-12)


@pytest.mark.parametrize("shape", [(4, 3), (2, 3), (3, 2, 3)])
def test_points_with_three_coordinates_are_refused_not_half_converted(shape) -> None:
    w = Window(-3.0, 2.0)
    with pytest.raises(ValueError, match="broadcast"):
        w.world_to_pixel(np.ones(shape))
    with pytest.raises(ValueError, match="broadcast"):
        w.pixel_to_world(np.ones(shape))
