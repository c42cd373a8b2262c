"""Field decoder: localization + association fields -> one trajectory per observed agent.

Modules, in the order they build on each other: :mod:`.config` (thresholds, result),
:mod:`.workspace` (reused buffers), :mod:`.hmap` (votes, H map, peaks of one step),
:mod:`.canvas` (H maps of all steps on one canvas), :mod:`.peaks` (peaks of every step, ED
mode, nearest-peak buckets), :mod:`.association` (association look-up tables) and
:mod:`.decode` (chaining the steps).

Per future step t (paper III.B):

1. **Votes.** Every cell with ``p > vote_threshold`` votes for ``centre + (dx, dy)``.
2. **H map** (Eq. 1). ``H = sum p N(mu, sigma^2 I)`` on the 256x256 pixel grid, computed as a
   bilinear scatter of the votes followed by a Gaussian blur (the same sum, in O(pixels)).
   Scatter weight falling outside the image is dropped; H itself is evaluated on the image plus
   a one-pixel border (the blur's tail), which the sub-pixel fit of edge peaks uses.
3. **Peaks.** Image pixels with ``H > peak_threshold`` that equal the max of their
   ``(2r+1)^2`` neighbourhood (2-D non-maximum suppression), refined to sub-pixel by fitting a
   Gaussian through the 3x3 neighbourhood (a parabola to ``log H`` per axis: exact for one
   Gaussian, < 0.04 px for a blurred bilinear splat, and it only looks 1 px away, so close
   neighbours do not bias it). A refined peak lies within 0.5 px of its pixel's centre, so
   always in ``[0, size]``. Peaks of one step closer than 1/1024 px (NMS plateaus) are one.
4. **Association.** For each agent, known at ``P_{t-1}``, look at the association cells around
   it (Manhattan radius d0 around its cell, in :func:`ssp.models.ssp.fields.diamond_offsets`
   order), keep
   the valid ones (``p > assoc_threshold`` and finite vectors) and take the one whose ``t-1``
   vector lands closest to ``P_{t-1}`` (first in that order on ties); its ``t`` vector gives
   the estimate ``E``. The agent takes the nearest peak to ``E`` (ties: the lowest index in
   :attr:`Peaks.pos` order) if it is within ``gate_px``; when two agents claim the same peak
   the closer one wins (ties: the lower agent index) and the other keeps ``E`` (flagged
   "unmatched"). With ``gate_px <= 0`` every agent follows its estimate and H and its
   peaks are not computed (``n_peaks`` is 0). An agent with no valid association cell is
   "lost" from that step on (and continued at constant velocity, so callers always get
   numbers; the service answers lost agents with its own fallback).

Mode ``"ed"`` is the paper's ED baseline: no H; candidates are the 3x3 local maxima of the
localization confidence, each placed at its own (highest-confidence) vote; candidates placed
outside the window ``[0, size]^2`` are dropped.

Speed (``bench/bench_decoder.py``; ``tests/test_decoder.py`` checks every shortcut below
against a plain per-step / per-agent reference):

* The H maps of all steps are computed by a few whole-array OpenCV / numpy calls on one
  compact canvas that holds, per step (or per column band of a step, when that is smaller),
  only the rows and columns within a margin of a vote, with margins wide enough that H, NMS
  and the sub-pixel fit are exactly those of the full image (:mod:`.canvas`).
* Large work arrays are per-thread buffers reused across calls (fresh ones cost page faults).
* Association cells come from per-step tables of where each valid cell's t-1 vector lands
  (``inf`` where invalid) on a padded grid, so an agent's 13 candidate cells are 13 lookups.
* Nearest-peak queries use a bucket grid (buckets at least ``gate_px`` wide, so the 3x3
  buckets around ``E`` hold every peak within the gate; depth = the fullest bucket of this
  decode), and peaks are numbered so that a query's candidates are visited in increasing
  index: ``argmin``'s first hit is the documented tie rule.
* Only the chaining over steps is a Python loop (t depends on t-1), vectorised over agents.
"""

from .config import STATUS_LOST, STATUS_OK, DecoderConfig, DecodeResult
from .decode import decode
from .hmap import accumulate_h, blur_radius, find_peaks, refine_offsets
from .peaks import Peaks, find_all_peaks

__all__ = ["STATUS_LOST", "STATUS_OK", "DecodeResult", "DecoderConfig", "Peaks", "accumulate_h",
           "blur_radius", "decode", "find_all_peaks", "find_peaks", "refine_offsets"]
