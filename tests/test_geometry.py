"""Raster geometry: exact world <-> pixel <-> cell transforms and square symmetries."""

import numpy as np
import pytest

from ssp.geometry import (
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
