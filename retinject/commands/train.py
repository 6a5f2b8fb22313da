"""``retinject train``: train the segmenter on simulated (and optionally Supervisely) data.

Needs the ``[train]`` extra (torch, monai, onnx); torch is imported only inside ``run``. Then export with
``python -m retinject.tools.export.export OUT/best.pt``.
"""
from __future__ import annotations

import json

HELP = "train the segmenter on simulated (or Supervisely) data (needs the [train] extra)"


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty, number

    p.add_argument("--out", type=nonempty("--out directory"), required=True, metavar="DIR", help="output directory (best.pt, last.pt, metrics.json)")
    p.add_argument("--steps", type=number(int, 1, 10**7), default=2200, help="optimiser steps (default 2200)")
    p.add_argument("--seed", type=number(int, 0, 2**31 - 1), default=0, help="seed of the training data and the initial weights")
    p.add_argument("--supervisely", metavar="DIR", help="also train on a Supervisely dataset (ROOT/<folder>/ann, img)")
    p.add_argument("--train-frames", type=number(int, 1, 10**6), default=800, help="simulated B5-scans for training (default 800)")
    p.add_argument("--val-frames", type=number(int, 1, 10**6), default=120, help="held-out simulated B5-scans (default 120)")
    p.add_argument("--batch", type=number(int, 1, 4096), default=16, help="B-scans per step")
    p.add_argument("--eval-every", type=number(int, 1, 10**7), default=550, help="validate and checkpoint every N steps")
    p.add_argument("--threads", type=number(int, 1, 256), default=1, help="torch threads (default 1)")
    p.add_argument("--cache", metavar="DIR", help="keep the generated data sets here for reuse")
    p.add_argument("--init", metavar="CKPT", help="fine-tune from this checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from retinject.vocab.errors import UserError

    try:
        import torch  # noqa: F401
    except ImportError:
        raise UserError("training needs torch: pip install -e '.[train]'") from None
    if args.steps < 1 or args.train_frames < 1 or args.val_frames < 1 or args.batch < 1:
        raise UserError("--steps, --train-frames, --val-frames and --batch must be >= 1")
    from retinject.tools.train import train as tr

    targs = tr.build_parser().parse_args(["--out", args.out])
    for k in ("steps", "seed", "supervisely", "train_frames", "val_frames", "batch", "eval_every", "threads", "cache",
              "init", "no_progress"):
        setattr(targs, k, getattr(args, k))
    try:
        res = tr.train(targs)
    except Exception as e:  # data errors (Supervisely layout, checkpoint) reach the operator as one line
        from retinject.tools.train.supervisely import SuperviselyError

        from retinject.tools.train.checkpoint import CheckpointError

        if isinstance(e, (SuperviselyError, FileNotFoundError, CheckpointError)):
            raise UserError(str(e)) from None
        raise
    print(json.dumps({k: v for k, v in res.items() if k != "final"}))
    return 0
