"""The compact canvas of the field-mode peaks (ssp.models.ssp.decoder.canvas) against the
full-image reference of test_decoder, on votes placed where the canvas layout has its edges:
footprints on the image's first and last pixel rows and columns (weight partly dropped),
agents leaving the image at the bottom of one step and entering at the top of the next
(adjacent runs of the stacked canvas), agents on the column bands' edges, low thresholds (peaks
on the borders) and every NMS radius and blur of the configurations tried."""

from __future__ import annotations

import numpy as np
import pytest
from test_decoder import reference_peaks

from ssp.models.ssp.decoder import DecoderConfig, find_all_peaks

G, STRIDE, SIZE = 64, 4, 256


def _edge_fields(seed: int, n_agents: int) -> np.ndarray:
    """``[12, 3, 64, 64]`` localization fields: per step a few votes whose footprints start at
    pixel -1, 0, 1, 253, 254 or 255 in x or y (the rest inside), plus ``n_agents`` random
    votes; confidences 0.3-1."""
    rng = np.random.default_rng(seed)
    loc = np.zeros((12, 3, G, G), np.float32)
    edge_px = np.array([-0.4, 0.3, 0.6, 1.2, 1.7, 253.4, 254.2, 254.9, 255.5, 256.3])
    for t in range(12):
        pts = [rng.uniform(2, 254, 2) for _ in range(n_agents)]
        for _ in range(6):
            p = rng.uniform(2, 254, 2)
            p[rng.integers(2)] = rng.choice(edge_px)
            pts.append(p)
        if t % 2 == 0:  # leaving at the bottom ...
            pts.append(np.array([rng.uniform(2, 254), 255.6]))
        else:  # ... entering at the top of the next step's strip
            pts.append(np.array([rng.uniform(2, 254), 0.4]))
        for band_edge in (64.0, 65.5, 129.0, 130.7, 194.2):  # the 4 column bands' edges
            if rng.random() < 0.5:
                pts.append(np.array([band_edge, rng.uniform(2, 254)]))
        for u, v in pts:
            c, r = int(np.clip(u // STRIDE, 0, G - 1)), int(np.clip(v // STRIDE, 0, G - 1))
            loc[t, 0, r, c] = u / STRIDE - (c + 0.5)
            loc[t, 1, r, c] = v / STRIDE - (r + 0.5)
            loc[t, 2, r, c] = rng.uniform(0.3, 1.0)
    return loc


@pytest.mark.parametrize("seed,n_agents", [(0, 3), (1, 10), (2, 40)])
@pytest.mark.parametrize("cfg", [DecoderConfig(peak_threshold=1e-3),
                                 DecoderConfig(sigma_px=0.7, nms_radius_px=1,
                                               peak_threshold=1e-3),
                                 DecoderConfig(sigma_px=1.6, nms_radius_px=3,
                                               peak_threshold=1e-3),
                                 DecoderConfig(nms_radius_px=4, peak_threshold=1e-3)])
def test_canvas_peaks_match_the_full_image_at_the_layouts_edges(cfg: DecoderConfig, seed: int,
                                                                 n_agents: int) -> None:
    loc = _edge_fields(seed, n_agents)
    peaks = find_all_peaks(loc, cfg=cfg)
    got = np.concatenate([peaks.step[:, None], peaks.pos], 1)
    ref = reference_peaks(loc, cfg)
    assert len(ref) > 12
    assert len(got) == len(ref)
    got, ref = (a[np.lexsort((a[:, 1], a[:, 2], a[:, 0]))] for a in (got, ref))
    np.testing.assert_array_equal(got[:, 0], ref[:, 0])
    np.testing.assert_allclose(got[:, 1:], ref[:, 1:], atol=1e-4)
    assert peaks.pos.dtype == np.float64 and peaks.step.dtype == np.intp


def test_no_votes_no_peaks() -> None:
    peaks = find_all_peaks(np.zeros((3, 3, G, G), np.float32))
    assert peaks.pos.shape == (0, 2) and peaks.step.shape == (0,)
    assert peaks.count().tolist() == [0, 0, 0]
