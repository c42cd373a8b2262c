"""``ssp train``: one command for every model; ``--variant`` and ``--readout`` pick the trainer.

``--variant i3|i4`` (the SSP field network, :func:`ssp.models.ssp.train.train`), with
``--readout agent`` the SSP agent read-out (:func:`ssp.models.ssp.train_readout.train_readout`),
``--readout modes`` the mode head on a frozen agent read-out
(:func:`ssp.models.ssp.train_modes.train_modes`), ``--variant slstm`` the Social-LSTM peer
(:func:`ssp.models.social_lstm.train.train`). All of them run the loop of
:mod:`ssp.training.loop`.
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

from ssp.commands.options import add_data_argument, add_threads_argument
from ssp.data.windows import TRAIN_SPLITS
from ssp.models.social_lstm.train import add_slstm_arguments
from ssp.models.social_lstm.train import train as train_slstm
from ssp.models.ssp.network import VARIANTS
from ssp.models.ssp.train import train
from ssp.models.ssp.train_modes import add_modes_arguments, train_modes
from ssp.models.ssp.train_readout import train_readout

log = logging.getLogger(__name__)


def _run(args: argparse.Namespace) -> int:
    if getattr(args, "readout", "fields") == "agent":
        train_readout(args)
        return 0
    if getattr(args, "readout", "fields") == "modes":
        train_modes(args)
        return 0
    if args.variant == "slstm":
        train_slstm(args)
        return 0
    train(args)
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("train", help="train an SSP network on a leave-one-out split or 'all'")
    p.add_argument("--split", required=True, choices=TRAIN_SPLITS)
    p.add_argument("--variant", default="i3", choices=(*VARIANTS, "slstm"),
                   help="SSP network variant, or slstm (the Social-LSTM peer, "
                        "ssp.models.social_lstm)")
    p.add_argument("--out", default=None, help="run directory (default runs/<variant>-<split>)")
    add_data_argument(p)
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--epoch-windows", type=int, default=0,
                   help="windows drawn per epoch (0 = all train windows)")
    p.add_argument("--val-windows", type=int, default=300,
                   help="validation windows used for model selection (0 = all)")
    p.add_argument("--max-minutes", type=float, default=0.0,
                   help="wall-clock budget of the whole run, validations included (0 = none): "
                        "checked before every step, a partial last epoch is validated and "
                        "checkpointed")
    p.add_argument("--batch-size", type=int, default=20)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--lr-step", type=int, default=4, help="epochs between lr decays")
    p.add_argument("--lr-gamma", type=float, default=0.5)
    p.add_argument("--channels", type=int, default=16)
    p.add_argument("--traj-weight", type=float, default=2.0,
                   help="weight of the trajectory loss (ADE of the differentiable association "
                        "read-out, cells) added to the field MSE; 0 = fields only")
    p.add_argument("--vector-weight", type=float, default=None,
                   help="weight of the field vectors' MSE (default: 0 with the motion head, "
                        "whose vectors follow from the positions, 1 with --residual field)")
    p.add_argument("--conf-weight", type=float, default=1.0,
                   help="weight of the confidences' MSE; 0 keeps them at the prior's (the "
                        "motion head then learns velocity changes from the trajectory loss "
                        "only; every shipped I3 model used 0)")
    p.add_argument("--residual", default="motion", choices=("motion", "field"),
                   help="what the head predicts over the constant-velocity prior: each agent's "
                        "velocity change + confidences (motion), or all field channels (field)")
    p.add_argument("--readout", default="fields", choices=("fields", "agent", "modes"),
                   help="fields: the paper's future-motion decoder (fields decoded into tracks); "
                        "agent: per-agent read-out of the dense features (ssp.models.ssp.readout);"
                        " modes: the K-mode head on a frozen agent read-out (--base, "
                        "ssp.models.ssp.modes)")
    p.add_argument("--nll-weight", type=float, default=0.1,
                   help="agent read-out: weight of the covariances' Gaussian NLL")
    p.add_argument("--scale-aug", type=float, default=0.0,
                   help="agent read-out: scale each training window about its centre by a "
                        "random factor in [1 - x, 1 + x] (speeds and distances alike)")
    p.add_argument("--init", default=None,
                   help="agent read-out: start from the weights of an exported model directory "
                        "(fine-tuning, e.g. model_store/ssp-all); --resume takes precedence")
    p.add_argument("--freeze-trunk", action="store_true",
                   help="agent read-out: train the agent head only, the dense trunk frozen at "
                        "--init's weights (a third of a full step's cost)")
    p.add_argument("--obs-noise", type=float, default=0.0,
                   help="agent read-out: Gaussian noise on the observed positions, its standard "
                        "deviation drawn per window in [0, x] metres (a tracker's jitter)")
    p.add_argument("--ethucy-share", type=float, default=0.5,
                   help="agent read-out on the world / lodo-* splits: the share of each epoch's "
                        "windows drawn from ETH/UCY (the rest equally from each OpenTraj dataset)")
    p.add_argument("--no-context", action="store_true",
                   help="agent read-out without dense features (the agent-only ablation)")
    p.add_argument("--seed", type=int, default=0)
    add_threads_argument(p)
    p.add_argument("--bf16", action="store_true", help="bf16 autocast for the forward pass")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    add_slstm_arguments(p)
    add_modes_arguments(p)
    p.set_defaults(func=_run)
