"""A model directory's ``manifest.json``: read, validated and written here only.

Every model directory holds ``model.pt`` (TorchScript) and ``manifest.json``. :class:`Manifest`
is the typed view of the fields the library and the service rely on; the whole JSON object
stays in :attr:`Manifest.raw` (served by ``/v1/models/{name}``; blocks such as ``training``,
``metrics``, ``io`` or ``social`` are descriptive). Missing optional fields take the defaults
the manifests written before this class had (``kind`` ``ssp``, 8 -> 12 steps of 0.4 s).

A malformed manifest raises :class:`ManifestError`, whose message names the file and the field.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ssp.core.constants import OBS_STEPS, PRED_STEPS, STEP_S
from ssp.core.geometry import DEFAULT_SPEC, RasterSpec

MANIFEST_FILE = "manifest.json"
MANIFEST_VERSION = 1
#: ``kind`` -> the model package that serves it (:mod:`ssp.registry`).
KINDS = ("ssp", "social-lstm")
#: ``readout`` of an SSP model: absent (the field decoder) or ``agent`` (the agent read-out).
READOUTS = (None, "agent")


class ManifestError(ValueError):
    """A manifest that cannot be used; ``source`` is its file, ``field`` the offending key."""

    def __init__(self, source: str, field_name: str, problem: str) -> None:
        super().__init__(f"{source}: field {field_name!r}: {problem}")
        self.source = source
        self.field = field_name


def _typed(d: dict[str, Any], key: str, types: type | tuple[type, ...], default: Any,
           source: str) -> Any:
    if key not in d or d[key] is None:
        return default
    v = d[key]
    if isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise ManifestError(source, key, f"expected {types}, got a boolean")
    if not isinstance(v, types):
        names = [t.__name__ for t in (types if isinstance(types, tuple) else (types,))]
        raise ManifestError(source, key, f"expected {' or '.join(names)}, got "
                            f"{type(v).__name__} {v!r}")
    return v


def _positive(v: float, key: str, source: str) -> None:
    if not math.isfinite(v) or v <= 0:
        raise ManifestError(source, key, f"must be positive, got {v!r}")


@dataclass(frozen=True)
class Manifest:
    """The fields of a manifest every consumer reads (units as in the JSON).

    Attributes:
        kind: ``ssp`` or ``social-lstm`` (which predictor serves it).
        name, version: what the service reports (the store serves a model under its
            directory's name).
        variant: ``i3``, ``i4``, ``slstm``, ...
        obs_steps, pred_steps: observed and predicted steps; step_s: seconds per step.
        raster: the raster window the model sees (:class:`ssp.core.geometry.RasterSpec`).
        uses_semantics: whether the model reads a scene mask.
        readout: ``None`` (SSP fields decoded into tracks) or ``agent`` (agent read-out).
        decoder: the SSP decoder's thresholds (``DecoderConfig`` fields) or None.
        fields: the SSP field descriptions (``FieldMeta`` per field) or None.
        calibration: the uncertainty calibration block (:mod:`ssp.core.calibration`) or None.
        raw: the whole JSON object; source: the file it was read from (for errors).
    """

    kind: str = "ssp"
    name: str = "ssp"
    version: str = "0"
    variant: str = ""
    obs_steps: int = OBS_STEPS
    pred_steps: int = PRED_STEPS
    step_s: float = STEP_S
    raster: RasterSpec = DEFAULT_SPEC
    uses_semantics: bool = False
    readout: str | None = None
    decoder: dict[str, Any] | None = None
    fields: dict[str, Any] | None = None
    calibration: dict[str, Any] | None = None
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    source: str = field(default=MANIFEST_FILE, compare=False, repr=False)

    @classmethod
    def from_dict(cls, d: Any, source: str = MANIFEST_FILE, kind: str | None = None
                  ) -> Manifest:
        """Validate ``d`` (a parsed manifest) and type it; ``kind``: the kind the caller
        serves (checked before the rest).

        Raises:
            ManifestError: naming ``source`` and the field that is missing or malformed.
        """
        if not isinstance(d, dict):
            raise ManifestError(source, "<root>", f"expected a JSON object, got {type(d).__name__}")
        version = _typed(d, "manifest_version", int, MANIFEST_VERSION, source)
        if version != MANIFEST_VERSION:
            raise ManifestError(source, "manifest_version", f"unsupported version {version!r} "
                                f"(this code reads {MANIFEST_VERSION})")
        expected = kind
        kind = _typed(d, "kind", str, "ssp", source) or "ssp"
        if expected is not None and kind != expected:
            raise ManifestError(source, "kind", f"not a {expected} model (kind={kind!r})")
        if kind not in KINDS:
            raise ManifestError(source, "kind", f"unknown model kind {kind!r} (expected one of "
                                f"{', '.join(map(repr, KINDS))})")
        readout = _typed(d, "readout", str, None, source)
        if readout not in READOUTS:
            raise ManifestError(source, "readout", f"expected absent or 'agent', got {readout!r}")
        if kind == "ssp" and "raster" not in d:
            raise ManifestError(source, "raster", "missing (an SSP model needs its raster spec)")
        raster_d = _typed(d, "raster", dict, None, source)
        try:
            raster = DEFAULT_SPEC if raster_d is None else RasterSpec.from_dict(raster_d)
        except (KeyError, TypeError, ValueError) as e:
            raise ManifestError(source, "raster", f"not a raster spec: {e}") from None
        obs_steps = _typed(d, "obs_steps", int, OBS_STEPS, source)
        pred_steps = _typed(d, "pred_steps", int, PRED_STEPS, source)
        step_s = float(_typed(d, "step_s", (int, float), STEP_S, source))
        for key, v in (("obs_steps", obs_steps), ("pred_steps", pred_steps), ("step_s", step_s)):
            _positive(v, key, source)
        default_name = "slstm" if kind == "social-lstm" else "ssp"
        return cls(kind=kind, name=str(_typed(d, "name", str, default_name, source)),
                   version=str(_typed(d, "version", (str, int, float), "0", source)),
                   variant=str(_typed(d, "variant", str, "", source)),
                   obs_steps=obs_steps, pred_steps=pred_steps, step_s=step_s, raster=raster,
                   uses_semantics=_typed(d, "uses_semantics", bool, False, source),
                   readout=readout, decoder=_typed(d, "decoder", dict, None, source),
                   fields=_typed(d, "fields", dict, None, source),
                   calibration=_typed(d, "calibration", dict, None, source), raw=d,
                   source=source)

    @classmethod
    def read(cls, model_dir: str | Path, kind: str | None = None) -> Manifest:
        """Read and validate ``model_dir/manifest.json`` (``model_dir`` may be the file);
        ``kind`` as in :meth:`from_dict`.

        Raises:
            FileNotFoundError: no manifest there.
            ManifestError: not JSON, or a field is missing or malformed (names file and field).
        """
        p = Path(model_dir)
        path = p if p.name == MANIFEST_FILE else p / MANIFEST_FILE
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ManifestError(str(path), "<root>", f"not valid JSON: {e}") from None
        return cls.from_dict(d, str(path), kind)


def write_manifest(model_dir: str | Path, manifest: dict[str, Any]) -> Manifest:
    """Validate ``manifest`` and write it to ``model_dir/manifest.json`` (every exporter and
    the store's tests write manifests through here); returns it typed."""
    path = Path(model_dir) / MANIFEST_FILE
    typed = Manifest.from_dict(manifest, str(path))
    path.write_text(json.dumps(manifest, indent=1))
    return typed
