"""Warnings for input that is served but looks wrong: ``"warnings"`` of an agent in the answer
of ``POST /predict`` (docs/service.md, "Warnings").

An agent faster than :data:`app.limits.MAX_SPEED_M_S` is refused (422 ``implausible_speed``);
below that limit the request is answered, and these checks say what looks implausible:

* ``fast_agent``: the agent moves faster than :data:`WARN_SPEED_M_S` between two observed points
  (faster than anyone on foot; ETH/UCY's fastest agent moves 6.5 m/s);
* ``pixel_like_scene``: more than half of the scene's moving agents (at least two) have a top
  speed over :data:`WARN_SCENE_SPEED_M_S` (walkers move at 1-2 m/s): the tracks look like pixels
  or another unit than metres. Every agent of the scene carries it.

An agent with nothing to warn about has no ``"warnings"`` key, so the answer to plausible input
is byte for byte what it was before warnings existed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

WARN_SPEED_M_S = 12.0
WARN_SCENE_SPEED_M_S = 4.0

Warning = dict[str, Any]


def fast_agent(speed_m_s: float) -> Warning:
    return {"type": "fast_agent",
            "msg": f"the agent moves at {speed_m_s:.3g} m/s between two observed points, "
                   f"faster than anyone on foot ({WARN_SPEED_M_S:g} m/s): are the positions in "
                   "metres and the timestamps in seconds? Answered as sent."}


def pixel_like_scene(median_m_s: float) -> Warning:
    return {"type": "pixel_like_scene",
            "msg": f"most of the scene's moving agents move faster than "
                   f"{WARN_SCENE_SPEED_M_S:g} m/s (median of their top speeds {median_m_s:.3g} "
                   "m/s; walkers move at 1-2 m/s): the tracks look like pixels or another "
                   "unit than metres. Answered as sent, in metres."}


def agent_warnings(max_speed_m_s: np.ndarray) -> list[list[Warning]] | None:
    """Per agent of a scene, its warnings, from its highest speed between two consecutive
    observed points (``[N]`` m/s, 0 for one point); None when no agent has any (the common
    case, one comparison over the array)."""
    speed = np.asarray(max_speed_m_s, dtype=np.float64)
    if not (speed > WARN_SCENE_SPEED_M_S).any():
        return None
    moving = speed[speed > 0]
    scene: list[Warning] = []
    if len(moving) >= 2 and 2 * int((moving > WARN_SCENE_SPEED_M_S).sum()) > len(moving):
        scene = [pixel_like_scene(float(np.median(moving)))]
    out = [list(scene) for _ in range(len(speed))]
    for j in np.flatnonzero(speed > WARN_SPEED_M_S).tolist():
        out[j].append(fast_agent(float(speed[j])))
    return out if any(out) else None
