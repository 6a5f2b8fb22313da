"""Running many trials: on local processes (the default), or on a Ray or Dask cluster, a private one or one that
already runs (joined by address). No scheduler of our own: the engines only map a trial function over plain
trial specifications (dicts); results come back in spec order.

* **Engines.** ``local``: one process per worker (``concurrent.futures.ProcessPoolExecutor``, spawn; one
  worker runs in this process). ``ray``: ``ray.init(address=ADDR)`` joins a running cluster (``--address`` or
  ``RAY_ADDRESS``; no ``num_cpus`` when joining), else a private instance with ``num_cpus=workers``.
  ``dask``: ``Client(tcp://HOST:PORT)`` joins a running scheduler, else a private ``LocalCluster``. Workers need
  only the installed package: a trial's specification and its result are plain data (the result goes through
  JSON before it leaves the worker), and the trial finds the shipped model and configuration through the
  package, never through the working directory. One trial at a time per worker process (a lock: a Dask worker
  started with ``--nthreads 2`` runs its trials one after the other, because a process shares its perception).
* **The same results everywhere.** Lockstep trials share nothing (their own simulated clock, CAN channel, world
  and perception state), so a trial's record is a function of its spec alone, wherever and in whatever order
  it runs; ``comparable(record)`` drops the fields that are not (``VOLATILE``: wall times, where it ran).
  Real-time trials (the whole daemon) are never run in parallel (see ``targeting.run_realtime``).
* **Resumable, append-only.** With ``out_dir``, every finished trial is appended to ``out_dir/trials.jsonl`` as
  it arrives (one ``write`` of one line, then ``fsync``), with ``spec_hash`` (sha256 of the spec's canonical
  JSON) naming its trial. ``resume=True`` reads that file, runs only the specs not in it, and returns every
  spec's record (the file's and the new ones) in spec order, so the tables are rebuilt from the file. A SIGKILL
  at any moment loses at most the trials in flight; a torn last line (killed inside a ``write``) is skipped and
  closed with a newline before the next append; nothing already written is ever rewritten. One session at a
  time writes a directory (``flock`` on ``out_dir/.campaign.lock``).
* **Failures.** A trial that raises comes back as a record with ``error`` (and the campaign goes on). A lost
  worker (the process died, the node left, the pool broke) is retried once, alone (nothing else in flight, so
  that a trial that kills its worker cannot take a bystander's retry with it); lost twice, it is recorded with
  ``error`` and ``run.lost`` (``resume`` tries those again). In the local pool, a trial that was still queued
  when the pool broke, or whose worker the broken pool terminated (SIGTERM: it did not die by itself), spends
  no attempt and goes back in the queue.
* **Progress**: a tqdm bar with ETA on a terminal, else one line every N trials (trials/minute, ETA); every
  trial error is reported when it arrives. ``out_dir/campaign.json``: engine, address, cluster size, wall time,
  trials per minute, per session (a resumed campaign has several).
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import sys
import time
from collections import deque
from pathlib import Path

#: record fields that are not a function of the spec: wall times and where / how the trial ran

from retinject.experiments.engines import ENGINES, EngineChoice, _plain, _safe_run_trial, _start_engine, plain  # noqa: F401 (ENGINES: part of the API)

VOLATILE = ("wall_s", "perception_wall_ms_p50", "run")
LOG_NAME = "trials.jsonl"
META_NAME = "campaign.json"


# ---------------------------------------------------------------------------------------------- plain data


def spec_hash(d: dict) -> str:
    """The trial's identity: sha256 of the spec's canonical JSON (sorted keys), 16 hex digits."""
    s = json.dumps(d, sort_keys=True, separators=(",", ":"), default=_plain)
    return hashlib.sha256(s.encode()).hexdigest()[:16]


def comparable(r: dict) -> dict:
    """The part of a record that is a function of its spec (drops ``VOLATILE``)."""
    return {k: v for k, v in r.items() if k not in VOLATILE}


def _utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------------------------------------- the log
class TrialLog:
    """``trials.jsonl``: one JSON record per finished trial, appended and fsynced as it arrives. Never rewritten:
    a torn last line (a kill inside a write) is skipped when read and closed with a newline before the next
    append; a later record of the same spec hash (a retried lost trial) supersedes an earlier one."""

    def __init__(self, path) -> None:
        self.path = Path(path)
        self.torn = 0  # unreadable lines (torn writes of killed sessions)
        self._fd: int | None = None
        self._close_line = False

    def load(self) -> dict[str, dict]:
        """spec hash -> its last record."""
        self.torn = 0
        self._close_line = False
        if not self.path.exists():
            return {}
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            self._close_line = True
        out: dict[str, dict] = {}
        for ln in data.split(b"\n"):
            if not ln.strip():
                continue
            try:
                r = json.loads(ln)
                h = r["spec_hash"]
            except (ValueError, KeyError, TypeError):
                self.torn += 1
                continue
            out[h] = r
        return out

    def open(self) -> None:
        new = not self.path.exists()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        if new:  # the directory entry too, so that a crash right after cannot lose the file
            dfd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        if self._close_line:
            self._write(b"\n")
            self._close_line = False

    def _write(self, b: bytes) -> None:
        mv = memoryview(b)
        while mv:
            n = os.write(self._fd, mv)
            mv = mv[n:]
        os.fsync(self._fd)

    def append(self, r: dict) -> None:
        self._write((json.dumps(r, default=_plain) + "\n").encode())

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def load_records(out_dir) -> dict[str, dict]:
    """The records of a campaign directory's log (spec hash -> record)."""
    return TrialLog(Path(out_dir) / LOG_NAME).load()


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, default=_plain)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _lock_dir(out: Path) -> int:
    """An exclusive lock on ``out/.campaign.lock`` for this session (two campaigns must not append to one log)."""
    import fcntl

    fd = os.open(out / ".campaign.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise ValueError(f"another campaign is running in {out} (it holds {out / '.campaign.lock'})") from None
    return fd


def _unlock(fd) -> None:
    if fd is not None:
        os.close(fd)  # closing releases the flock


# ---------------------------------------------------------------------------------------------- progress
def describe(r: dict) -> str:
    """One trial in a few words (targeting records; other records: seed and state)."""
    if r.get("error"):
        tag = "ERROR " + str(r["error"])
    elif r.get("final_error_um") is not None:
        tag = f"err {r['final_error_um']:.1f} um"
    else:
        tag = str(r.get("final_state"))
    who = " ".join(str(x) for x in (f"seed {r.get('seed')}", r.get("method"),
                                    f"p={r['p']}" if "p" in r else None,
                                    f"v={r['v_max_mm_s']}" if "v_max_mm_s" in r else None) if x)
    return f"{who}: {'ok ' if r.get('success') else 'FAIL'} {tag} ({r.get('wall_s') or 0:.1f} s)"


def _hms(s: float | None) -> str:
    if s is None or not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class Progress:
    """tqdm with ETA when ``stream`` is a terminal, else one line every ``every`` trials (default: about 20 lines
    over the campaign, every trial for up to 20); trial errors are always reported."""

    def __init__(self, total: int, already: int = 0, every: int | None = None, stream=None, tty: bool | None = None) -> None:
        self.stream = stream or sys.stderr
        self.total, self.already = total, already
        self.todo = total - already
        self.every = max(1, int(every)) if every else max(1, min(50, self.todo // 20))
        self.n = 0
        self.errors = 0
        self.t0 = time.perf_counter()
        self.bar = None
        tty = self.stream.isatty() if tty is None and hasattr(self.stream, "isatty") else bool(tty)
        if tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=already, unit="trial", file=self.stream, dynamic_ncols=True,
                            smoothing=0.1)

    def rate_per_min(self) -> float | None:
        dt = time.perf_counter() - self.t0
        return self.n / dt * 60.0 if self.n and dt > 0 else None

    def update(self, r: dict) -> None:
        self.n += 1
        err = bool(r.get("error"))
        self.errors += err
        if self.bar is not None:
            self.bar.update(1)
            if self.errors:
                self.bar.set_postfix(errors=self.errors)
            if err:
                self.bar.write(f"  trial error: {describe(r)}", file=self.stream)
            return
        if err or self.n % self.every == 0 or self.n == self.todo:
            rate = self.rate_per_min()
            eta = (self.todo - self.n) / rate * 60.0 if rate else None
            print(f"  [{self.already + self.n}/{self.total}] {describe(r)} | {rate or 0:.1f} trials/min, "
                  f"ETA {_hms(eta)}" + (f", {self.errors} errors" if self.errors else ""),
                  file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ---------------------------------------------------------------------------------------------- the campaign
def _engine_choice(engine) -> EngineChoice:
    if isinstance(engine, EngineChoice):
        return engine.resolved()
    if isinstance(engine, dict):
        return EngineChoice(**engine).resolved()
    return EngineChoice(str(engine)).resolved()


def run_many(specs: list, workers: int | None = None, engine="local", progress=None, fn=None, *,
             out_dir=None, resume: bool = False, meta: dict | None = None, retries: int = 1,
             progress_every: int | None = None, quiet: bool = False) -> tuple[list[dict], dict]:
    """Run the trial specs (objects with ``as_dict()``, or dicts); returns (records in spec order, info).

    ``engine``: a name (local|ray|dask|auto) or an ``EngineChoice`` (with the address to join); ``workers``:
    local processes or the size of a private Ray/Dask instance (default: CPU cores); ``fn``: a module-level
    function of a spec dict (default: a lockstep ``run_trial``, errors caught). ``out_dir``: append every record
    to ``out_dir/trials.jsonl`` and write ``out_dir/campaign.json``; ``resume``: run only the specs not yet in
    the log (without it an earlier log is moved to ``trials.jsonl.old``). ``progress``: an extra callback
    ``(done, total, record)`` per trial instead of our own ``Progress``; ``quiet``: no progress at all. ``info``: engine, address, workers,
    nodes, wall_s, trials_run, trials_resumed, trials_per_min, errors, retried, lost."""
    fn = fn or _safe_run_trial
    choice = _engine_choice(engine)
    workers = max(1, int(workers or os.cpu_count() or 1))
    dicts = [s if isinstance(s, dict) else s.as_dict() for s in specs]
    hashes = [spec_hash(d) for d in dicts]
    by_hash: dict[str, dict] = {}
    for h, d in zip(hashes, dicts):
        by_hash.setdefault(h, d)  # the same spec twice is the same trial
    log = None
    known: dict[str, dict] = {}
    out = Path(out_dir) if out_dir is not None else None
    sessions: list = []
    lock_fd = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        lock_fd = _lock_dir(out)
        log = TrialLog(out / LOG_NAME)
        if resume:
            known = {h: r for h, r in log.load().items() if h in by_hash}
            try:
                sessions = list(json.loads((out / META_NAME).read_text()).get("sessions", []))
            except (OSError, ValueError, AttributeError):
                sessions = []
    # lost twice in an earlier session: try again; trials that raised keep their record (a function of the spec)
    done = {h: r for h, r in known.items() if not (r.get("run") or {}).get("lost")}
    todo = [h for h in dict.fromkeys(hashes) if h not in done]
    t0 = time.perf_counter()  # the session's wall time includes the engine's start (and joining)
    started = _utc()
    # the engine first: a cluster that cannot be joined leaves the output directory as it was
    try:
        eng = _start_engine(choice, workers, len(todo)) if todo else None
    except BaseException:
        _unlock(lock_fd)
        raise
    if out is not None and not resume and log.path.exists():
        os.replace(log.path, log.path.with_name(LOG_NAME + ".old"))
        print(f"campaign: a new campaign in {out}: the earlier {LOG_NAME} is now {LOG_NAME}.old "
              "(--resume continues a campaign instead)", file=sys.stderr)
    session = {"started_utc": started, "engine": choice.name, "address": choice.address or choice.scheduler,
               "trials_resumed": len(done), "trials_to_run": len(todo), "torn_lines": log.torn if log else 0}
    info = {"engine": choice.name, "address": choice.address or choice.scheduler, "workers": 0, "nodes": 0,
            "trials": len(dicts), "trials_resumed": len(done), "trials_run": 0, "errors": 0, "retried": 0, "lost": 0,
            "torn_lines": log.torn if log else 0}

    def write_meta(state: str) -> None:
        if out is None:
            return
        wall = time.perf_counter() - t0
        s = dict(session, wall_s=wall, trials_run=info["trials_run"], state=state,
                 trials_per_min=info["trials_run"] / wall * 60.0 if wall > 0 and info["trials_run"] else None,
                 workers=info["workers"], nodes=info["nodes"], cluster=info.get("cluster"))
        allsess = sessions + [s]
        _write_json_atomic(out / META_NAME, {
            "state": state, "engine": choice.name, "address": choice.address or choice.scheduler,
            "cluster": info.get("cluster"), "workers": info["workers"], "nodes": info["nodes"],
            "trials": len(dicts), "unique_trials": len(by_hash), "trials_done": len(done),
            "errors": sum(bool(r.get("error")) for r in done.values()),
            "wall_s": wall, "trials_per_min": s["trials_per_min"],
            "wall_s_all_sessions": sum(x.get("wall_s") or 0.0 for x in allsess),
            "log": LOG_NAME, "meta": meta or {}, "sessions": allsess})

    prog = None if (quiet or progress is not None) else Progress(len(by_hash), len(done), every=progress_every)
    state = "interrupted"
    try:
        if eng is not None:
            info["workers"] = eng.size.get("workers")
            info["nodes"] = eng.size.get("nodes")
            info["cluster"] = dict(eng.size)
        write_meta("running")
        if log is not None:
            log.open()
        queue = deque(todo)
        retry_q: deque = deque()
        attempts = {h: 0 for h in todo}
        unrun = {h: 0 for h in todo}
        inflight = 0
        n_done = len(done)
        while queue or retry_q or inflight:
            if retry_q:  # a lost trial runs again alone
                if inflight == 0:
                    h = retry_q.popleft()
                    attempts[h] += 1
                    eng.submit(h, fn, by_hash[h], alone=True)
                    inflight += 1
            else:
                cap = eng.window()
                while queue and inflight < cap:
                    h = queue.popleft()
                    attempts[h] += 1
                    eng.submit(h, fn, by_hash[h])
                    inflight += 1
            h, r, exc = eng.next_done()
            inflight -= 1
            if exc is not None:
                if not exc.started and unrun[h] < 3:  # never ran: queued again, no attempt spent
                    unrun[h] += 1
                    attempts[h] -= 1
                    queue.appendleft(h)
                    continue
                if attempts[h] <= retries:
                    info["retried"] += 1
                    print(f"campaign: trial {h} lost ({exc}); retrying it once", file=sys.stderr, flush=True)
                    retry_q.append(h)
                    continue
                info["lost"] += 1
                d = by_hash[h]
                r = plain({"spec": d, **{k: d[k] for k in ("seed", "method", "p", "v_max_mm_s", "ablation") if k in d},
                           "error": f"worker lost {attempts[h]} times: {exc}", "success": False})
                r["run"] = {"lost": True}
            r["spec_hash"] = h
            r["run"] = dict(r.get("run") or {}, attempts=attempts[h], engine=choice.name, finished_utc=_utc())
            if log is not None:
                log.append(r)
            done[h] = r
            n_done += 1
            info["trials_run"] += 1
            info["errors"] += bool(r.get("error"))
            if prog is not None:
                prog.update(r)
            if progress is not None:
                progress(n_done, len(by_hash), r)
        state = "complete"
    finally:
        if prog is not None:
            prog.close()
        if log is not None:
            log.close()
        try:
            if eng is not None:
                eng.close()
        finally:
            info["wall_s"] = time.perf_counter() - t0
            info["trials_per_min"] = info["trials_run"] / info["wall_s"] * 60.0 if info["trials_run"] else None
            try:
                write_meta(state)
            finally:
                _unlock(lock_fd)
    results = [done[h] for h in hashes]
    return results, info


def stderr_progress(done: int, total: int, r: dict) -> None:
    """One line per finished trial on stderr."""
    print(f"  [{done}/{total}] {describe(r)}", file=sys.stderr, flush=True)
