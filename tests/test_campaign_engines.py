"""Campaigns (``retinject.experiments.campaign``): the append-only trial log and resume, failures recorded or
retried, progress, and campaigns joined to real Ray and Dask clusters started outside the command (separate
processes on loopback, ``tests/clusters.py``), whose per-trial records must equal the local run's."""
from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import clusters
from retinject.experiments import campaign
from retinject.experiments.campaign import EngineChoice, Progress, TrialLog, comparable, run_many, spec_hash

ROOT = Path(__file__).resolve().parents[1]
# a cheap lockstep trial (ground-truth estimates, lag stage, short hold): ~0.5-3 s
CHEAP = ["--methods", "virtual_layer", "--p", "0.6", "--vmax", "0.4", "--estimates", "truth", "--robot", "lag",
         "--set", "pump.volume_ul=5", "--set", "control.hold_s=0.5", "--no-report"]


# ---------------------------------------------------------------------------------------------- helpers
def _double(d: dict) -> dict:
    """A cheap trial function: plain data in, plain data out."""
    if d.get("raise"):
        raise RuntimeError(f"trial {d['seed']} raised")
    return {"seed": d["seed"], "value": d["seed"] * 2, "wall_s": 0.0}


def _crashy(d: dict) -> dict:
    """Kills its worker process: always, or the first one or two times (a marker file counts them).
    ``started``: a file it creates when it starts, and ``first_sleep_s`` how long it then takes if the file was
    not there yet (its first run); ``after``: a file it waits for (up to 60 s) first."""
    if d.get("started"):
        first = not Path(d["started"]).exists()
        Path(d["started"]).write_text("1")
        if first:
            time.sleep(d.get("first_sleep_s", 0.0))
    if d.get("after"):
        t_end = time.monotonic() + 60.0
        while not Path(d["after"]).exists() and time.monotonic() < t_end:
            time.sleep(0.01)
    if d.get("crash") == "always":
        os._exit(3)
    if d.get("crash") in ("once", "twice"):
        m = Path(d["marker"])
        n = int(m.read_text()) if m.exists() else 0
        if n < (1 if d["crash"] == "once" else 2):
            m.write_text(str(n + 1))
            os._exit(3)
    return {"seed": d["seed"], "value": d["seed"] * 2}


def _cli(args, env_extra=None, **kw):
    env = clusters.env_for_workers()
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-m", "retinject.cli", "experiment", "targeting", *args],
                          capture_output=True, text=True, env=env, cwd=kw.pop("cwd", None), timeout=kw.pop("timeout", 900))


def _last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def _records(out_dir: Path) -> dict:
    """spec hash -> the record without its volatile fields."""
    return {h: comparable(r) for h, r in TrialLog(Path(out_dir) / "trials.jsonl").load().items()}


# ---------------------------------------------------------------------------------------------- the log
def test_spec_hash_names_the_spec_not_its_key_order():
    a = {"seed": 1, "p": 0.6, "overrides": {"x.a": 1, "x.b": 2}}
    b = {"overrides": {"x.b": 2, "x.a": 1}, "p": 0.6, "seed": 1}
    assert spec_hash(a) == spec_hash(b)
    assert spec_hash(a) != spec_hash({**a, "seed": 2}) != spec_hash({**a, "p": 0.4})
    assert len(spec_hash(a)) == 16


def test_log_skips_a_torn_last_line_and_never_rewrites(tmp_path):
    log = TrialLog(tmp_path / "trials.jsonl")
    log.open()
    log.append({"spec_hash": "a", "v": 1})
    log.append({"spec_hash": "b", "v": 2})
    log.close()
    with open(log.path, "ab") as f:  # a kill inside a write
        f.write(b'{"spec_hash": "c", "v"')
    before = log.path.read_bytes()
    got = log.load()
    assert set(got) == {"a", "b"} and log.torn == 1
    log.open()
    log.append({"spec_hash": "c", "v": 3})
    log.close()
    data = log.path.read_bytes()
    assert data.startswith(before)  # append-only: the fragment stays, closed by a newline
    got = log.load()
    assert {h: r["v"] for h, r in got.items()} == {"a": 1, "b": 2, "c": 3} and log.torn == 1


def test_bad_lines_and_records_without_a_hash_are_skipped(tmp_path):
    p = tmp_path / "trials.jsonl"
    p.write_text('not json\n{"no_hash": 1}\n[1, 2]\n{"spec_hash": "z", "v": 9}\n\n')
    log = TrialLog(p)
    assert list(log.load()) == ["z"] and log.torn == 3


# ---------------------------------------------------------------------------------------------- run_many
def test_resume_runs_only_the_missing_specs_and_returns_every_record_in_spec_order(tmp_path):
    specs = [{"seed": i} for i in range(6)]
    full, _ = run_many(specs, workers=1, fn=_double, quiet=True)
    out = tmp_path / "c"
    run_many(specs[:4], workers=1, fn=_double, out_dir=out, quiet=True)
    res, info = run_many(specs, workers=1, fn=_double, out_dir=out, resume=True, quiet=True)
    assert info["trials_resumed"] == 4 and info["trials_run"] == 2
    assert [comparable(r) for r in res] == [comparable(r) for r in full]
    assert len((out / "trials.jsonl").read_text().splitlines()) == 6
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["state"] == "complete" and meta["trials_done"] == 6 and len(meta["sessions"]) == 2
    # nothing left: a third session runs nothing and starts no engine
    res2, info2 = run_many(specs, workers=1, fn=_double, out_dir=out, resume=True, quiet=True)
    assert info2["trials_run"] == 0 and [comparable(r) for r in res2] == [comparable(r) for r in full]


def test_a_new_campaign_keeps_the_old_log_aside(tmp_path):
    run_many([{"seed": 1}], workers=1, fn=_double, out_dir=tmp_path, quiet=True)
    run_many([{"seed": 2}], workers=1, fn=_double, out_dir=tmp_path, quiet=True)
    assert [json.loads(x)["seed"] for x in (tmp_path / "trials.jsonl.old").read_text().splitlines()] == [1]
    assert [json.loads(x)["seed"] for x in (tmp_path / "trials.jsonl").read_text().splitlines()] == [2]


def test_two_campaigns_cannot_write_one_directory(tmp_path):
    fd = campaign._lock_dir(tmp_path)
    try:
        with pytest.raises(ValueError, match="another campaign is running"):
            run_many([{"seed": 1}], workers=1, fn=_double, out_dir=tmp_path, quiet=True)
    finally:
        campaign._unlock(fd)
    run_many([{"seed": 1}], workers=1, fn=_double, out_dir=tmp_path, quiet=True)  # released: fine now


def test_the_same_spec_twice_is_one_trial():
    res, info = run_many([{"seed": 3}, {"seed": 3}], workers=1, fn=_double, quiet=True)
    assert info["trials_run"] == 1 and res[0] is res[1] and res[0]["value"] == 6


def test_a_trial_that_raises_is_recorded_and_the_campaign_goes_on(tmp_path):
    specs = [{"seed": 0}, {"seed": 1, "raise": True}, {"seed": 2}]
    res, info = run_many(specs, workers=1, fn=_double, out_dir=tmp_path, quiet=True)
    assert [r.get("value") for r in res] == [0, None, 4]
    assert "RuntimeError: trial 1 raised" in res[1]["error"] and "Traceback" in res[1]["traceback"]
    assert info["errors"] == 1
    # a trial's own error is a function of its spec: resume keeps it instead of running it again
    _, info2 = run_many(specs, workers=1, fn=_double, out_dir=tmp_path, resume=True, quiet=True)
    assert info2["trials_run"] == 0


def test_a_lost_worker_is_retried_once_alone(tmp_path):
    specs = [{"seed": 0}, {"seed": 1, "crash": "once", "marker": str(tmp_path / "m1")}, {"seed": 2},
             {"seed": 3, "crash": "twice", "marker": str(tmp_path / "m3")}, {"seed": 4}, {"seed": 5}]
    res, info = run_many(specs, workers=2, fn=_crashy, out_dir=tmp_path / "c", quiet=True)
    by = {r["seed"]: r for r in res}
    assert by[1].get("value") == 2 and by[1]["run"]["attempts"] == 2, [(r["seed"], r.get("value"), r["run"]) for r in res]
    assert "worker lost 2 times" in by[3]["error"] and by[3]["run"]["lost"]
    for s in (0, 2, 4, 5):  # bystanders of a crash get their retry and succeed
        assert by[s]["value"] == 2 * s and not by[s].get("error")
    assert info["lost"] == 1 and info["retried"] >= 2
    # a trial lost twice is tried again by resume (the marker now lets it through)
    res2, info2 = run_many(specs, workers=2, fn=_crashy, out_dir=tmp_path / "c", resume=True, quiet=True)
    assert info2["trials_run"] == 1 and res2[3]["value"] == 6 and not res2[3].get("error")
    assert [r["value"] for r in res2] == [0, 2, 4, 6, 8, 10]


def test_a_trial_whose_worker_the_broken_pool_terminated_spends_no_attempt(tmp_path):
    """Seed 0 is running when seed 1 kills its own worker; the pool then terminates seed 0's worker. Seed 0
    did not break the pool: it runs again with no attempt spent (so a bystander keeps its own retry)."""
    s0 = str(tmp_path / "s0")
    specs = [{"seed": 0, "started": s0, "first_sleep_s": 30.0}, {"seed": 1, "crash": "always", "after": s0}]
    res, info = run_many(specs, workers=2, fn=_crashy, out_dir=tmp_path / "c", quiet=True)
    by = {r["seed"]: r for r in res}
    assert by[0]["value"] == 0 and not by[0].get("error") and by[0]["run"]["attempts"] == 1, by[0]
    assert by[1]["run"]["lost"] and "worker lost 2 times" in by[1]["error"]
    assert info["lost"] == 1 and info["retried"] == 1


def test_progress_without_a_terminal_prints_every_n_trials_and_every_error():
    s = io.StringIO()
    p = Progress(total=7, already=2, every=2, stream=s, tty=False)
    for i in range(5):
        p.update({"seed": i, "success": True, "final_error_um": 1.0} if i != 2 else {"seed": i, "error": "boom"})
    lines = s.getvalue().splitlines()
    assert [ln.split("]")[0].strip() for ln in lines] == ["[4/7", "[5/7", "[6/7", "[7/7"]
    assert "ERROR boom" in lines[1] and "trials/min" in lines[0] and "ETA" in lines[0]
    assert "1 errors" in lines[-1]


@pytest.mark.parametrize("choice, msg", [
    (EngineChoice("local", address="127.0.0.1:1"), "--engine ray"),
    (EngineChoice("ray", scheduler="tcp://127.0.0.1:1"), "--engine dask"),
    (EngineChoice("slurm"), "engine 'slurm'"),
])
def test_engine_choices_that_make_no_sense_are_refused(choice, msg):
    with pytest.raises(ValueError, match=msg):
        choice.resolved()


def _have_ray() -> bool:
    """Ray comes with the ``cluster`` extra, not with ``test`` (CI installs ``test``)."""
    import importlib.util

    try:
        return importlib.util.find_spec("ray") is not None
    except (ImportError, ValueError):
        return False


def test_auto_and_ray_address_from_the_environment(monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:6379")
    if _have_ray():
        assert EngineChoice("ray").resolved().address == "127.0.0.1:6379"
        assert EngineChoice("auto").resolved().name == "ray"
    else:  # without Ray, asking for it is a clear error that names the extra
        for name in ("ray", "auto"):
            with pytest.raises(ValueError, match=r"Ray is not installed \(pip install 'retinject\[cluster\]'\)"):
                EngineChoice(name).resolved()
    monkeypatch.delenv("RAY_ADDRESS")
    assert EngineChoice("auto").resolved().name == "local"
    assert EngineChoice("auto", scheduler="tcp://127.0.0.1:1").resolved().name == "dask"


def test_an_unreachable_cluster_is_a_clear_error_and_leaves_the_directory_alone(tmp_path):
    port = clusters.free_port()
    (tmp_path / "trials.jsonl").write_text('{"spec_hash": "x"}\n')
    t0 = time.monotonic()
    with pytest.raises(ValueError, match="cannot connect"):
        run_many([{"seed": 1}], fn=_double, engine=EngineChoice("dask", scheduler=f"tcp://127.0.0.1:{port}"),
                 out_dir=tmp_path, quiet=True)
    with pytest.raises(ValueError, match="cannot connect" if _have_ray() else "Ray is not installed"):
        run_many([{"seed": 1}], fn=_double, engine=EngineChoice("ray", address=f"127.0.0.1:{port}"),
                 out_dir=tmp_path, quiet=True)
    assert time.monotonic() - t0 < 30.0
    assert (tmp_path / "trials.jsonl").read_text() == '{"spec_hash": "x"}\n'
    assert not (tmp_path / "campaign.json").exists()
    run_many([{"seed": 1}], workers=1, fn=_double, out_dir=tmp_path, quiet=True)  # and the lock was released


@pytest.mark.parametrize("argv, msg", [
    (["--engine", "local", "--address", "127.0.0.1:1"], "--engine ray"),
    (["--engine", "dask", "--scheduler", "tcp://127.0.0.1:1"], "cannot connect"),
    (["--resume", "/nonexistent/campaign"], "no campaign there"),
    (["--engine", "dask", "--mode", "realtime"], "one at a time"),
])
def test_bad_engine_and_resume_options_give_one_line_errors(argv, msg, capsys, tmp_path):
    from retinject.cli import main

    rc = main(["experiment", "targeting", *CHEAP, "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and msg in err and "Traceback" not in err


def test_resume_refuses_changed_campaign_options(tmp_path, capsys):
    from retinject.cli import main

    assert main(["experiment", "targeting", *CHEAP, "--trials", "1", "--workers", "1", "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    rc = main(["experiment", "targeting", "--resume", str(tmp_path), "--trials", "3"])
    err = capsys.readouterr().err
    assert rc == 2 and "leave out --trials" in err
    assert main(["experiment", "targeting", "--resume", str(tmp_path), "--json"]) == 0
    s = _last_json(capsys.readouterr().out)
    assert s["trials_resumed"] == 1 and s["trials_run"] == 0 and s["trials"] == 1


# ---------------------------------------------------------------------------------------------- SIGKILL + resume
def _kill_when(proc: subprocess.Popen, log: Path, n_lines: int, timeout_s: float) -> int:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise AssertionError(f"the campaign ended before it was killed: {proc.stderr.read()[-2000:]}")
        if log.exists() and log.read_bytes().count(b"\n") >= n_lines:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
            return log.read_bytes().count(b"\n")
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    raise AssertionError("no trial finished in time")


def _sigkill_and_resume(tmp_path: Path, opts: list, kill_after: int, resume_opts=(), timeout_s=600.0):
    """Uninterrupted campaign vs one SIGKILLed after ``kill_after`` trials (plus a torn line) and resumed."""
    full, part = tmp_path / "full", tmp_path / "part"
    r = _cli([*opts, "--out", str(full), "--json"])
    assert r.returncode == 0, r.stderr[-3000:]
    proc = subprocess.Popen([sys.executable, "-m", "retinject.cli", "experiment", "targeting", *opts, "--out", str(part)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=clusters.env_for_workers(),
                            start_new_session=True)
    try:
        n = _kill_when(proc, part / "trials.jsonl", kill_after, timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stderr.close()
    total = len(full.joinpath("trials.jsonl").read_text().splitlines())
    assert kill_after <= n < total
    with open(part / "trials.jsonl", "ab") as f:  # as if the kill came inside a write
        f.write(b'{"spec_hash": "0123456789abcdef", "seed": 9')
    r = _cli(["--resume", str(part), *resume_opts, "--json"])
    assert r.returncode == 0, r.stderr[-3000:]
    s = _last_json(r.stdout)
    assert s["trials_resumed"] == n and s["trials_run"] == total - n
    assert (part / "cells.csv").read_text() == (full / "cells.csv").read_text()
    assert _records(part) == _records(full)
    meta = json.loads((part / "campaign.json").read_text())
    assert meta["state"] == "complete" and meta["sessions"][0]["state"] == "running"  # killed: never closed
    assert meta["sessions"][-1]["torn_lines"] == 1
    return s


def test_sigkilled_campaign_resumed_gives_the_uninterrupted_table(tmp_path):
    _sigkill_and_resume(tmp_path, [*CHEAP, "--trials", "4", "--workers", "1"], kill_after=2)


# ---------------------------------------------------------------------------------------------- joined clusters
@pytest.fixture(scope="module")
def cheap_local(tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    r = _cli([*CHEAP, "--trials", "2", "--workers", "1", "--out", str(out), "--json"])
    assert r.returncode == 0, r.stderr[-3000:]
    return out, _last_json(r.stdout)


def test_dask_cluster_joined_by_address_gives_the_local_records(tmp_path, cheap_local):
    pytest.importorskip("distributed")
    local_dir, local = cheap_local
    with clusters.dask_cluster(tmp_path / "dask", n_workers=2) as c:
        assert c.listening() and all(a.startswith("127.0.0.1:") for a in c.listening()), c.listening()
        t0 = time.monotonic()
        # run from another directory: the workers and the driver find the model and config through the package
        r = _cli([*CHEAP, "--trials", "2", "--engine", "dask", "--scheduler", c.address, "--out", str(tmp_path / "o"),
                  "--json"], cwd=tmp_path)
        wall = time.monotonic() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    s = _last_json(r.stdout)
    assert s["engine"] == "dask" and s["address"] == c.address and s["workers"] == 2
    assert _records(tmp_path / "o") == _records(local_dir)
    workers = {x["run"]["worker"] for x in TrialLog(tmp_path / "o" / "trials.jsonl").load().values()}
    assert all(w.split(":")[-1] != str(os.getpid()) for w in workers)
    meta = json.loads((tmp_path / "o" / "campaign.json").read_text())
    assert meta["engine"] == "dask" and meta["cluster"]["workers"] == 2 and meta["trials_per_min"] > 0
    print(f"joined Dask campaign of 2 trials: {wall:.1f} s wall")


@pytest.mark.slow
def test_ray_cluster_joined_by_address_gives_the_local_records(tmp_path, cheap_local):
    pytest.importorskip("ray")
    local_dir, _ = cheap_local
    with clusters.ray_cluster(tmp_path / "ray") as c:
        r = _cli([*CHEAP, "--trials", "2", "--engine", "ray", "--address", c.address, "--out", str(tmp_path / "o"),
                  "--json"], cwd=tmp_path)
        r2 = _cli([*CHEAP, "--trials", "2", "--engine", "ray", "--out", str(tmp_path / "o2"), "--json"],
                  env_extra={"RAY_ADDRESS": c.address}, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    s = _last_json(r.stdout)
    assert s["engine"] == "ray" and s["address"] == c.address and s["workers"] == 2 and s["nodes"] == 2
    assert _records(tmp_path / "o") == _records(local_dir)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert _last_json(r2.stdout)["address"] == c.address and _records(tmp_path / "o2") == _records(local_dir)


@pytest.fixture(scope="module")
def paper_local(tmp_path_factory):
    """The issue's campaign (``--trials 2``: 16 trials, the ONNX segmenter) on the local pool."""
    out = tmp_path_factory.mktemp("paper-local")
    r = _cli(["--trials", "2", "--no-report", "--out", str(out), "--json"])
    assert r.returncode == 0, r.stderr[-3000:]
    return out, _last_json(r.stdout)


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["ray", "dask"])
def test_the_issue_campaign_on_joined_clusters_gives_the_local_records(engine, tmp_path, paper_local):
    pytest.importorskip(engine if engine == "ray" else "distributed")
    local_dir, local = paper_local
    assert local["labels"] == "model" and local["trials"] == 16
    start = clusters.ray_cluster if engine == "ray" else clusters.dask_cluster
    with start(tmp_path / engine) as c:
        opt = ["--address", c.address] if engine == "ray" else ["--scheduler", c.address]
        r = _cli(["--engine", engine, *opt, "--trials", "2", "--no-report", "--out", str(tmp_path / "o"), "--json"],
                 cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    s = _last_json(r.stdout)
    assert s["engine"] == engine and s["trial_errors"] == 0
    assert _records(tmp_path / "o") == _records(local_dir)
    assert (tmp_path / "o" / "cells.csv").read_text() == (local_dir / "cells.csv").read_text()


@pytest.mark.slow
def test_sigkilled_parallel_campaign_resumed_on_a_dask_cluster(tmp_path):
    """Killed on two local workers with the real perception, resumed on a joined Dask cluster: the same table."""
    pytest.importorskip("distributed")
    opts = ["--trials", "3", "--methods", "virtual_layer", "--p", "0.6", "--no-report", "--workers", "2"]
    with clusters.dask_cluster(tmp_path / "dask", n_workers=2) as c:
        s = _sigkill_and_resume(tmp_path, opts, kill_after=2, resume_opts=["--engine", "dask", "--scheduler", c.address])
    assert s["engine"] == "dask"
