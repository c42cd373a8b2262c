"""The model-agnostic training loop behind every ``ssp train`` variant (SSP fields, the agent
read-out, Social-LSTM).

A trainer builds its model, optimiser, scheduler and data, then hands :func:`fit` two callables:
``run_epoch(epoch, rng, step) -> (sums of the loss parts, steps done, steps of a full epoch)``
and ``validate() -> {"ade": metres, ...}``. :func:`fit` owns what every run shares: ``--resume``
(``last.pt`` with optimiser, scheduler and RNG states), the wall-clock budget
(:class:`ssp.training.budget.TimeBudget`, checked before every step), the per-epoch RNG
(``seed + epoch``), validation after every epoch (and of the untrained model as epoch 0 when
asked), ``history.json``, ``epochNNN.pt`` and ``best.pt`` (model selection by validation ADE).

Checkpoints are ``{"model": state_dict, "meta": {...}, "epoch": int, "val": {...}}``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import random
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ssp.data.windows import split_files
from ssp.training.budget import TimeBudget

log = logging.getLogger(__name__)

#: ``run_epoch(epoch, rng, step)``: one epoch's steps; returns the sums of its loss parts, the
#: steps done and the steps a full epoch has (fewer done = stopped by the budget).
EpochFn = Callable[[int, np.random.Generator, int], tuple[dict[str, float], int, int]]


@contextlib.contextmanager
def run_log(out: Path) -> Iterator[None]:
    """Log to ``out/train.log`` (INFO and above) while the block runs."""
    handler = logging.FileHandler(out / "train.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    root_log = logging.getLogger()
    root_log.addHandler(handler)
    if root_log.level > logging.INFO or root_log.level == logging.NOTSET:
        root_log.setLevel(logging.INFO)
    try:
        yield
    finally:
        root_log.removeHandler(handler)
        handler.close()


def seed_everything(seed: int, threads: int) -> None:
    """torch's intra-op thread count and the Python, numpy and torch RNG seeds of a run."""
    torch.set_num_threads(threads)
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def base_meta(args: argparse.Namespace, root: Path) -> dict[str, Any]:
    """The part of a checkpoint's ``meta`` every trainer records (how to reproduce the run)."""
    return {
        "split": args.split, "seed": args.seed,
        "command": "ssp " + " ".join(shlex.quote(a) for a in getattr(args, "argv", sys.argv[1:])),
        "train_files": split_files(args.split, "train", root),
        "val_files": split_files(args.split, "val", root),
        "git_commit": git_commit(), "lr": args.lr, "batch_size": args.batch_size,
    }


@dataclass
class Run:
    """A training run in progress: what :func:`fit` checkpoints after every epoch."""

    out: Path
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: Any
    meta: dict[str, Any]
    seed: int
    epochs: int
    max_minutes: float = 0.0
    epoch0: int = 0
    step: int = 0
    best: float = math.inf
    history: list[dict[str, Any]] = field(default_factory=list)
    t_start: float = 0.0
    budget: TimeBudget = field(init=False)

    @property
    def state_path(self) -> Path:
        return self.out / "last.pt"

    def start(self, resume: bool) -> Run:
        """Restore ``last.pt`` when ``resume`` (else a fresh start) and start the budget."""
        self.epoch0, self.step, self.best, self.history, elapsed0 = resume_state(
            self.state_path if resume else None, self.model, self.opt, self.sched)
        self.t_start = time.time() - elapsed0
        self.budget = TimeBudget(self.max_minutes * 60, self.t_start)  # validations included
        return self

    def end_epoch(self, validate: Callable[[], dict[str, float]], epoch: int,
                  train_parts: dict[str, float], partial: bool = False) -> None:
        """Validate, record, log and checkpoint epoch ``epoch`` (0 = the untrained model)."""
        t_val = time.time()
        val = validate()
        self.budget.note_validation(time.time() - t_val)
        rec = {"epoch": epoch, "step": self.step,
               "elapsed_min": (time.time() - self.t_start) / 60,
               "lr": self.opt.param_groups[0]["lr"], "train": train_parts, "val": val,
               "partial": partial}
        self.history.append(rec)
        log.info("epoch %d%s done: %s", epoch, " (untrained)" if epoch == 0 else "",
                 json.dumps(rec))
        self.best = save_epoch(self.out, self.state_path, self.model, self.opt, self.sched,
                               self.meta, epoch, self.step, val, self.best, self.history,
                               self.t_start)


def fit(run: Run, run_epoch: EpochFn, validate: Callable[[], dict[str, float]],
        validate_untrained: bool = False) -> Path:
    """Train ``run`` (started with :meth:`Run.start`) to ``run.epochs`` or its budget; returns
    the path of the best checkpoint. ``validate_untrained``: on a fresh run, validate and
    checkpoint the untrained model as epoch 0 first (it then takes part in model selection)."""
    if validate_untrained and not run.history:
        run.end_epoch(validate, 0, {})
    rng = np.random.default_rng(run.seed + run.epoch0)
    for epoch in range(run.epoch0, run.epochs):
        if run.budget.must_stop():
            log.info("time budget of %.2f min reached", run.max_minutes)
            break
        sums, done, n_batches = run_epoch(epoch, rng, run.step)
        run.step += done
        partial = done < n_batches
        if partial and done == 0:
            log.info("time budget of %.2f min reached before epoch %d", run.max_minutes,
                     epoch + 1)
            break
        run.sched.step()
        run.end_epoch(validate, epoch + 1, {k: v / max(done, 1) for k, v in sums.items()},
                      partial)
        if partial:
            log.info("time budget of %.2f min reached after %d of %d steps of epoch %d "
                     "(validated and checkpointed as epoch %d)", run.max_minutes, done,
                     n_batches, epoch + 1, epoch + 1)
            break
        rng = np.random.default_rng(run.seed + epoch + 1)
    log.info("done: best val ADE %.4f m", run.best)
    return run.out / "best.pt"


def git_commit() -> str:
    """The checkout's commit (``unknown`` outside a git checkout)."""
    try:
        return subprocess.check_output(["git", "rev-parse", "HEAD"], text=True,
                                       cwd=Path(__file__).parent, stderr=subprocess.DEVNULL
                                       ).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def subsample(windows: list[Any], n: int, seed: int = 0) -> list[Any]:
    """A fixed random subset of ``n`` windows in their original order (all if ``n`` is 0)."""
    if not n or len(windows) <= n:
        return windows
    rng = np.random.default_rng(seed)
    return [windows[i] for i in sorted(rng.choice(len(windows), n, replace=False))]


def resume_state(state_path: Path | None, model: torch.nn.Module, opt: torch.optim.Optimizer,
                 sched: Any) -> tuple[int, int, float, list[dict[str, Any]], float]:
    """Restore ``last.pt`` (model, optimiser, scheduler, RNG states) written by
    :func:`save_epoch`; returns ``(epoch, step, best, history, elapsed_s)``, or a fresh start
    when ``state_path`` is None or missing."""
    if state_path is None or not state_path.exists():
        return 0, 0, math.inf, [], 0.0
    st = torch.load(state_path, map_location="cpu", weights_only=False)
    model.load_state_dict(st["model"])
    opt.load_state_dict(st["opt"])
    sched.load_state_dict(st["sched"])
    random.setstate(st["py_rng"])
    np.random.set_state(st["np_rng"])
    torch.set_rng_state(st["torch_rng"])
    log.info("resumed from %s at epoch %d step %d (best val ADE %.4f)", state_path, st["epoch"],
             st["step"], st["best"])
    return st["epoch"], st["step"], st["best"], st["history"], st.get("elapsed_s", 0.0)


def save_epoch(out: Path, state_path: Path, model: torch.nn.Module,
               opt: torch.optim.Optimizer, sched: Any, meta: dict[str, Any], epoch: int,
               step: int, val: dict[str, float], best: float, history: list[dict[str, Any]],
               t_start: float) -> float:
    """End-of-epoch bookkeeping shared by every trainer: ``epochNNN.pt``, ``best.pt`` when the
    validation ADE improved, ``last.pt`` with optimiser / scheduler / RNG state for
    ``--resume``, and ``history.json``. Returns the best validation ADE so far."""
    ckpt = {"model": model.state_dict(), "meta": meta, "epoch": epoch, "val": val}
    torch.save(ckpt, out / f"epoch{epoch:03d}.pt")
    if val["ade"] < best:
        best = val["ade"]
        torch.save(ckpt, out / "best.pt")
        log.info("new best val ADE %.4f m", best)
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(),
                "sched": sched.state_dict(), "epoch": epoch, "step": step, "best": best,
                "history": history, "elapsed_s": time.time() - t_start,
                "py_rng": random.getstate(), "np_rng": np.random.get_state(),
                "torch_rng": torch.get_rng_state()}, state_path)
    (out / "history.json").write_text(json.dumps(history, indent=1))
    return best


def training_record(meta: dict[str, Any], ckpt: dict[str, Any], **extra: Any
                    ) -> dict[str, Any]:
    """The manifest's ``training`` block (how to reproduce the model) from a checkpoint."""
    return {
        "command": meta["command"], "seed": meta["seed"], "lr": meta.get("lr"),
        "batch_size": meta.get("batch_size"), "epoch": ckpt.get("epoch"),
        "train_files": meta["train_files"], "val_files": meta["val_files"],
        "git_commit": meta["git_commit"], "val": ckpt.get("val"), **extra,
    }
