"""Where a campaign's trials run: the engines (``local`` process pool, ``ray``, ``dask``; private or joined by
address) and the worker side of a trial (one at a time per worker process, the result as plain JSON data).

``retinject.experiments.campaign`` (the log, resume, progress, ``run_many``) is their one user; its docstring
describes the engines, the same-results rule and the failure handling.
"""
from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing as mp
import os
import socket
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass

#: record fields that are not a function of the spec: wall times and where / how the trial ran

# ---------------------------------------------------------------------------------------------- plain data
def _plain(o):
    """``json.dumps`` default: numpy scalars and arrays as Python numbers and lists, anything else as text."""
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    return str(o)


def plain(r: dict) -> dict:
    """The record as plain JSON data (what the log holds: a record read back equals the one returned)."""
    return json.loads(json.dumps(r, default=_plain))


ENGINES = ("auto", "local", "ray", "dask")
_TRIAL_LOCK = threading.Lock()  # one trial at a time per worker process (Dask workers may run several threads)


# ---------------------------------------------------------------------------------------------- worker side
def _safe_run_trial(spec_dict: dict) -> dict:
    """Default trial function: one lockstep trial; a trial that raises comes back as a record with ``error``."""
    from retinject.experiments.lockstep import TrialSpec, run_trial

    spec = TrialSpec(**spec_dict)
    try:
        return run_trial(spec)
    except Exception as e:  # reported per trial; the campaign goes on
        return {"spec": spec.as_dict(), "seed": spec.seed, "method": spec.method, "p": spec.p,
                "v_max_mm_s": spec.v_max_mm_s, "ablation": spec.ablation, "error": f"{type(e).__name__}: {e}",
                "traceback": traceback.format_exc(limit=6), "success": False}


def _worker_entry(fn, d: dict) -> dict:
    """What every engine runs on a worker: ``fn(d)`` (one at a time per process), its result as plain data with
    ``run.worker`` (host:pid). An exception of ``fn`` itself becomes an error record."""
    t0 = time.perf_counter()
    with _TRIAL_LOCK:
        try:
            r = fn(d)
        except Exception as e:
            r = {"spec": d, **{k: d[k] for k in ("seed", "method", "p", "v_max_mm_s", "ablation") if k in d},
                 "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=6), "success": False}
    r = plain(r)
    r.setdefault("wall_s", time.perf_counter() - t0)
    r["run"] = {"worker": f"{socket.gethostname()}:{os.getpid()}"}
    return r


# ---------------------------------------------------------------------------------------------- engines
@dataclass
class EngineChoice:
    """Where a campaign runs: ``name`` local|ray|dask|auto, ``address`` a Ray cluster to join (None: ``RAY_ADDRESS``
    or a private instance), ``scheduler`` a Dask scheduler to join (None: a private ``LocalCluster``).
    ``auto``: Ray with an address (or ``RAY_ADDRESS``), Dask with a scheduler, else local."""

    name: str = "local"
    address: str | None = None
    scheduler: str | None = None

    def resolved(self) -> "EngineChoice":
        if self.name not in ENGINES:
            raise ValueError(f"engine {self.name!r}: use one of {', '.join(ENGINES)}")
        address = self.address or (os.environ.get("RAY_ADDRESS") or None if self.name in ("ray", "auto") else None)
        name = self.name
        if name == "auto":
            name = "ray" if address else "dask" if self.scheduler else "local"
        if self.address and name != "ray":
            raise ValueError(f"--address {self.address} joins a Ray cluster: use it with --engine ray")
        if self.scheduler and name != "dask":
            raise ValueError(f"--scheduler {self.scheduler} joins a Dask scheduler: use it with --engine dask")
        if name == "ray":
            try:
                import ray  # noqa: F401
            except ImportError:
                raise ValueError("engine 'ray' asked for but Ray is not installed (pip install 'retinject[cluster]')") from None
        if name == "dask":
            try:
                import dask.distributed  # noqa: F401
            except ImportError:
                raise ValueError("engine 'dask' asked for but dask.distributed is not installed "
                                 "(pip install 'retinject[cluster]')") from None
        return EngineChoice(name, address if name == "ray" else None, self.scheduler if name == "dask" else None)


def _check_reachable(hostport: str, what: str, timeout_s: float = 5.0) -> None:
    """A quick TCP connect, so that a wrong address is a clear error instead of a long retry loop."""
    hp = hostport.split("://", 1)[-1]
    host, _, port = hp.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"{what} {hostport!r}: give HOST:PORT")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise ValueError(f"{what} {hostport}: cannot connect ({e})") from None


class _Lost(Exception):
    """The engine lost the trial (its worker died); retried once. ``started`` False: it costs no attempt,
    because it never ran (it was still queued in a local pool that broke) or because its worker was
    terminated by the pool's clean-up after another worker died (a bystander)."""

    started = True


class _InProcess:
    """One worker: the trials run here, one after the other."""

    name = "local"

    def __init__(self, workers: int) -> None:
        self.size = {"workers": 1, "nodes": 1}
        self._q: deque = deque()

    def capacity(self) -> int:
        return 1

    def window(self) -> int:
        return 1

    def submit(self, key, fn, d, alone: bool = False) -> None:
        self._q.append((key, fn, d))

    def next_done(self):
        key, fn, d = self._q.popleft()
        return key, _worker_entry(fn, d), None

    def close(self) -> None:
        self._q.clear()


_START_Q = None  # in a local pool's worker: where it says which trial it starts
_BYSTANDER = None  # in a local pool's worker: the pipe end where it says which trial SIGTERM cut short
_CURRENT = None  # in a local pool's worker: the key of the trial it runs


def _on_pool_sigterm(signum, frame) -> None:
    """A broken pool terminates its surviving workers (SIGTERM): the trial running here did not kill the
    pool, so say which it was (one small write on a pipe of its own: no lock that the interrupted code may
    hold) and exit."""
    key = _CURRENT
    if key is not None and _BYSTANDER is not None:
        try:
            _BYSTANDER.send(key)
        except Exception:  # the parent is gone: nobody to tell
            pass
    os._exit(128 + signum)


def _pool_init(q, bystander=None) -> None:
    global _START_Q, _BYSTANDER
    _START_Q = q
    _BYSTANDER = bystander
    if bystander is not None:
        import signal
        signal.signal(signal.SIGTERM, _on_pool_sigterm)


def _pool_noop() -> int:
    return os.getpid()


def _pool_entry(key, fn, d) -> dict:
    global _CURRENT
    _CURRENT = key
    try:
        if _START_Q is not None:
            _START_Q.put(key)
        return _worker_entry(fn, d)
    finally:
        _CURRENT = None


def _one_trial_child(fn, d, conn) -> None:
    """A retry's own process: one trial, its record back through the pipe."""
    conn.send(_worker_entry(fn, d))
    conn.close()


class _LocalPool:
    """A spawned process pool (no fork of a parent that may hold ONNX Runtime / Numba threads); a broken pool
    (a worker died) fails its trials in flight as lost and is replaced."""

    name = "local"

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.size = {"workers": workers, "nodes": 1}
        self._ex: cf.ProcessPoolExecutor | None = None
        self._futs: dict = {}
        self._one = None  # (key, process, pipe) of a retry running alone
        self._startq = None
        self._started: set = set()  # keys whose trial a pool worker began
        self._bystanders: set = set()  # keys whose worker the pool terminated after another worker died
        self._bystander_r = self._bystander_w = None  # the pipe the pool's workers report bystanders on
        self._pool_futs: set = set()  # the futures of the current pool

    def capacity(self) -> int:
        return self.workers

    def window(self) -> int:
        """No more in flight than workers: a broken pool fails every queued trial too, and only trials that
        ran may spend their retry."""
        return self.workers

    def submit(self, key, fn, d, alone: bool = False) -> None:
        if alone:  # a retry: its own process, not a pool (a pool just rebuilt after a break may fail it unrun)
            ctx = mp.get_context("spawn")
            r, w = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_one_trial_child, args=(fn, d, w), daemon=True)
            proc.start()
            w.close()
            self._one = (key, proc, r)
            return
        for _ in range(2):
            if self._ex is None:
                ctx = mp.get_context("spawn")
                self._startq = ctx.SimpleQueue()
                self._close_bystander_pipe()
                self._bystander_r, self._bystander_w = ctx.Pipe(duplex=False)
                self._ex = cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_pool_init,
                                                  initargs=(self._startq, self._bystander_w))
                self._pool_futs = set()
                # every worker started now, and one result from each: a spawn pool starts its workers one per
                # submission, and CPython 3.11's manager thread may wait on the sentinels of those it had
                # before the newest (it is woken before the worker is added), so a worker that dies could go
                # unnoticed until another trial ends. After these results it watches all of them.
                cf.wait([self._ex.submit(_pool_noop) for _ in range(self.workers)])
            try:
                fut = self._ex.submit(_pool_entry, key, fn, d)
                self._futs[fut] = key
                self._pool_futs.add(fut)
                return
            except cf.process.BrokenProcessPool:  # it broke after its last result came back: a fresh pool
                self._drop_pool()
        raise cf.process.BrokenProcessPool("a fresh process pool broke at once")

    def _drop_pool(self) -> None:
        ex, self._ex = self._ex, None  # the next submission starts a fresh pool
        if ex is not None:  # joined first: a new pool must not overlap the broken one's clean-up
            ex.shutdown(wait=True, cancel_futures=True)  # its workers have exited: their reports are in
        self._drain_started()
        self._drain_bystanders()

    def _drain_bystanders(self) -> None:
        r = self._bystander_r
        try:
            while r is not None and r.poll(0):
                self._bystanders.add(r.recv())
        except (EOFError, OSError):
            pass

    def _close_bystander_pipe(self) -> None:
        for c in (self._bystander_r, self._bystander_w):
            if c is not None:
                c.close()
        self._bystander_r = self._bystander_w = None

    def next_done(self):
        if self._one is not None:
            key, proc, r = self._one
            self._one = None
            try:
                return key, r.recv(), None
            except (EOFError, OSError) as e:
                proc.join(5)
                return key, None, _Lost(f"worker process died (exit code {proc.exitcode}; {type(e).__name__})")
            finally:
                r.close()
                proc.join(5)
        done, _ = cf.wait(list(self._futs), return_when=cf.FIRST_COMPLETED)
        f = next(iter(done))
        key = self._futs.pop(f)
        in_pool = f in self._pool_futs  # of the current pool (not of one already replaced)
        self._pool_futs.discard(f)
        try:
            r = f.result()
            self._drain_started()  # at most a window's worth between two drains: the pipe never fills
            self._started.discard(key)
            return key, r, None
        except cf.process.BrokenProcessPool as e:
            if self._ex is not None and in_pool:
                self._drop_pool()
            self._drain_started()
            bystander = key in self._bystanders
            self._bystanders.discard(key)
            lost = _Lost(f"worker process {'terminated after another died' if bystander else 'died'} ({e})")
            # a trial still queued in the broken pool did not run; a bystander did not break it
            lost.started = key in self._started and not bystander
            self._started.discard(key)
            return key, None, lost
        except Exception as e:  # pickling and the like: a failure of the engine, not of the trial
            return key, None, _Lost(f"{type(e).__name__}: {e}")

    def _drain_started(self) -> None:
        while self._startq is not None and not self._startq.empty():
            self._started.add(self._startq.get())

    def close(self) -> None:
        if self._one is not None:
            self._one[1].kill()
            self._one[1].join(5)
            self._one = None
        if self._ex is not None:
            self._ex.shutdown(wait=False, cancel_futures=True)
            self._ex = None
        self._close_bystander_pipe()


class _Cluster:
    def window(self) -> int:
        """Enough queued to keep every worker busy, few enough that records stream in as trials finish."""
        return 2 * self.capacity() + 1


class _Ray(_Cluster):
    name = "ray"

    def __init__(self, workers: int, address: str | None) -> None:
        import ray

        self.ray = ray
        self.address = address
        self._init = False  # whether this driver connected (and so disconnects) itself
        if address:
            if address not in ("auto", "local") and not address.startswith("ray://"):
                _check_reachable(address, "Ray cluster")
            try:  # joining: the cluster's own resources, no num_cpus
                ray.init(address=address, log_to_driver=False)
                self._init = True
            except Exception as e:
                raise ValueError(f"cannot join the Ray cluster at {address}: {type(e).__name__}: {e}") from None
        elif not ray.is_initialized():
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
            self._init = True
        self._remote = ray.remote(_worker_entry).options(num_cpus=1, max_retries=0)
        self._refs: dict = {}
        self._t_size = 0.0
        self.capacity()

    def capacity(self) -> int:
        now = time.monotonic()
        if now - self._t_size > 30.0:  # a cluster may grow or shrink
            self._t_size = now
            cpus = int(self.ray.cluster_resources().get("CPU", 1))
            nodes = sum(1 for n in self.ray.nodes() if n.get("Alive"))
            self.size = {"workers": max(1, cpus), "nodes": nodes}
        return self.size["workers"]

    def submit(self, key, fn, d, alone: bool = False) -> None:
        self._refs[self._remote.remote(fn, d)] = key

    def next_done(self):
        ready, _ = self.ray.wait(list(self._refs), num_returns=1)
        ref = ready[0]
        key = self._refs.pop(ref)
        try:
            return key, self.ray.get(ref), None
        except Exception as e:  # WorkerCrashedError, NodeDiedError, ... (trial exceptions never get here)
            return key, None, _Lost(f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")

    def close(self) -> None:
        for ref in self._refs:
            try:
                self.ray.cancel(ref, force=True)
            except Exception:
                pass
        self._refs.clear()
        if self._init:
            self.ray.shutdown()  # joined: disconnects this driver only; private: stops the instance


class _Dask(_Cluster):
    name = "dask"

    def __init__(self, workers: int, scheduler: str | None) -> None:
        from dask.distributed import Client, LocalCluster, as_completed

        self.address = scheduler
        self._cluster = None
        if scheduler:
            _check_reachable(scheduler, "Dask scheduler")
            try:
                self.client = Client(scheduler, timeout=20)
            except Exception as e:
                raise ValueError(f"cannot join the Dask scheduler at {scheduler}: {type(e).__name__}: {e}") from None
        else:
            self._cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                         dashboard_address=None)
            self.client = Client(self._cluster)
        self._ac = as_completed()
        self._futs: dict = {}
        self._n = 0
        self._t_size = 0.0
        if self.capacity() == 0:
            self.client.wait_for_workers(1, timeout=60)
            self._t_size = 0.0
            self.capacity()

    def capacity(self) -> int:
        now = time.monotonic()
        if now - self._t_size > 30.0:
            self._t_size = now
            ws = self.client.scheduler_info(n_workers=-1).get("workers", {}) if _accepts_n_workers(self.client) \
                else self.client.scheduler_info().get("workers", {})
            self.size = {"workers": len(ws), "threads": sum(int(w.get("nthreads", 1)) for w in ws.values()),
                         "nodes": len({w.get("host") for w in ws.values()})}
        return self.size["workers"]  # one trial at a time per worker process (_TRIAL_LOCK)

    def submit(self, key, fn, d, alone: bool = False) -> None:
        self._n += 1
        f = self.client.submit(_worker_entry, fn, d, pure=False, key=f"trial-{key}-{os.getpid()}-{self._n}")
        self._futs[f.key] = key
        self._ac.add(f)

    def next_done(self):
        f = next(self._ac)
        key = self._futs.pop(f.key)
        try:
            return key, f.result(), None
        except Exception as e:  # KilledWorker (the scheduler gave up after its own retries), lost connection ...
            return key, None, _Lost(f"{type(e).__name__}: {e}")
        finally:
            f.release()

    def close(self) -> None:
        try:
            self.client.close()
        finally:
            if self._cluster is not None:
                self._cluster.close()


def _accepts_n_workers(client) -> bool:
    import inspect

    try:
        return "n_workers" in inspect.signature(client.scheduler_info).parameters
    except (TypeError, ValueError):
        return False


def _start_engine(choice: EngineChoice, workers: int, n_todo: int):
    if choice.name == "ray":
        return _Ray(workers, choice.address)
    if choice.name == "dask":
        return _Dask(workers, choice.scheduler)
    if workers == 1 or n_todo <= 1:
        return _InProcess(workers)
    return _LocalPool(min(workers, n_todo))
