"""Real Ray and Dask clusters for tests: started as separate processes on loopback (every port chosen free, every
dashboard off, temp dirs under the test's own directory), and stopped again by what was started: each process
group is killed, then any process left whose command line names our private temp dir (``ray stop`` would stop
every Ray on the machine, also other users' clusters)."""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env_for_workers() -> dict:
    """The environment of cluster processes: the package importable (as an installed one would be), nothing else."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.pop("RAY_ADDRESS", None)
    env["RAY_USAGE_STATS_ENABLED"] = "0"
    return env


def wait_port(port: int, timeout_s: float, procs=()) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"{p.args[:3]} exited with {p.returncode} before port {port} opened")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            return
        except OSError:
            time.sleep(0.2)
    raise TimeoutError(f"port {port} did not open within {timeout_s} s")


def _pids_naming(marker: str | None, sessions=()) -> list[int]:
    """Processes whose command line names ``marker`` or that belong to one of ``sessions`` (session ids)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            sid = os.getsid(int(d.name))
        except (OSError, ProcessLookupError):
            continue
        if (marker and marker in cmd) or sid in sessions:
            out.append(int(d.name))
    return out


def started_pids(procs, marker: str | None = None) -> list[int]:
    """Every process of the started ones' sessions (and any naming ``marker``)."""
    return _pids_naming(marker, {p.pid for p in procs})


def stop(procs, marker: str | None = None, grace_s: float = 10.0) -> None:
    """SIGTERM each started process group, SIGKILL what is left after ``grace_s``; then the stragglers whose
    command line names ``marker`` (our private temp dir), by pid."""
    for p in procs:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.pid, signal.SIGTERM)
    t_end = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=5)
    for _ in range(3):
        pids = started_pids(procs, marker)
        if not pids:
            break
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)
        time.sleep(0.5)


@dataclass
class Cluster:
    address: str
    procs: list
    marker: Path

    def pids(self) -> list[int]:
        return started_pids(self.procs, str(self.marker))

    def listening(self) -> list[str]:
        """host:port of every TCP socket our processes listen on (from /proc/net/tcp*)."""
        inodes = set()
        for pid in self.pids():
            with contextlib.suppress(OSError):
                for fd in Path(f"/proc/{pid}/fd").iterdir():
                    with contextlib.suppress(OSError):
                        t = os.readlink(fd)
                        if t.startswith("socket:["):
                            inodes.add(t[8:-1])
        out = []
        for f in ("/proc/net/tcp", "/proc/net/tcp6"):
            with contextlib.suppress(OSError):
                for ln in Path(f).read_text().splitlines()[1:]:
                    c = ln.split()
                    if c[3] == "0A" and c[9] in inodes:  # LISTEN
                        h, port = c[1].split(":")
                        ip = ".".join(str(int(h[i:i + 2], 16)) for i in (6, 4, 2, 0)) if len(h) == 8 else h
                        out.append(f"{ip}:{int(port, 16)}")
        return out


@contextlib.contextmanager
def dask_cluster(tmp: Path, n_workers: int = 2):
    """A ``dask scheduler`` on 127.0.0.1 and ``n_workers`` ``dask worker`` processes (one thread each);
    yields a ``Cluster`` with the scheduler address tcp://127.0.0.1:P."""
    tmp = Path(tmp)
    tmp.mkdir(parents=True, exist_ok=True)
    env = env_for_workers()
    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    procs = []
    logs = []
    try:
        lg = open(tmp / "scheduler.log", "wb")
        logs.append(lg)
        procs.append(subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--no-dashboard", "--dashboard-address", "127.0.0.1:0"], cwd=tmp, env=env, stdout=lg,
                                      stderr=subprocess.STDOUT, start_new_session=True))
        wait_port(port, 60.0, procs)
        for i in range(n_workers):
            wd = tmp / f"worker{i}"
            wd.mkdir(exist_ok=True)
            lg = open(tmp / f"worker{i}.log", "wb")
            logs.append(lg)
            procs.append(subprocess.Popen([str(BIN / "dask"), "worker", addr, "--host", "127.0.0.1", "--nthreads", "1",
                                           "--nworkers", "1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0",
                                           "--local-directory", str(wd),
                                           "--name", f"w{i}"], cwd=wd, env=env, stdout=lg,
                                          stderr=subprocess.STDOUT, start_new_session=True))
        _wait_dask_workers(addr, n_workers, 90.0, procs)
        yield Cluster(addr, procs, tmp)
    finally:
        stop(procs, marker=str(tmp))
        for lg in logs:
            lg.close()


def _wait_dask_workers(addr: str, n: int, timeout_s: float, procs) -> None:
    from dask.distributed import Client

    with Client(addr, timeout=30) as c:
        t_end = time.monotonic() + timeout_s
        while len(c.scheduler_info(n_workers=-1)["workers"]) < n:
            for p in procs:
                if p.poll() is not None:
                    raise RuntimeError(f"{p.args[:3]} exited with {p.returncode}")
            if time.monotonic() > t_end:
                raise TimeoutError(f"{n} Dask workers did not join within {timeout_s} s")
            time.sleep(0.3)


def _ray_ports() -> list[str]:
    return ["--node-manager-port", str(free_port()), "--object-manager-port", str(free_port()),
            "--dashboard-agent-listen-port", str(free_port()), "--dashboard-agent-grpc-port", str(free_port()),
            "--runtime-env-agent-port", str(free_port()), "--metrics-export-port", str(free_port())]


@contextlib.contextmanager
def ray_cluster(tmp: Path, worker_cpus: int = 1, head_cpus: int = 1):
    """``ray start --head`` on 127.0.0.1 and one worker node joined by address (``--block``: each stays in the
    foreground of its own process group); yields a ``Cluster`` with the address 127.0.0.1:P."""
    tmp = Path(tmp)
    tmp.mkdir(parents=True, exist_ok=True)
    # Ray's socket paths must stay short (AF_UNIX: 107 bytes): a short private dir under $TMPDIR
    rtmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"ray{os.getpid()}-{free_port()}"
    rtmp.mkdir(parents=True, exist_ok=True)
    env = env_for_workers()
    port = free_port()
    addr = f"127.0.0.1:{port}"
    common = ["--node-ip-address", "127.0.0.1", "--disable-usage-stats", "--object-store-memory", str(80 * 2**20),
              "--block", "--log-style", "record", "--log-color", "false"]
    procs = []
    logs = []
    try:
        lg = open(tmp / "ray-head.log", "wb")
        logs.append(lg)
        procs.append(subprocess.Popen(
            [str(BIN / "ray"), "start", "--head", "--port", str(port), "--num-cpus", str(head_cpus),
             "--include-dashboard", "false", "--ray-client-server-port", str(free_port()),
             "--temp-dir", str(rtmp), *_ray_ports(), *common],
            cwd=tmp, env=env, stdout=lg, stderr=subprocess.STDOUT, start_new_session=True))
        wait_port(port, 120.0, procs)
        lg = open(tmp / "ray-worker.log", "wb")
        logs.append(lg)
        procs.append(subprocess.Popen(
            [str(BIN / "ray"), "start", "--address", addr, "--num-cpus", str(worker_cpus), *_ray_ports(), *common],
            cwd=tmp, env=env, stdout=lg, stderr=subprocess.STDOUT, start_new_session=True))
        _wait_ray_nodes(addr, 2, 120.0, procs, tmp)
        yield Cluster(addr, procs, rtmp)
    finally:
        stop(procs, marker=str(rtmp))
        for lg in logs:
            lg.close()


def _wait_ray_nodes(addr: str, n: int, timeout_s: float, procs, tmp: Path) -> None:
    """Until the cluster has ``n`` live nodes (asked in a child process: this one stays free of ``ray.init``)."""
    code = ("import ray, sys; ray.init(address=sys.argv[1], log_to_driver=False); "
            "print(sum(1 for x in ray.nodes() if x['Alive'])); ray.shutdown()")
    t_end = time.monotonic() + timeout_s
    while True:
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"{p.args[:3]} exited with {p.returncode}: see {tmp}")
        r = subprocess.run([sys.executable, "-c", code, addr], capture_output=True, text=True, timeout=120,
                           env=env_for_workers())
        if r.returncode == 0 and r.stdout.strip().splitlines() and int(r.stdout.strip().splitlines()[-1]) >= n:
            return
        if time.monotonic() > t_end:
            raise TimeoutError(f"{n} Ray nodes did not join within {timeout_s} s: {r.stderr[-500:]}")
        time.sleep(1.0)
