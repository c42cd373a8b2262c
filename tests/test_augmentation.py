"""Augmentation consistency: transform tracks then rasterise/encode == rasterise/encode then
transform the maps and fields."""

import numpy as np
import pytest

from ssp.core.geometry import dihedral_array, dihedral_pixels
from ssp.models.ssp.fields import ASSOCIATION, LOCALIZATION, dihedral_field, encode_targets
from ssp.models.ssp.raster import rasterize


@pytest.mark.parametrize("k", range(4))
@pytest.mark.parametrize("flip", [False, True])
def test_maps_and_fields_commute_with_symmetries(k: int, flip: bool) -> None:
    rng = np.random.default_rng(7 + k)
    px = rng.uniform(5, 251, (12, 20, 2))
    px[rng.random((12, 20)) < 0.1] = np.nan
    moved = dihedral_pixels(px, k, flip, 256)
    np.testing.assert_array_equal(rasterize(moved[:, :8]),
                                  dihedral_array(rasterize(px[:, :8]), k, flip))
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    loc2, assoc2 = encode_targets(moved[:, 7] / 4, moved[:, 8:] / 4)
    np.testing.assert_allclose(loc2, dihedral_field(loc, k, flip, LOCALIZATION), atol=1e-5)
    np.testing.assert_allclose(assoc2, dihedral_field(assoc, k, flip, ASSOCIATION), atol=1e-5)


def test_training_sample_semantics_rotate_with_maps() -> None:
    from ssp.data.windows import windows_for_split
    from ssp.models.ssp.train import make_sample

    w = windows_for_split("zara1", "val", protocol=True)[0]
    sem = np.zeros((5, 256, 256), np.uint8)
    sem[0, 10:20, 200:230] = 1  # an asymmetric patch
    s0 = make_sample(w, {w.view: sem})
    s1 = make_sample(w, {w.view: sem}, k=1, flip=True)
    np.testing.assert_array_equal(s1.semantics, dihedral_array(s0.semantics, 1, True))
    np.testing.assert_array_equal(s1.occupancy, dihedral_array(s0.occupancy, 1, True))
    expected = dihedral_field(s0.loc, 1, True, LOCALIZATION)
    # which cells are claimed commutes exactly; a cell exactly equidistant from two agents may
    # go to either of them (ties are broken by agent order), so allow a handful of such cells
    np.testing.assert_array_equal(s1.loc[:, 2], expected[:, 2])
    same = np.isclose(s1.loc, expected, atol=1e-5).all(1)
    assert (~same).sum() <= 4
