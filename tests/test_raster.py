"""Rasteriser against the brute-force reference."""

import warnings

import numpy as np
import pytest

from ssp.core.geometry import RasterSpec
from ssp.models.ssp.raster import diamond_kernel, rasterize, rasterize_reference


def test_diamond_has_manhattan_radius_10() -> None:
    k = diamond_kernel(10)
    assert k.shape == (21, 21)
    assert k.sum() == 2 * 10 * 11 + 1  # 221 pixels
    assert k[10, 0] == 1 and k[0, 10] == 1 and k[0, 0] == 0 and k[5, 5] == 1 and k[4, 4] == 0


def test_single_agent_known_pixels() -> None:
    m = rasterize(np.array([[[100.7, 50.2]]]))
    assert m.shape == (1, 256, 256) and m.dtype == np.uint8
    assert m.sum() == 221
    assert m[0, 50, 100] == 1 and m[0, 50, 110] == 1 and m[0, 50, 111] == 0
    assert m[0, 60, 100] == 1 and m[0, 61, 100] == 0 and m[0, 55, 105] == 1


def test_matches_brute_force_reference_with_gaps_and_edges() -> None:
    rng = np.random.default_rng(0)
    tracks = rng.uniform(-15, 271, (40, 8, 2))  # some agents off the window, partly drawn
    tracks[rng.random((40, 8)) < 0.2] = np.nan
    np.testing.assert_array_equal(rasterize(tracks), rasterize_reference(tracks))


def test_other_spec_and_empty_input() -> None:
    spec = RasterSpec(size=64, resolution=0.1, field_stride=4, diamond_radius=3)
    rng = np.random.default_rng(2)
    tracks = rng.uniform(-2, 66, (7, 3, 2))
    np.testing.assert_array_equal(rasterize(tracks, spec), rasterize_reference(tracks, spec))
    assert rasterize(np.zeros((0, 8, 2))).shape == (8, 256, 256)
    assert rasterize(np.zeros((0, 8, 2))).sum() == 0


def test_tracks_of_the_wrong_shape_are_refused_naming_the_shape() -> None:
    """[N, T, 3] (three coordinates) and [N, 2] (no step axis) are both refused, each with the
    expected and the given shape in the message (the check is `ndim != 3 or last != 2`)."""

    with pytest.raises(ValueError, match=r"must be \[N, T, 2\], got \(2, 3, 3\)"):
        rasterize(np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match=r"must be \[N, T, 2\], got \(5, 2\)"):
        rasterize(np.zeros((5, 2)))


def test_absent_and_non_finite_points_draw_nothing_and_warn_nothing() -> None:
    """NaN (absent) and infinite coordinates, alone or in one coordinate only, draw nothing and
    raise no floating-point warning (the service turns warnings into log lines per request)."""
    tracks = np.array([[[np.nan, 50.0], [50.0, np.nan], [np.inf, 50.0], [np.nan, np.nan]],
                       [[-np.inf, -np.inf], [40.0, 40.0], [1e30, 30.0], [30.0, -1e30]]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = rasterize(tracks)
    assert m.shape == (4, 256, 256)
    assert [int(m[t].sum()) for t in range(4)] == [0, 221, 0, 0]
    np.testing.assert_array_equal(m, rasterize_reference(tracks))
