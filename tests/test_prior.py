"""The constant-velocity prior (ssp.models.ssp.prior) against a brute-force loop over the cells
that follows :func:`cv_prior`'s docstring step by step, on random fields with many collisions,
cells leaving every edge and values on exact boundaries; known values of :func:`prior_logit`
and :func:`cell_centres`; and the device the outputs are made on (the meta device: a tensor
made without the input's device lands on the CPU and mixing it with meta tensors raises)."""

from __future__ import annotations

import math

import pytest
import torch

from ssp.models.ssp.prior import at_base_cell, cell_centres, cv_prior, prior_logit


def _cv_prior_loop(prev: torch.Tensor, flow: torch.Tensor, delta: torch.Tensor | None,
                   radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference for :func:`cv_prior`, one cell at a time (float64, the same arithmetic).

    Step 1: cell ``n`` at ``P = centre(n) + off(n)`` moves by ``s = floor(P + m) - floor(P)``
    (``m = flow + delta``) to the slot ``n + s`` if that is on the grid, with the vector
    ``off(n) + m - s``, its confidence and its flow; per slot the highest ``p - 0.01 |vector|^2``
    wins, an exact tie to the higher cell index. Step 2: each cell takes, among the slots of
    its 3x3 neighbourhood (row-major; the first wins a tie) that hold a cell, the one whose
    target ``Q = centre(slot) + vector`` has the highest ``p - 0.01 |Q - centre|^2`` within
    Manhattan distance ``radius``; cells with none are all zeros."""
    b, _, h, w = prev.shape
    move = flow if delta is None else flow + delta
    out = torch.zeros(b, 3, h, w, dtype=torch.float64)
    out_flow = torch.zeros(b, 2, h, w, dtype=torch.float64)
    for i in range(b):
        slots: dict[tuple[int, int], tuple[float, int, float, float, float, float, float]] = {}
        for r in range(h):
            for c in range(w):
                ox, oy, p = (float(v) for v in prev[i, :, r, c])
                mx, my = float(move[i, 0, r, c]), float(move[i, 1, r, c])
                px, py = (c + 0.5) + ox, (r + 0.5) + oy
                sx = math.floor(px + mx) - math.floor(px)
                sy = math.floor(py + my) - math.floor(py)
                dc, dr = c + sx, r + sy
                if not (0 <= dc < w and 0 <= dr < h):
                    continue
                vx, vy = ox + mx - sx, oy + my - sy
                score = p - 0.01 * (vx * vx + vy * vy)
                cand = (score, r * w + c, vx, vy, p,
                        float(flow[i, 0, r, c]), float(flow[i, 1, r, c]))
                if (dr, dc) not in slots or cand[:2] >= slots[(dr, dc)][:2]:
                    slots[(dr, dc)] = cand
        for r in range(h):
            for c in range(w):
                best = None
                for rr in (r - 1, r, r + 1):
                    for cc in (c - 1, c, c + 1):
                        if (rr, cc) not in slots:
                            continue
                        _, _, vx, vy, p, fx, fy = slots[(rr, cc)]
                        ddx = ((cc + 0.5) + vx) - (c + 0.5)
                        ddy = ((rr + 0.5) + vy) - (r + 0.5)
                        if abs(ddx) + abs(ddy) > radius:
                            continue
                        sc = p - 0.01 * (ddx * ddx + ddy * ddy)
                        if best is None or sc > best[0]:
                            best = (sc, ddx, ddy, p, fx, fy)
                if best is not None:
                    out[i, :, r, c] = torch.tensor(best[1:4], dtype=torch.float64)
                    out_flow[i, :, r, c] = torch.tensor(best[4:6], dtype=torch.float64)
    return out, out_flow


def _random_fields(seed: int, b: int, h: int, w: int) -> tuple[torch.Tensor, ...]:
    """Fields of quarter-cell values (exact in binary: exact ties and distances of exactly
    2.5 happen), a third of the cells empty (all zeros, as the encoder leaves them), flows up
    to 2.5 cells a step so that cells collide and leave the grid on every side."""
    g = torch.Generator().manual_seed(seed)

    def q(lo: int, hi: int, *shape: int) -> torch.Tensor:
        return torch.randint(lo, hi + 1, shape, generator=g).double() / 4.0

    prev = torch.cat([q(-4, 4, b, 2, h, w), q(1, 4, b, 1, h, w)], dim=1)
    flow = q(-10, 10, b, 2, h, w)
    delta = q(-2, 2, b, 2, h, w)
    empty = (torch.rand(b, 1, h, w, generator=g) < 1 / 3).double()
    prev = prev * (1 - empty)
    flow = flow * (1 - empty)
    return prev, flow, delta


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cv_prior_matches_a_brute_force_loop(seed: int) -> None:
    """A batch of three on a non-square grid (the batch items must not mix, rows must not
    wrap), with and without a velocity change, at the claim radius 2.5 and 1.5."""
    prev, flow, delta = _random_fields(seed, 3, 6, 9)
    for d, radius in ((None, 2.5), (delta, 2.5), (delta, 1.5)):
        want, want_flow = _cv_prior_loop(prev, flow, d, radius)
        got, got_flow = cv_prior(prev, flow, d, claim_radius=radius)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
        torch.testing.assert_close(got_flow, want_flow, rtol=0, atol=1e-12)
        got2, got_flow2 = cv_prior(prev, flow, d, cell_centres(prev), radius)
        assert torch.equal(got2, got) and torch.equal(got_flow2, got_flow)


def test_cv_prior_keeps_an_agent_that_leaves_over_an_edge_on_its_last_cells() -> None:
    """One agent per edge, each moving out by 1.75 cells from 0.25 cells inside: its cells that
    land on the grid's outermost row or column (the cells within 2.5 of its new position) stay,
    the ones landing past the edge are dropped; the agent moving down from the last row lands
    on slots past the end of the flattened grid (never an index error)."""
    h = w = 8
    agents = [((0.25, 4.5), (-1.75, 0.0)), ((7.75, 4.5), (1.75, 0.0)),
              ((4.5, 0.25), (0.0, -1.75)), ((4.5, 7.75), (0.0, 1.75))]
    for (ax, ay), (vx, vy) in agents:
        prev = torch.zeros(1, 3, h, w, dtype=torch.float64)
        flow = torch.zeros(1, 2, h, w, dtype=torch.float64)
        for r in range(h):
            for c in range(w):
                dx, dy = ax - (c + 0.5), ay - (r + 0.5)
                if abs(dx) + abs(dy) <= 2.5:
                    prev[0, :, r, c] = torch.tensor([dx, dy, 1.0], dtype=torch.float64)
                    flow[0, :, r, c] = torch.tensor([vx, vy], dtype=torch.float64)
        got, got_flow = cv_prior(prev, flow)
        want, want_flow = _cv_prior_loop(prev, flow, None, 2.5)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
        torch.testing.assert_close(got_flow, want_flow, rtol=0, atol=1e-12)
        qx, qy = ax + vx, ay + vy  # 1.5 cells past the edge
        on = torch.nonzero(got[0, 2] > 0.5)
        assert len(on) == 1  # the one cell within 2.5: the nearest of the outermost line
        r, c = (int(v) for v in on[0])
        assert abs(c + 0.5 - qx) + abs(r + 0.5 - qy) == 2.0
        torch.testing.assert_close(got[0, 0:2, r, c],
                                   torch.tensor([qx - c - 0.5, qy - r - 0.5], dtype=torch.float64))


def test_prior_logit_known_values() -> None:
    p = torch.tensor([0.0, 0.25, 0.5, 1.0])
    assert torch.equal(prior_logit(p), torch.tensor([-4.0, -2.0, 0.0, 4.0]))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cell_centres_values_shapes_and_dtype(dtype: torch.dtype) -> None:
    xs, ys = cell_centres(torch.zeros(2, 3, 4, 6, dtype=dtype))
    assert xs.shape == (1, 1, 6) and ys.shape == (1, 4, 1)
    assert xs.dtype == dtype and ys.dtype == dtype
    assert xs.flatten().tolist() == [0.5, 1.5, 2.5, 3.5, 4.5, 5.5]
    assert ys.flatten().tolist() == [0.5, 1.5, 2.5, 3.5]


def test_prior_outputs_are_made_on_the_inputs_device() -> None:
    """On the meta device (shapes only): every tensor made inside follows the input's device
    (a CUDA field must not meet CPU tensors), and the outputs keep the input's dtype."""
    prev = torch.zeros(2, 3, 6, 7, dtype=torch.float64, device="meta")
    flow = torch.zeros(2, 2, 6, 7, dtype=torch.float64, device="meta")
    xs, ys = cell_centres(prev)
    assert xs.device.type == "meta" and ys.device.type == "meta"
    prior, next_flow = cv_prior(prev, flow, flow)
    assert prior.device.type == "meta" and next_flow.device.type == "meta"
    assert prior.shape == (2, 3, 6, 7) and next_flow.shape == (2, 2, 6, 7)
    assert prior.dtype == torch.float64 and next_flow.dtype == torch.float64
    assert at_base_cell(prev, prev).device.type == "meta"
