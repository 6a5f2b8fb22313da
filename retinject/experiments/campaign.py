"""Running many trials: local processes (``concurrent.futures.ProcessPoolExecutor``), or Ray / Dask when one is
installed and asked for (``engine="ray"|"dask"``, or ``"auto"``: Ray, else Dask, else local). No scheduler of
our own: the engines only map ``run_trial`` over the trial specifications; results come back in spec order.

Lockstep trials share nothing (each has its own simulated clock, virtual CAN channel, world and perception),
so they run in parallel without disturbing each other's outcome: a lockstep trial has no deadline, its result
is a function of its spec alone. Real-time trials (the whole daemon) are never run in parallel: each needs the
machine's two cores for its own control and perception processes, and a second trial would make the first miss
its deadlines (see ``targeting.run_realtime``).
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import sys
import time
import traceback

ENGINES = ("auto", "local", "ray", "dask")


def _safe_run_trial(spec_dict: dict) -> dict:
    """Worker entry: one trial; failures come back as a record with ``error`` instead of killing the campaign."""
    from retinject.experiments.lockstep import TrialSpec, run_trial

    spec = TrialSpec(**spec_dict)
    try:
        return run_trial(spec)
    except Exception as e:  # reported per trial; the campaign goes on
        return {"spec": spec.as_dict(), "seed": spec.seed, "method": spec.method, "p": spec.p,
                "v_max_mm_s": spec.v_max_mm_s, "ablation": spec.ablation, "error": f"{type(e).__name__}: {e}",
                "traceback": traceback.format_exc(limit=6), "success": False}


def _engine(name: str) -> str:
    if name not in ENGINES:
        raise ValueError(f"engine {name!r}: use one of {', '.join(ENGINES)}")
    if name in ("auto", "ray"):
        try:
            import ray  # noqa: F401

            return "ray"
        except ImportError:
            if name == "ray":
                raise ValueError("engine 'ray' asked for but Ray is not installed (pip install ray)") from None
    if name in ("auto", "dask"):
        try:
            import dask.distributed  # noqa: F401

            return "dask"
        except ImportError:
            if name == "dask":
                raise ValueError("engine 'dask' asked for but dask.distributed is not installed") from None
    return "local"


def run_many(specs: list, workers: int | None = None, engine: str = "auto", progress=None, fn=None) -> tuple[list[dict], dict]:
    """Run the trial specs; returns (results in spec order, info: engine, workers, wall_s). ``fn``: the worker,
    a module-level function of ``spec.as_dict()`` (default: ``run_trial`` of a ``TrialSpec``, errors caught)."""
    _safe_run = fn or _safe_run_trial
    eng = _engine(engine)
    workers = max(1, int(workers or os.cpu_count() or 1))
    dicts = [s.as_dict() for s in specs]
    t0 = time.perf_counter()
    results: list[dict | None] = [None] * len(dicts)
    done = 0

    def note(i, r):
        nonlocal done
        results[i] = r
        done += 1
        if progress is not None:
            progress(done, len(dicts), r)

    if eng == "ray":
        import ray

        if not ray.is_initialized():
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(_safe_run)
        refs = {remote.remote(d): i for i, d in enumerate(dicts)}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                note(refs[ref], ray.get(ref))
    elif eng == "dask":
        from dask.distributed import Client, LocalCluster, as_completed

        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True) as cl, Client(cl) as client:
            futs = {client.submit(_safe_run, d, pure=False): i for i, d in enumerate(dicts)}
            for f in as_completed(futs):
                note(futs[f], f.result())
    elif workers == 1 or len(dicts) == 1:
        for i, d in enumerate(dicts):
            note(i, _safe_run(d))
    else:
        ctx = mp.get_context("spawn")  # no fork of a parent that may hold ONNX Runtime / Numba threads
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
            futs = {ex.submit(_safe_run, d): i for i, d in enumerate(dicts)}
            for f in cf.as_completed(futs):
                note(futs[f], f.result())
    return results, {"engine": eng, "workers": workers, "wall_s": time.perf_counter() - t0}


def stderr_progress(done: int, total: int, r: dict) -> None:
    """One line per finished trial on stderr."""
    tag = "ERROR " + r["error"] if r.get("error") else (
        f"err {r['final_error_um']:.1f} um" if r.get("final_error_um") is not None else f"{r.get('final_state')}")
    print(f"  [{done}/{total}] seed {r['seed']} {r['method']} p={r['p']} v={r['v_max_mm_s']}: "
          f"{'ok ' if r.get('success') else 'FAIL'} {tag} ({r.get('wall_s', 0):.1f} s)", file=sys.stderr, flush=True)
