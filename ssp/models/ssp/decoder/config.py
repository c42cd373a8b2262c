"""The decoder's thresholds (:class:`DecoderConfig`, recorded in the manifest) and its result
(:class:`DecodeResult`: positions in pixels, per-agent status).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

STATUS_OK = 0
STATUS_LOST = 1


@dataclass(frozen=True)
class DecoderConfig:
    """Decoder thresholds (recorded in every model manifest). Distances in pixels (0.1 m).

    ``peak_threshold`` must be > 0 (values <= 0 act as the smallest positive float32: a pixel
    with H = 0 is never a peak). ``nms_radius_px`` must be >= 1 (0 would make every pixel
    above the threshold a peak) and ``sigma_px`` > 0: ``ValueError`` otherwise.
    """

    mode: Literal["field", "ed"] = "field"
    sigma_px: float = 1.0
    vote_threshold: float = 0.1
    peak_threshold: float = 0.15
    nms_radius_px: int = 2
    assoc_threshold: float = 0.2
    gate_px: float = 4.0

    def __post_init__(self) -> None:
        if isinstance(self.nms_radius_px, bool) or int(self.nms_radius_px) != self.nms_radius_px \
                or self.nms_radius_px < 1:
            raise ValueError(f"nms_radius_px must be an integer >= 1, got {self.nms_radius_px!r}")
        if not self.sigma_px > 0:
            raise ValueError(f"sigma_px must be > 0, got {self.sigma_px!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DecoderConfig:
        """Build from a manifest dict; unknown keys are ignored, missing keys take defaults."""
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass
class DecodeResult:
    """Decoded trajectories.

    Attributes:
        positions_px: ``[N, T, 2]`` pixel coords per agent and future step (finite for every
            agent with a finite start; lost agents are continued at constant velocity).
        confidence: ``[N, T]`` in [0, 1]: association confidence, halved where unmatched,
            0 where lost.
        status: ``[N]`` int, :data:`STATUS_OK` or :data:`STATUS_LOST`.
        lost_step: ``[N]`` int, first future step (0-based) at which the chain broke, -1 if none.
        unmatched: ``[N, T]`` bool, step used the association estimate instead of a peak.
        n_peaks: ``[T]`` number of peaks found per step (0 with ``gate_px <= 0``: none sought).
    """

    positions_px: np.ndarray
    confidence: np.ndarray
    status: np.ndarray
    lost_step: np.ndarray
    unmatched: np.ndarray
    n_peaks: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
