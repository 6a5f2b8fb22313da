"""``retinject experiment accuracy|targeting|motion|faults|chaos``: the paper's protocols in simulation, the motion sweep, the fault suite and randomized fault campaigns.

* ``accuracy``: Table I (tip / ILM / RPE depth error per phase) on simulated B5-scans through the real perception.
* ``targeting``: Table II (virtual layer vs fixed point, p x v_max x N eyes), closed loop, lockstep or real time,
  with ablations; writes trials.jsonl (replayable), cells.csv, summary.json and report.html + PNGs.
* ``motion --sweep``: motion compensation's residual / disturbance ratio over frequency (``retinject.experiments.motion``).
* ``faults``: the fault suite (``retinject.experiments.faults``), when that module is installed.
* ``chaos``: randomized fault campaigns over lockstep trials (``retinject.experiments.chaos``).

``--json``: one JSON object on the last line of standard output.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import os
import sys
import time
from pathlib import Path

HELP = "the paper's protocols, the motion sweep, the fault suite and randomized fault campaigns: accuracy|targeting|motion|faults|chaos"


def _seeds(s: str) -> list[int]:
    """Seeds as a comma list of integers and ``A-B`` ranges (inclusive): ``0-99``, ``6,64,78-80``."""
    out = []
    for part in (x.strip() for x in s.split(",")):
        if not part:
            continue
        a, sep, b = part.partition("-")
        try:
            lo, hi = (int(a), int(b)) if sep else (int(a), int(a))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r}: a seed (integer) or a range A-B") from None
        if hi < lo or hi - lo > 100000:
            raise argparse.ArgumentTypeError(f"{part!r}: a range A-B with A <= B")
        out += range(lo, hi + 1)
    if not out:
        raise argparse.ArgumentTypeError(f"{s!r}: no seed")
    return out


def _csv(kind, lo=None, hi=None):
    """A comma list of ``kind``: at least one item, numbers finite and within [lo, hi] (``--p ,`` and ``--p nan``
    are usage errors)."""
    import math

    def parse(s: str):
        try:
            out = [kind(x.strip()) for x in s.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not a comma-separated list of {kind.__name__}") from None
        if not out:
            raise argparse.ArgumentTypeError(f"{s!r}: an empty list (give at least one {kind.__name__})")
        if kind is float and not all(math.isfinite(v) for v in out):
            raise argparse.ArgumentTypeError(f"{s!r}: every value must be a finite number")
        if lo is not None and not all(lo <= v <= hi for v in out):
            raise argparse.ArgumentTypeError(f"{s!r}: every value must be within {lo:g} .. {hi:g}")
        return out
    return parse


def _processing(s: str):
    if s == "measured":
        return None
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: a processing time in ms or 'measured'") from None
    if not 0.0 <= v <= 60000.0:  # also NaN
        raise argparse.ArgumentTypeError(f"{s!r}: a processing time of 0..60000 ms or 'measured'")
    return v


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty, number

    sub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT")
    a = sub.add_parser("accuracy", help="Table I: tip, ILM and RPE depth error per phase (outside / border / inside)")
    a.add_argument("--frames", type=number(int, 4, 10**6), default=150,
                   help="simulated B5-scans (cycled over outside, border, inside, deep; at least 4; default 150)")
    a.add_argument("--seed", type=number(int, 0, 2**31 - 1), default=0, help="first seed (sample i uses seed + i)")
    a.add_argument("--labels", choices=("auto", "model", "truth"), default="auto",
                   help="segmentation: the ONNX model, the renderer's exact labels, or auto (model if its validation Dice >= 0.5)")
    a.add_argument("--out", type=nonempty("--out directory"), default=None, help="output directory (default runs/experiment-accuracy)")
    a.add_argument("--json", action="store_true", help="one JSON object on the last line")

    t = sub.add_parser("targeting", help="Table II: virtual layer vs fixed point, closed loop, with ablations")
    _TARGETING_PARSER[:] = [t]
    t.add_argument("--trials", type=number(int, 1, 10**5), default=5, help="eyes per cell (default 5, as in the paper)")
    t.add_argument("--seed", type=number(int, 0, 2**31 - 1), default=0, help="first eye seed (eye i uses seed + i)")
    t.add_argument("--replay", type=number(int, 0, 2**31 - 1), nargs="+", metavar="SEED", help="run exactly these eye seeds")
    t.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep (simulated clock, deterministic, parallel) or realtime (the whole daemon, one at a time)")
    t.add_argument("--workers", type=number(int, 1, 256), default=None, help="parallel lockstep trials (default: CPU cores)")
    _engine_arguments(t)
    t.add_argument("--resume", metavar="OUT_DIR", type=nonempty("--resume directory"), default=None,
                   help="continue the campaign in OUT_DIR: run only the trials not yet in OUT_DIR/trials.jsonl, with "
                        "the options recorded in OUT_DIR/campaign.json, and rebuild the tables from the file")
    t.add_argument("--methods", type=_csv(str), default=["virtual_layer", "fixed_point"], help="comma list")
    t.add_argument("--p", type=_csv(float, 0.05, 0.95), default=[0.4, 0.6],
                   help="target relative depths, comma list (0.05 .. 0.95, control.target_p)")
    t.add_argument("--vmax", type=_csv(float, 0.01, 1.0), default=[0.3, 0.4],
                   help="v_max in mm/s, comma list (0.01 .. 1, control.v_max_mm_s)")
    t.add_argument("--ablation", type=_csv(str), default=["baseline"],
                   help="comma list of: baseline, no_latcomp, paper_inpaint, rate_4hz, rate_30hz, no_bounce, "
                        "breathing, breathing_mc, breathing_heartbeat_mc, motion_random_mc, or 'all'")
    t.add_argument("--estimates", choices=("perception", "truth"), default="perception",
                   help="estimates from rendered frames through the real perception, or ground truth + latency")
    t.add_argument("--labels", choices=("auto", "model", "truth"), default="auto",
                   help="segmentation in lockstep perception (auto: the ONNX model if its recorded validation Dice >= 0.5, else exact labels)")
    t.add_argument("--robot", choices=("can", "lag"), default="can",
                   help="CiA 402 master + simulated drives on a virtual CAN bus, or a first-order lag stage")
    t.add_argument("--processing-ms", type=_processing, default=50.0,
                   help="lockstep: fixed perception time after a frame is complete (ms), or 'measured' (not deterministic)")
    t.add_argument("--band-um", type=number(float, 0.0, 10000.0, lo_open=True), default=30.0, help="target band around L_target for success (um)")
    t.add_argument("--traces", type=number(int, 0, 1000), default=2, help="trials per method with depth traces in the report")
    t.add_argument("--compare-realtime", type=number(int, 0, 1000), default=0, metavar="K",
                   help="run K sampled trials in both modes and print whether they agree")
    t.add_argument("--tolerance-um", type=number(float, 0.0, 10000.0), default=10.0, help="agreement tolerance of --compare-realtime")
    t.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="configuration override for every trial")
    t.add_argument("--out", type=nonempty("--out directory"), default=None, help="output directory (default runs/experiment-targeting)")
    t.add_argument("--no-report", action="store_true", help="skip the HTML/PNG report")
    t.add_argument("--json", action="store_true", help="one JSON object on the last line")

    m = sub.add_parser("motion", help="motion compensation: residual / disturbance over frequency (--sweep)")
    m.add_argument("--sweep", action="store_true", help="sinusoidal eye motion over --freqs x --amps, closed loop in lockstep")
    m.add_argument("--trace", type=_seeds, default=None, metavar="SEEDS",
                   help="per eye (seeds: a comma list, A-B ranges): the motion estimator's input and errors against the truth, "
                        "recorded to --out (retinject.experiments.motion_trace)")
    m.add_argument("--replay", nargs="+", default=None, metavar="TRACE",
                   help="rerun only the estimator (with --set) on recorded traces (trace-*.npz files or their directory)")
    m.add_argument("--ablation", default="motion_random_mc", help="--trace: the targeting cell of the eyes")
    m.add_argument("--p", type=float, default=0.6, help="--trace: target relative depth")
    m.add_argument("--vmax", type=float, default=0.3, help="--trace: insertion speed, mm/s")
    m.add_argument("--freqs", type=_csv(float), default=None, help="frequencies in Hz, comma list (default 0.05 .. 3)")
    m.add_argument("--amps", type=_csv(float), default=None, help="amplitudes in um, comma list (default 10,50)")
    m.add_argument("--seed", type=int, default=0, help="eye seed")
    m.add_argument("--labels", choices=("auto", "model", "truth"), default="auto",
                   help="segmentation in lockstep perception (auto: the ONNX model if usable)")
    m.add_argument("--estimates", choices=("perception", "truth"), default="perception",
                   help="estimates from rendered frames through the real perception, or ground truth + latency")
    m.add_argument("--robot", choices=("can", "lag"), default="can", help="CiA 402 drives on a virtual bus, or a lag stage")
    m.add_argument("--workers", type=int, default=1, help="parallel points (processes)")
    m.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="configuration override for every point")
    m.add_argument("--out", default=None, help="output directory (default runs/experiment-motion)")
    m.add_argument("--json", action="store_true", help="one JSON object on the last line")

    f = sub.add_parser("faults", help="the fault suite (retinject.experiments.faults)")
    try:
        fm = importlib.import_module("retinject.experiments.faults")
    except ModuleNotFoundError as e:
        if e.name != "retinject.experiments.faults":
            raise
        fm = None
    if fm is not None and hasattr(fm, "add_arguments"):
        fm.add_arguments(f)
    else:
        f.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    f.set_defaults(_faults_module=fm is not None)

    c = sub.add_parser("chaos", help="randomized fault campaigns: lockstep trials with faults drawn in kind, "
                                     "parameters and moment; invariants checked on every trial")
    c.add_argument("--trials", type=int, default=100, help="number of trials (default 100)")
    c.add_argument("--seed", type=int, default=0, help="first trial seed (trial i uses seed + i)")
    c.add_argument("--replay", type=int, nargs="+", metavar="SEED", help="run exactly these trial seeds again")
    c.add_argument("--workers", type=int, default=None, help="parallel trials (default: CPU cores)")
    _engine_arguments(c, progress=False)
    c.add_argument("--labels", choices=("model", "truth"), default="model",
                   help="segmentation: the ONNX segmenter (default, the real perception) or the renderer's exact labels")
    c.add_argument("--out", default=None, help="output directory (default runs/experiment-chaos)")
    c.add_argument("--json", action="store_true", help="one JSON object on the last line")


_RESUMABLE = ("engine", "address", "scheduler", "workers", "progress_every", "json", "no_report", "resume", "out")
_TARGETING_PARSER = []  # the ``targeting`` parser: its defaults tell which options a --resume call also gave


def _engine_arguments(p, progress: bool = True) -> None:
    """--engine, --address, --scheduler (and --progress-every) of retinject.experiments.campaign."""
    p.add_argument("--engine", choices=("auto", "local", "ray", "dask"), default="local",
                   help="where lockstep trials run: local processes (default), a Ray cluster or a Dask scheduler "
                        "(joined with --address / --scheduler, else a private instance); auto: the one an address names")
    p.add_argument("--address", default=None, metavar="HOST:PORT",
                   help="join this running Ray cluster (--engine ray; default $RAY_ADDRESS, else a private instance)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="join this running Dask scheduler (--engine dask; default a private LocalCluster)")
    if progress:
        p.add_argument("--progress-every", type=int, default=None, metavar="N",
                       help="without a terminal: a progress line every N trials (default about 20 lines per campaign)")


def _engine_choice(args):
    from retinject.experiments.campaign import EngineChoice
    from retinject.vocab.errors import UserError

    pe = getattr(args, "progress_every", None)
    if pe is not None and not 1 <= pe <= 10**6:
        raise UserError(f"--progress-every {pe}: use 1..1000000")
    for opt, v in (("--address", args.address), ("--scheduler", args.scheduler)):
        if v is not None and not str(v).strip():
            raise UserError(f"{opt}: give an address")
    try:
        return EngineChoice(args.engine, args.address, args.scheduler).resolved()
    except ValueError as e:
        raise UserError(str(e)) from None


def _resumed_args(args):
    """--resume DIR: the campaign's own options from DIR/campaign.json, with this call's engine options."""
    from retinject.vocab.errors import UserError

    d = Path(args.resume)
    try:
        saved = json.loads((d / "campaign.json").read_text())["meta"]["options"]
    except FileNotFoundError:
        raise UserError(f"--resume {d}: no campaign there ({d / 'campaign.json'} does not exist)") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(f"--resume {d}: {d / 'campaign.json'} is not a targeting campaign's record ({e})") from None
    if args.out is not None and Path(args.out).resolve() != d.resolve():
        raise UserError(f"--resume {d} writes to {d}: leave out --out {args.out}")
    defaults = vars(_TARGETING_PARSER[0].parse_args([])) if _TARGETING_PARSER else {}
    given = [k for k, v in vars(args).items() if k in defaults and k not in _RESUMABLE and v != defaults[k]]
    if given:
        raise UserError(f"--resume takes the campaign's options from {d / 'campaign.json'}; leave out "
                        + ", ".join("--" + k.replace("_", "-") for k in given)
                        + " (or start a new campaign in another --out directory)")
    merged = argparse.Namespace(**{**vars(args), **{k: v for k, v in saved.items() if k not in _RESUMABLE}})
    merged.out = str(d)
    return merged


def _progress(done, total, r):
    ph = r.get("phase")
    e = r.get("tip_err_um")
    print(f"  [{done}/{total}] seed {r['seed']} {ph}: " + (f"tip {e:+.1f} ilm {r['ilm_err_um']:+.1f} rpe {r['rpe_err_um']:+.1f} um"
                                                           if e is not None else "not found"), file=sys.stderr, flush=True)


def _accuracy(args) -> int:
    from retinject.vocab.errors import UserError
    from retinject.experiments import accuracy

    if args.frames < 4 or args.frames > 100000:
        raise UserError(f"--frames {args.frames}: use 4..100000")
    if not 0 <= args.seed < 2**31:
        raise UserError(f"--seed {args.seed}: use 0..2^31-1")
    out = Path(args.out or "runs/experiment-accuracy")
    try:
        res = accuracy.run(frames=args.frames, seed=args.seed, labels=args.labels, out_dir=out,
                           progress=_progress)
    except ValueError as e:
        raise UserError(str(e)) from None
    accuracy.table(res)
    res["command"] = "retinject experiment accuracy " + " ".join(sys.argv[3:])
    if args.json:
        print(json.dumps({k: v for k, v in res.items()}))
    return 0


def _targeting(args) -> int:
    from retinject.config import ConfigError, load_config, parse_override
    from retinject.vocab.errors import UserError
    from retinject.experiments import targeting
    from retinject.experiments.campaign import run_many, spec_hash, stderr_progress
    from retinject.experiments.lockstep import TrialError, model_available, model_usable

    options = {k: v for k, v in vars(args).items() if not k.startswith("_") and k not in ("command", "experiment")}
    if args.resume:
        args = _resumed_args(args)
        if args.mode != "lockstep" or args.compare_realtime:
            raise UserError(f"--resume {args.resume}: only lockstep campaigns are resumable")
        options = {k: v for k, v in vars(args).items() if not k.startswith("_") and k not in ("command", "experiment")}
    engine = _engine_choice(args)
    if engine.name != "local" and (args.mode != "lockstep" or args.compare_realtime):
        raise UserError(f"--engine {engine.name}: real-time trials run one at a time on this machine (each needs its "
                        "cores for the daemon's control and perception processes); use --mode lockstep")
    abl = list(targeting.ABLATIONS) if args.ablation == ["all"] else args.ablation
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise UserError(f"--workers {args.workers}: use 1..256")
    if args.trials < 1 or args.trials > 100000:
        raise UserError(f"--trials {args.trials}: use 1..100000")
    if not 1.0 <= args.band_um <= 500.0:
        raise UserError(f"--band-um {args.band_um}: use 1..500")
    if args.processing_ms is not None and not 0.0 <= args.processing_ms <= 2000.0:
        raise UserError(f"--processing-ms {args.processing_ms}: use 0..2000 or 'measured'")
    overrides = dict(parse_override(s) for s in args.set)
    cfg = load_config().with_overrides(overrides)  # validates the overrides once, with a clear message
    labels = args.labels
    if labels == "auto":
        ok, why = model_usable(cfg)
        labels = "model" if ok else "truth"
        if not ok:
            print(f"labels: the renderer's exact labels ({why}); --labels model forces the ONNX model", file=sys.stderr)
    if labels == "model" and not model_available(cfg):
        raise UserError(f"the segmenter model {cfg.segmenter.model} is not there: use --labels truth")
    try:
        specs = targeting.plan(trials=args.trials, seed0=args.seed, methods=args.methods, ps=args.p, vmaxs=args.vmax,
                               ablations=abl, replay=args.replay, estimates=args.estimates, labels=labels,
                               robot=args.robot, processing_ms=args.processing_ms, band_um=args.band_um,
                               overrides=overrides)
        for a in abl:  # validate each variant's configuration before spending minutes
            from retinject.experiments.lockstep import trial_config

            trial_config(next(s for s in specs if s.ablation == a))
    except (ValueError, TrialError, ConfigError) as e:
        raise UserError(str(e)) from None
    # traces: the first K seeds of each method at the first (p, v_max) cell of the baseline
    seen: dict = {}
    for s in specs:
        if s.ablation == "baseline" and s.p == specs[0].p and s.v_max_mm_s == specs[0].v_max_mm_s:
            if seen.get(s.method, 0) < args.traces:
                s.trace = True
                seen[s.method] = seen.get(s.method, 0) + 1
    out = Path(args.out or "runs/experiment-targeting")
    out.mkdir(parents=True, exist_ok=True)
    cmd = "retinject experiment " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "retinject experiment targeting"
    t0 = time.perf_counter()
    comparison = None
    if args.compare_realtime:
        if labels != "model":
            raise UserError("--compare-realtime needs the ONNX segmenter (the daemon runs it): models/onnx/segmenter.onnx")
        import random

        pick = random.Random(args.seed).sample(specs, min(args.compare_realtime, len(specs)))
        comparison = targeting.compare_modes(pick, out, args.tolerance_um)
        results = []
    elif args.mode == "realtime":
        if labels != "model":
            raise UserError("realtime mode runs the whole daemon, which needs the ONNX segmenter "
                            "(models/onnx/segmenter.onnx); use --mode lockstep --labels truth meanwhile")
        print(f"running {len(specs)} real-time trials one at a time (each needs the machine's cores for its own "
              "control and perception processes)", file=sys.stderr)
        results = []
        for i, s in enumerate(specs):
            r = targeting.run_realtime(s, out / "rt" / f"{s.ablation}-{s.method}-p{s.p}-v{s.v_max_mm_s}-s{s.seed}")
            results.append(r)
            stderr_progress(i + 1, len(specs), r)
        info = {"engine": "sequential (real time)", "workers": 1}
    else:
        plan_sha = hashlib.sha256("".join(spec_hash(s.as_dict()) for s in specs).encode()).hexdigest()[:16]
        if args.resume:
            try:
                was = json.loads((out / "campaign.json").read_text())["meta"].get("plan_sha")
            except (OSError, ValueError, KeyError, TypeError):
                was = None
            if was is not None and was != plan_sha:
                raise UserError(f"--resume {out}: the recorded options now plan other trials (plan {plan_sha}, "
                                f"recorded {was}): was the package updated? Start a new campaign in another --out")
        where = engine.name + (f" at {engine.address or engine.scheduler}" if (engine.address or engine.scheduler) else "")
        print(f"running {len(specs)} lockstep trials ({where})" + (f", resuming {out}" if args.resume else ""),
              file=sys.stderr)
        try:
            results, info = run_many(specs, workers=args.workers, engine=engine, out_dir=out, resume=bool(args.resume),
                                     meta={"command": cmd, "options": options, "plan_sha": plan_sha},
                                     progress_every=args.progress_every)
        except ValueError as e:  # an engine that cannot be reached or joined
            raise UserError(str(e)) from None
    wall = time.perf_counter() - t0
    summary = {"command": cmd, "wall_s": wall}
    if comparison is not None:
        summary["comparison"] = comparison
        (out / "compare_modes.json").write_text(json.dumps(comparison, indent=1))
        if args.json:
            print(json.dumps(summary))
        return 0
    rows = targeting.summarise(results)
    targeting.table(rows)
    errs = [r for r in results if r.get("error")]
    for r in errs[:5]:
        print(f"trial error (seed {r['seed']} {r['method']}): {r['error']}", file=sys.stderr)
    walls = [r["wall_s"] for r in results if r.get("wall_s")]
    meta = {"command": cmd, "mode": args.mode, "labels": labels, "estimates": args.estimates, "robot": args.robot,
            "processing_ms": args.processing_ms, "band_um": args.band_um, "trials": len(results),
            "engine": info["engine"], "address": info.get("address"), "workers": info["workers"],
            "nodes": info.get("nodes"), "trials_run": info.get("trials_run", len(results)),
            "trials_resumed": info.get("trials_resumed", 0), "trials_per_min": info.get("trials_per_min"),
            "retried": info.get("retried", 0), "wall_s": wall,
            "trial_wall_s_mean": sum(walls) / len(walls) if walls else None, "cpus": os.cpu_count(),
            "ablations": {a: targeting.ABLATIONS[a][0] for a in abl}, "overrides": overrides}
    files = targeting.write_outputs(out, results, rows, meta, trials_written=args.mode == "lockstep")
    if args.mode == "lockstep":
        files["campaign"] = str(out / "campaign.json")
    if not args.no_report:
        from retinject.experiments.report import write_html

        files["report"] = str(write_html(out, results, rows, meta))
    targets = targeting.check_targets(rows)
    print(f"{len(results)} trials in {wall:.0f} s ({info['engine']}, {info['workers']} workers; "
          f"{meta['trial_wall_s_mean'] or 0:.1f} s per trial); outputs in {out}", file=sys.stderr)
    if args.json:
        print(json.dumps({**meta, "cells": rows, "targets": targets, "files": files, "trial_errors": len(errs)}))
    return 1 if errs and len(errs) == len(results) else 0


def _faults(args) -> int:
    from retinject.vocab.errors import UserError

    if not getattr(args, "_faults_module", False):
        raise UserError("the fault suite is not available in this build (retinject.experiments.faults is missing)")
    return int(importlib.import_module("retinject.experiments.faults").run(args) or 0)


def _chaos(args) -> int:
    from retinject.vocab.errors import UserError
    from retinject.experiments import chaos
    from retinject.experiments.lockstep import model_available

    if not 1 <= args.trials <= 1_000_000:
        raise UserError(f"--trials {args.trials}: use 1..1000000")
    if not 0 <= args.seed < 2**31:
        raise UserError(f"--seed {args.seed}: use 0..2^31-1")
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise UserError(f"--workers {args.workers}: use 1..256")
    if args.labels == "model":
        from retinject.config import load_config

        if not model_available(load_config()):
            raise UserError("the segmenter model is not there (models/onnx/segmenter.onnx): use --labels truth")
    out = Path(args.out or "runs/experiment-chaos")
    out.mkdir(parents=True, exist_ok=True)
    n = len(args.replay) if args.replay else args.trials
    print(f"running {n} randomized fault trials (lockstep, {args.labels} labels)", file=sys.stderr)
    engine = _engine_choice(args)
    try:
        summary, results = chaos.run_campaign(args.trials, args.seed, args.replay, labels=args.labels,
                                              workers=args.workers, engine=engine, out_dir=str(out),
                                              progress=chaos.progress_line)
    except ValueError as e:
        raise UserError(str(e)) from None
    with (out / "trials.jsonl").open("w") as f:
        for r in results:
            f.write(json.dumps(r, default=str) + "\n")
    summary["command"] = "retinject experiment " + " ".join(sys.argv[2:])
    summary["labels"] = args.labels
    summary["cpus"] = os.cpu_count()
    try:
        summary["load_avg"] = list(os.getloadavg())
    except OSError:
        summary["load_avg"] = None
    if args.replay:
        summary["replayed"] = [{"seed": r["seed"], "record_sha": r.get("record_sha"), "kinds": r.get("kinds"),
                                "final_state": r.get("final_state"), "violations": r.get("violations")} for r in results]
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    chaos.table(summary, sys.stderr)
    for x in summary["violations"]:
        print(f"VIOLATION seed {x['seed']} {x['fault']} [{x['invariant']}]: {x['detail']}  "
              f"(replay: retinject experiment chaos --replay {x['seed']})", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, default=str))
    return 1 if summary["violations"] else 0


def run(args) -> int:
    from retinject.vocab.errors import UserError

    if args.experiment == "accuracy":
        return _accuracy(args)
    if args.experiment == "targeting":
        return _targeting(args)
    if args.experiment == "faults":
        return _faults(args)
    if args.experiment == "chaos":
        return _chaos(args)
    if args.experiment == "motion":
        return _motion(args)
    raise UserError("choose an experiment: accuracy, targeting, motion, faults or chaos (retinject experiment --help)")


def _motion_trace(args) -> int:
    """``experiment motion --trace SEEDS`` / ``--replay TRACE...``: per-eye motion diagnosis."""
    from retinject.config import ConfigError, load_config, parse_override
    from retinject.experiments import motion_trace as mt
    from retinject.experiments.targeting import ABLATIONS
    from retinject.vocab.errors import UserError

    if args.trace is not None and args.replay is not None:
        raise UserError("--trace and --replay: one at a time")
    try:
        overrides = dict(parse_override(o) for o in args.set)
        load_config().with_overrides(overrides)
    except ConfigError as e:
        raise UserError(str(e)) from None
    rows = []
    if args.trace is not None:
        if args.ablation not in ABLATIONS:
            raise UserError(f"--ablation {args.ablation!r}: use one of {', '.join(ABLATIONS)}")
        if not args.trace or any(not 0 <= s < 2**31 for s in args.trace):
            raise UserError(f"--trace {args.trace}: seeds within 0..2^31-1")
        if not (0.05 <= args.p <= 0.95 and 0.01 <= args.vmax <= 1.0):
            raise UserError(f"--p {args.p} / --vmax {args.vmax}: p within 0.05..0.95, v_max within 0.01..1 mm/s")
        out = Path(args.out or "runs/experiment-motion-trace")
        out.mkdir(parents=True, exist_ok=True)
        if not 1 <= args.workers <= 64:
            raise UserError(f"--workers {args.workers}: use 1..64")
        for seed, rec, o in mt.trace_eyes(args.trace, args.ablation, args.p, args.vmax, overrides, args.workers):
            mt.save(rec, out / f"trace-{seed}.npz")
            a = mt.analyse(rec)
            print(mt.row_text(seed, a, o), flush=True)
            rows.append({"seed": seed, "trace": str(out / f"trace-{seed}.npz"), **a, "outcome": o})
        rows.sort(key=lambda r: r["seed"])
        print(f"success {sum(r['outcome']['success'] for r in rows)}/{len(rows)}", flush=True)
    else:
        files = []
        for p in args.replay:
            pp = Path(p)
            files += sorted(pp.glob("trace-*.npz")) if pp.is_dir() else [pp] if pp.is_file() else []
        if not files:
            raise UserError(f"--replay {' '.join(args.replay)}: no trace-*.npz there")
        for f in files:
            try:
                rec = mt.load(f)
                live = mt.replay(rec, overrides)
            except (OSError, ValueError, ConfigError) as e:
                raise UserError(f"--replay: {e}") from None
            a, r = mt.analyse(rec), mt.analyse(rec, live)
            print(mt.row_text(f.stem.removeprefix("trace-"), a, r=r), flush=True)
            rows.append({"trace": str(f), **a, "replayed": r})
    summ = mt.summary(rows)
    print(" ".join(f"{k} {v}" for k, v in summ.items()))
    if args.json:
        print(mt.dumps({"rows": rows, "summary": summ}))
    return 0


def _motion(args) -> int:
    from retinject.config import ConfigError, load_config, parse_override
    from retinject.vocab.errors import UserError
    from retinject.experiments import motion

    if args.trace is not None or args.replay is not None:
        return _motion_trace(args)
    if not args.sweep:
        raise UserError("retinject experiment motion: say --sweep, --trace SEEDS or --replay TRACE")
    freqs = args.freqs or list(motion.DEFAULT_FREQS)
    amps = args.amps or list(motion.DEFAULT_AMPS_UM)
    if not freqs or any(not 0.0 < f <= 20.0 for f in freqs):
        raise UserError(f"--freqs {freqs}: frequencies in (0, 20] Hz")
    if not amps or any(not 0.0 < a <= 500.0 for a in amps):
        raise UserError(f"--amps {amps}: amplitudes in (0, 500] um")
    if not 1 <= args.workers <= 64:
        raise UserError(f"--workers {args.workers}: use 1..64")
    if not 0 <= args.seed < 2**31:
        raise UserError(f"--seed {args.seed}: use 0..2^31-1")
    try:
        overrides = dict(parse_override(o) for o in args.set)
        load_config().with_overrides(overrides)
    except ConfigError as e:
        raise UserError(str(e)) from None
    out = Path(args.out or "runs/experiment-motion")
    t0 = time.time()

    def prog(done, total, r):
        if r.get("ok"):
            print(f"  [{done}/{total}] {r['f_hz']:g} Hz {r['amp_um']:g} um: ratio {r['ratio_rms']:.3f}", file=sys.stderr, flush=True)
        else:
            print(f"  [{done}/{total}] {r['f_hz']:g} Hz {r['amp_um']:g} um: failed ({r.get('error') or r.get('final_reason')})",
                  file=sys.stderr, flush=True)

    rows = motion.sweep(freqs, amps, workers=args.workers, progress=prog, seed=args.seed, labels=args.labels,
                        estimates=args.estimates, robot=args.robot, overrides=overrides)
    v = motion.verdict(rows)
    meta = {"command": "retinject experiment motion " + " ".join(sys.argv[3:]), "wall_s": time.time() - t0,
            "load_avg": os.getloadavg(), "verdict": v}
    files = motion.write(rows, out, meta)
    print(motion.table(rows))
    print(f"worst ratio {v['worst_ratio']}, below 0.5 Hz {v['worst_ratio_below_0.5hz']}; never amplifies: "
          f"{v['never_amplifies']}, <= 0.2 below 0.5 Hz: {v['below_0.5hz_within_0.2']} ({meta['wall_s']:.0f} s)")
    if args.json:
        print(json.dumps({"verdict": v, "rows": rows, "files": files, "meta": meta}))
    return 0
