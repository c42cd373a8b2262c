"""The requests ``make image-test`` sends to the image and to the checkout's server, and the
comparison of their answers (:func:`compare`, to :data:`TOL_M`).

* ``POST /predict`` of four scenes: the README's agents in the ``eth`` scene's frame, a crowd of
  24 walkers and a pair without a scene (any metric frame), one agent of a single position;
* ``POST /v2/models/ssp-all/infer`` with binary tensors in and out (Triton's HTTP client);
* ``ModelInfer`` over gRPC (Triton's gRPC client), the image's only: compared with its /v2 answer.
"""

from __future__ import annotations

import httpx
import numpy as np
import tritonclient.grpc as tg
import tritonclient.http as th

TOL_M = 1e-4  # positions (m) and covariances (m^2) of the two servers
MODEL = "ssp-all"
README_AGENTS = [  # the README's request: agents 2, 3, 4 of biwi_eth.txt, frames 850-920
    {"id": "2", "positions": [[8.73, 6.34], [7.94, 6.5], [7.17, 6.62], [6.47, 6.68],
                              [5.86, 6.82], [5.24, 6.98], [4.87, 7.16], [4.51, 7.58]]},
    {"id": "3", "positions": [[11.03, 6.84], [10.21, 6.81], [9.36, 6.85], [8.59, 6.85],
                              [7.78, 6.84], [6.96, 6.84], [6.29, 7.0], [5.62, 7.1]]},
    {"id": "4", "positions": [[-1.32, 5.11], [-0.33, 5.06], [0.76, 5.0], [1.76, 4.89],
                              [2.81, 4.83], [3.8, 4.77], [4.97, 4.69], [5.97, 4.7]]},
]


def walkers(n: int, seed: int, spread_m: float = 8.0) -> np.ndarray:
    """``[n, 8, 2]`` float32: people walking about 1.3 m/s in random directions, with noise."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(-spread_m, spread_m, (n, 1, 2))
    angle = rng.uniform(0, 2 * np.pi, (n, 1))
    vel = 0.52 * np.stack([np.cos(angle), np.sin(angle)], -1)  # m per 0.4 s step
    steps = np.arange(8)[None, :, None]
    return (start + steps * vel + rng.normal(0, 0.03, (n, 8, 2))).astype(np.float32)


def agents_of(tracks: np.ndarray, prefix: str) -> list[dict]:
    return [{"id": f"{prefix}{i}", "positions": t.round(3).tolist()}
            for i, t in enumerate(tracks)]


def predict_body() -> dict:
    return {"model": MODEL, "scenes": [
        {"scene_id": "eth", "agents": README_AGENTS + [{"id": "new", "positions": [[2, 3]]}]},
        {"agents": agents_of(walkers(24, seed=1), "crowd-")},
        {"agents": agents_of(walkers(2, seed=2, spread_m=1.0), "pair-")},
        {"agents": [{"id": 7, "positions": [[0.5, 0.5]]}]},
    ]}


def predict(base: str, headers: dict[str, str]) -> dict:
    r = httpx.post(base + "/predict", json=predict_body(), headers=headers, timeout=60)
    if r.status_code != 200:
        raise AssertionError(f"{base}/predict: {r.status_code} {r.text[:500]}")
    return r.json()


def predict_arrays(answer: dict) -> dict[str, np.ndarray]:
    """The answer's numbers by name (every agent of every scene, in order); ids must match."""
    agents = [a for s in answer["scenes"] for a in s["agents"]]
    return {"positions": np.array([a["positions"] for a in agents], np.float64),
            "covariance": np.array([a["covariance"] for a in agents], np.float64),
            "confidence": np.array([a["confidence"] for a in agents], np.float64),
            "ids": np.array([str(a["id"]) + "/" + a["source"] for a in agents])}


def v2_tensors() -> np.ndarray:
    return walkers(16, seed=3)


def v2_binary_infer(host_port: str, headers: dict[str, str]) -> dict[str, np.ndarray]:
    """The default outputs of ``ssp-all`` for :func:`v2_tensors`, binary in and out (the
    client asks for ``binary_data_output`` when it names no output)."""
    c = th.InferenceServerClient(host_port, network_timeout=60.0)
    pos = v2_tensors()
    inp = th.InferInput("positions", list(pos.shape), "FP32")
    inp.set_data_from_numpy(pos, binary_data=True)
    res = c.infer(MODEL, [inp], headers=dict(headers))
    outputs = res.get_response()["outputs"]
    if not outputs or not all(o.get("parameters", {}).get("binary_data_size") for o in outputs):
        raise AssertionError(f"/v2 infer: outputs {outputs} not all binary")
    return {o["name"]: res.as_numpy(o["name"]) for o in outputs}


def grpc_infer(target: str, headers: dict[str, str]) -> dict[str, np.ndarray]:
    c = tg.InferenceServerClient(target)
    h = {k.lower(): v for k, v in headers.items()}  # gRPC metadata keys are lower case
    if not (c.is_server_ready(headers=h) and c.is_model_ready(MODEL, headers=h)):
        raise AssertionError(f"gRPC {target}: not ready")
    pos = v2_tensors()
    inp = tg.InferInput("positions", list(pos.shape), "FP32")
    inp.set_data_from_numpy(pos)
    res = c.infer(MODEL, [inp], headers=h, client_timeout=60)
    return {o.name: res.as_numpy(o.name) for o in res.get_response().outputs}


def compare(what: str, got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> float:
    """The largest difference of the float outputs; AssertionError naming the output when
    names, shapes, non-float values or NaN places differ or a difference exceeds TOL_M."""
    if sorted(got) != sorted(want):
        raise AssertionError(f"{what}: outputs {sorted(got)} != {sorted(want)}")
    worst = 0.0
    for name in want:
        a, b = np.asarray(got[name]), np.asarray(want[name])
        if a.shape != b.shape:
            raise AssertionError(f"{what} {name}: shape {a.shape} != {b.shape}")
        if a.dtype.kind != "f":
            if not np.array_equal(a, b):
                raise AssertionError(f"{what} {name}: values differ")
            continue
        if not np.array_equal(np.isnan(a), np.isnan(b)):
            raise AssertionError(f"{what} {name}: NaN in different places")
        d = float(np.nanmax(np.abs(a - b), initial=0.0))
        if d > TOL_M:
            raise AssertionError(f"{what} {name}: differs by {d:.3g} (> {TOL_M})")
        worst = max(worst, d)
    return worst
