"""The model store: loaded models (each with its batch worker) and the scene bundles.

Layout of ``SSP_MODEL_STORE`` (default ``model_store``; a relative path is taken from the working
directory if it exists there, else from the repository root)::

    <store>/<model name>/model.pt        TorchScript (see ssp.models.*.predictor)
    <store>/<model name>/manifest.json   name, version, variant, obs/pred steps, raster, decoder...
    <store>/scenes/<scene_id>/           scene bundles (ssp.data.semantics)
"""

from __future__ import annotations

import gc
import hashlib
import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from app import metrics
from app.batching import Batcher, on_torch_thread
from app.settings import Settings
from ssp.contracts.predictor import StagedPredictor
from ssp.data import semantics
from ssp.data.semantics import resolve_store
from ssp.registry import load_predictor

log = logging.getLogger(__name__)

SCENES_DIR = "scenes"



def freeze_loaded_objects() -> None:
    """Move everything alive once the models are loaded (modules, models, scene bundles) out
    of the garbage collector's generations (:func:`gc.freeze`): the collections that a
    request's many short-lived objects trigger then no longer walk them (a full collection
    over them is a latency spike of any request it falls into; docs/performance.md)."""
    gc.collect()
    gc.freeze()

class ModelNotFound(LookupError):
    """No such model in the store (404)."""


class NotReady(RuntimeError):
    """Models are still loading, or loading failed (503)."""


class SceneNotFound(LookupError):
    """No such scene bundle (404)."""


@dataclass
class ServedModel:
    """A loaded model and its batch worker."""

    name: str
    path: Path
    predictor: StagedPredictor
    batcher: Batcher
    uses_semantics: bool
    loaded_s: float

    @property
    def manifest(self) -> dict[str, Any]:
        return self.predictor.manifest

    def ref(self) -> dict[str, Any]:
        """The ``model`` object of a /predict response."""
        p = self.predictor
        return {"name": self.name, "version": p.version, "step_s": p.step_s,
                "obs_steps": p.obs_steps, "pred_steps": p.pred_steps}


def _files_stamp(path: Path) -> tuple[Any, ...]:
    """What identifies a model directory's export: the manifest's sha256 (every export writes
    a new one) and model.pt's size and modification time; :meth:`ModelRegistry.reload` loads a
    model again when it changed."""
    man, pt = path / "manifest.json", path / "model.pt"
    digest = hashlib.sha256(man.read_bytes()).hexdigest() if man.is_file() else ""
    st = pt.stat() if pt.is_file() else None
    return digest, st.st_size if st else -1, st.st_mtime_ns if st else -1


def _retire(batcher: Batcher, timeout_s: float) -> None:
    """Stop a replaced model's worker once its queue is empty (new requests already go to its
    successor; the windows it has taken are always finished), waiting at most ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while batcher.depth and time.monotonic() < deadline:
        time.sleep(0.01)
    batcher.stop()


class ModelRegistry:
    """Finds, loads, warms up and serves the models of the store.

    The default model is loaded first: once it is warmed up the registry is :attr:`ready`
    (``/readyz`` 200) while the other configured models keep loading (:attr:`pending`;
    :attr:`complete` once they are all in). A request for a model still pending answers 503
    with ``Retry-After``, not 404.
    """

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.root = resolve_store(settings.model_store)
        self.models: dict[str, ServedModel] = {}
        self.pending: list[str] = []
        self.ready = False
        self.complete = False
        self.error: str | None = None
        self._lock = threading.Lock()
        self._load_lock = threading.Lock()  # one loading pass at a time (start-up, reloads)
        self._stopping = threading.Event()  # shutdown: load no further model
        self._stamps: dict[str, tuple[Any, ...]] = {}
        metrics.READY.set(0)

    # -- discovery ----------------------------------------------------------------------------

    def available(self) -> list[str]:
        """Model names in the store (directories holding a manifest.json), sorted."""
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir()
                      if p.is_dir() and p.name != SCENES_DIR and (p / "manifest.json").is_file())

    def manifest(self, name: str) -> dict[str, Any]:
        """Manifest of a model of the store, loaded or not."""
        if name in self.models:
            return self.models[name].manifest
        if name not in self.available():
            raise ModelNotFound(name)
        return json.loads((self.root / name / "manifest.json").read_text())

    # -- loading ------------------------------------------------------------------------------

    def load_all(self) -> None:
        """Load and warm up the configured models (blocking), the default first: :attr:`ready`
        is set as soon as it is served, :attr:`complete` after the others
        (``SSP_LOAD_MODELS``). A default model that fails sets :attr:`error`; another model
        that fails is logged and skipped. Never raises."""
        s = self.settings
        with self._load_lock:
            try:
                if s.torch_threads > 0:  # per calling thread: set on the one torch thread
                    on_torch_thread(torch.set_num_threads, s.torch_threads)
                names = s.model_names_to_load(self.available())
                if s.default_model not in names:
                    raise FileNotFoundError(
                        f"default model {s.default_model!r} not found in {self.root} "
                        f"(expected {self.root / s.default_model}/manifest.json and model.pt; "
                        f"available: {self.available() or 'none'})")
                self.pending = list(names)
                self._load_one(s.default_model)
                self.ready = True
                metrics.READY.set(1)
                log.info("ready: default model %s (%d more to load)", s.default_model,
                         len(self.pending))
                for name in list(self.pending):
                    if self._stopping.is_set():
                        log.info("shutting down: %d models not loaded", len(self.pending))
                        return
                    self._load_safely(name)
                self.complete = True
                log.info("all models loaded: %s", ", ".join(self.models))
                freeze_loaded_objects()
            except Exception as e:  # reported on /readyz and in the log
                self.error = f"{type(e).__name__}: {e}"
                self.pending = []
                log.error("model loading failed: %s", self.error)

    def stop_loading(self) -> None:
        """Shutdown: a :meth:`load_all` in progress returns after the model it is loading now
        (a thread cannot be interrupted) instead of loading every other one first; a SIGTERM
        soon after start-up then exits in about one model's load time, not all of them."""
        self._stopping.set()

    def _load_safely(self, name: str) -> bool:
        """:meth:`_load_one`, logging instead of raising (a broken extra model must not take
        the served ones down); returns whether it loaded."""
        try:
            self._load_one(name)
            return True
        except Exception as e:
            log.error("model %s could not be loaded: %s: %s", name, type(e).__name__, e)
            with self._lock:
                if name in self.pending:
                    self.pending.remove(name)
            return False

    def reload(self, names: list[str] | None = None) -> dict[str, list[str]]:
        """Pick up what changed in the store without a restart (``POST /v1/models/reload``).

        With ``names``, exactly those models are (re)loaded. Without, every model that
        ``SSP_LOAD_MODELS`` selects and is not served yet is loaded, a served model whose
        ``manifest.json`` or ``model.pt`` changed since it was loaded is loaded again (the
        old one keeps answering until the new one is warmed up), and a served model whose
        directory is gone is dropped (never the default). Blocks while a start-up load runs.

        Raises:
            ModelNotFound: a name in ``names`` is not in the store.
        """
        available = self.available()
        missing = [n for n in names or [] if n not in available]
        if missing:
            raise ModelNotFound(missing[0])
        report: dict[str, list[str]] = {"loaded": [], "reloaded": [], "unloaded": [],
                                        "failed": [], "unchanged": []}
        with self._load_lock:
            wanted = names if names is not None else \
                self.settings.model_names_to_load(available)
            for name in wanted:
                served = self.models.get(name)
                if served is not None and names is None \
                        and self._stamps.get(name) == _files_stamp(served.path):
                    report["unchanged"].append(name)
                    continue
                key = "reloaded" if served is not None else "loaded"
                report[key if self._load_safely(name) else "failed"].append(name)
            if names is None:
                for name in [n for n in self.models if n not in available]:
                    if name != self.settings.default_model:
                        self._drop(name)
                        report["unloaded"].append(name)
            if self.settings.default_model in self.models and self.error:
                self.error = None  # a default model that failed at start-up is served now
                self.ready = True
                metrics.READY.set(1)
            if self.ready and names is None:
                self.complete = not self.pending
        log.info("reload: %s", {k: v for k, v in report.items() if v})
        return report

    def _drop(self, name: str) -> None:
        with self._lock:
            served = self.models.pop(name)
        _retire(served.batcher, self.settings.request_timeout_s)
        metrics.MODEL_INFO.remove(name, served.predictor.version,
                                  str(served.manifest.get("variant", "")),
                                  str(name == self.settings.default_model).lower())

    def _load_one(self, name: str) -> None:
        s = self.settings
        t0 = time.perf_counter()
        path = self.root / name
        stamp = _files_stamp(path)  # before reading: a change during the load is seen later
        # loading and warm-up on the torch thread, as every batch (see app.batching)
        pred = on_torch_thread(load_predictor, path)
        if s.warmup_passes:
            on_torch_thread(pred.warmup, s.warmup_passes)
        batcher = Batcher(pred, max_windows=s.max_batch_windows,
                          max_wait_s=s.batch_wait_ms / 1e3, queue_size=s.queue_size,
                          coalesce=s.batching, name=name)
        batcher.start()
        served = ServedModel(name, path, pred, batcher,
                             bool(pred.manifest.get("uses_semantics", False)),
                             time.perf_counter() - t0)
        with self._lock:
            old = self.models.get(name)
            self.models[name] = served
            self._stamps[name] = stamp
            if name in self.pending:
                self.pending.remove(name)
        if old is not None:  # a reload: the old worker finishes what it was given, then stops
            _retire(old.batcher, s.request_timeout_s)
            if old.predictor.version != pred.version:
                metrics.MODEL_INFO.remove(name, old.predictor.version,
                                          str(old.manifest.get("variant", "")),
                                          str(name == s.default_model).lower())
        metrics.MODEL_INFO.labels(model=name, version=pred.version,
                                  variant=str(pred.manifest.get("variant", "")),
                                  default=str(name == s.default_model).lower()).set(1)
        log.info("loaded model %s v%s from %s in %.2f s", name, pred.version, path,
                 served.loaded_s)

    def get(self, name: str | None) -> ServedModel:
        """The served model ``name`` (default when None).

        Raises:
            ModelNotFound: not in the store (or not loaded by configuration).
            NotReady: still loading or loading failed.
        """
        name = name or self.settings.default_model
        m = self.models.get(name)
        if m is not None:
            return m
        if not self.ready:
            raise NotReady(self.error or "models are loading")
        if name in self.pending:
            raise NotReady(f"model {name!r} is still loading")
        raise ModelNotFound(name)

    def close(self) -> None:
        """Stop every batch worker."""
        for m in list(self.models.values()):
            m.batcher.stop()


def map_legend(classes: list[str]) -> dict[str, str]:
    """Colour (``#rrggbb``) of each class in ``map.png``; black is no class."""
    colors = semantics.CLASS_COLORS_RGB
    return {c: "#{:02x}{:02x}{:02x}".format(*colors[c]) for c in classes if c in colors}


@dataclass
class Scene:
    """A scene bundle prepared for serving."""

    bundle: Any  # ssp.data.semantics.SceneBundle
    semantics: np.ndarray  # float32 [5, S, S] in {0, 1}

    @property
    def scene_id(self) -> str:
        return str(self.bundle.scene_id)


class SceneStore:
    """Scene bundles of ``<store>/scenes`` (empty when ssp.data.semantics is unavailable)."""

    def __init__(self, store_root: Path) -> None:
        self.root = store_root
        self.scenes: dict[str, Scene] = {}
        self.error: str | None = None

    def load(self) -> list[str]:
        """Read every bundle (again, on a reload: the new set replaces the old one at once);
        a broken store is logged and the scenes already served are kept. Returns the ids."""
        if not (self.root / SCENES_DIR).is_dir():
            return sorted(self.scenes)
        try:
            bundles = semantics.list_scene_bundles(self.root)
        except Exception as e:
            self.error = f"{type(e).__name__}: {e}"
            log.error("scene bundles could not be read: %s", self.error)
            return sorted(self.scenes)
        scenes = {}
        for b in bundles:
            sem = (np.asarray(b.mask) != 0).astype(np.float32)
            scenes[str(b.scene_id)] = Scene(b, sem)
        self.scenes, self.error = scenes, None
        log.info("scenes: %s", ", ".join(self.scenes) or "none")
        return sorted(self.scenes)

    def get(self, scene_id: str) -> Scene:
        try:
            return self.scenes[scene_id]
        except KeyError:
            raise SceneNotFound(scene_id) from None

    def describe(self, scene: Scene) -> dict[str, Any]:
        """JSON description of a scene (no mask pixels)."""
        b = scene.bundle
        d = b.to_json_dict() if hasattr(b, "to_json_dict") else {}
        d.update({"scene_id": scene.scene_id, "view": b.view, "window": b.window.to_dict(),
                  "classes": list(b.classes),
                  "class_shares": {c: round(float(scene.semantics[i].mean()), 6)
                                   for i, c in enumerate(b.classes)},
                  "map_url": f"/v1/scenes/{scene.scene_id}/map.png",
                  "map_legend": map_legend(b.classes)})
        return d

    def map_png(self, scene: Scene) -> bytes:
        """A PNG picture of the scene's classes (ssp.data.semantics.render_map_png)."""
        return semantics.render_map_png(scene.bundle)
