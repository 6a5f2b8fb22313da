"""Soak statistics of one daemon run with many insertions: timing per window, memory and descriptor drift.

``SoakMonitor`` is fed by the parent: every drained batch of control cycles and processed frames
(``RingDrain`` tap), a process sample (RSS, open file descriptors) every ``sample_s``, and the ring
high-water marks at the end. Per ``window_s`` window (default 5 min) it reports the control lateness
percentiles, the same percentiles of the machine's floor measured *in the same window*, their ratios,
the perception latency p99 and the periods the loop missed.

The floor (``FloorSampler``): the C timer loop of ``benchmarks/cyclic_baseline.c`` runs for the whole soak,
beside the control loop, on the control CPU, at the loop's own SCHED_FIFO priority and half a period out of
phase. So it sees the same host pauses, the same kernel, the same load and the same competition at that
priority as the loop at the same moments (the world, perception, drives and parent keep running; on a
shared machine, other daemons' FIFO tasks on that CPU too); half a period apart, the two only delay each
other when one of them is already a millisecond late, and the sampler's wake-ups cost a few us. (One
priority above the loop it would be immune to an equal-priority hog on the CPU that stalls the loop: a
12-minute soak here showed 241 ms control stalls while such a sampler saw 22 ms at most, with two other
daemons' control loops at FIFO 80 on the same CPU.) Measuring the floor after the soak or in slices between
insertions would compare different moments of a machine whose pauses come and go with the tenants' load.

Units: lateness in us, perception in ms, RSS in MB (MiB), slopes in MB per hour (least squares over the
samples after the first window's warm-up, or over all when shorter).
"""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np


def _pct(x, qs=(50, 99, 99.9)) -> dict:
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return {f"p{q}".replace(".", ""): None for q in qs} | {"max": None}
    out = {f"p{q}".replace(".", ""): float(np.percentile(x, q)) for q in qs}
    out["max"] = float(x.max())
    return out


#: lateness histogram bins (ns): 100 per decade from 10 ns to 10 s, so percentiles have 2.3 % resolution
#: and memory stays fixed however long the soak runs (the parent's own RSS must not grow with it)
_EDGES = np.logspace(1, 10, 901)


class LogHist:
    """Fixed-size histogram of lateness (ns) with exact count and max; percentiles at the bin's upper edge
    (the control loop and the floor go through the same bins, so their ratio is not biased)."""

    def __init__(self) -> None:
        self.counts = np.zeros(len(_EDGES) + 1, np.int64)
        self.n = 0
        self.max = 0

    def add(self, x_ns) -> None:
        x = np.asarray(x_ns)
        if x.size == 0:
            return
        np.add.at(self.counts, np.searchsorted(_EDGES, x), 1)
        self.n += int(x.size)
        self.max = max(self.max, int(x.max()))

    def percentiles_us(self) -> dict:
        if self.n == 0:
            return {"p50": None, "p99": None, "p999": None, "max": None}
        cum = np.cumsum(self.counts)
        out = {}
        for k, q in (("p50", 0.5), ("p99", 0.99), ("p999", 0.999)):
            i = int(np.searchsorted(cum, q * self.n))
            edge = _EDGES[min(i, len(_EDGES) - 1)]
            out[k] = round(min(float(edge), float(self.max)) / 1e3, 3)
        out["max"] = round(self.max / 1e3, 3)
        return out


def proc_sample(pid: int) -> tuple[float | None, int | None]:
    """(RSS in MB, number of open file descriptors) of ``pid``; None where /proc cannot tell."""
    from retinject.rt.daemon.rtutil import rss_mb

    rss = rss_mb(pid)
    try:
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        fds = None
    return rss, fds


def shm_bytes(prefix: str) -> int:
    """Bytes of the run's shared-memory segments under /dev/shm (name prefix)."""
    total = 0
    try:
        for e in os.scandir("/dev/shm"):
            if e.name.startswith(prefix):
                try:
                    total += e.stat().st_blocks * 512
                except OSError:
                    pass
    except OSError:
        pass
    return total


class FloorSampler:
    """The C floor loop run in parallel for ``seconds`` (see the module docstring); ``start()`` then
    ``finish()`` -> (deadlines_ns, lateness_ns) arrays, or None with ``error`` set."""

    def __init__(self, seconds: float, period_us: int, cpu: int | None, prio: int | None):
        from retinject.rt.daemon.baseline import FloorTool

        self.tool = FloorTool(period_us, cpu, prio)
        self.seconds = float(seconds)
        self.period_ns = int(period_us) * 1000
        self.error = self.tool.error
        self.info: dict = {}
        self._p = None
        self._raw = Path(self.tool._dir.name) / "soak.bin"

    def start(self) -> None:
        if self.error:
            return
        t = self.tool
        args = [str(t.exe), str(t.period_us), repr(self.seconds), str(t.cpu), str(t.prio), str(self._raw),
                str(t.period_us // 2)]
        self._p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def finish(self, timeout_s: float = 60.0):
        if self._p is None:
            self.tool.close()
            return None
        try:
            out, err = self._p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._p.kill()
            out, err = self._p.communicate()
            self.error = "floor sampler did not end in time"
        try:
            if self._p.returncode != 0 and not self.error:
                self.error = (err or "").strip()[:300] or f"exit status {self._p.returncode}"
            if self.error:
                return None
            self.info = json.loads(out.strip().splitlines()[-1])
            lat = np.fromfile(self._raw, dtype=np.int64)
        finally:
            self.tool.close()
        P = self.period_ns
        skips = np.where(lat >= P, lat // P, 0)
        shift = np.concatenate(([0], np.cumsum(skips)[:-1]))
        deadlines = int(self.info["t0_ns"]) + (np.arange(lat.size, dtype=np.int64) + shift) * P
        return deadlines, lat


def _floor_all(lat_ns):
    if lat_ns is None or len(lat_ns) == 0:
        return None
    h = LogHist()
    h.add(lat_ns)
    return h.percentiles_us()


class SoakMonitor:
    """Collects what the soak report needs (see the module docstring)."""

    def __init__(self, window_s: float = 300.0, sample_s: float = 10.0):
        self.window_ns = int(window_s * 1e9)
        self.sample_ns = int(sample_s * 1e9)
        self.t0_ns: int | None = None
        self._hist: dict[int, LogHist] = {}  # window -> control lateness
        self._all = LogHist()
        self._missed: dict[int, int] = {}  # window -> missed-period counter at its last cycle
        self._perc: dict[int, LogHist] = {}  # window -> perception latency (frame complete -> published), ns
        self.last_cycle: int | None = None
        self.cycle_gaps = 0
        self.cycles = 0
        self.samples: dict[str, list[tuple[int, float | None, int | None]]] = {}
        self._next_sample = 0
        self.floor: tuple | None = None
        self.floor_info: dict = {}

    def begin(self, now_ns: int) -> None:
        self.t0_ns = int(now_ns)

    def tap(self, topic: str, recs) -> None:
        if self.t0_ns is None:
            return
        if topic == "/control/cycle":
            c = recs["cycle"]
            if self.last_cycle is not None:
                self.cycle_gaps += int(c[0] != self.last_cycle + 1)
            if len(c) > 1:
                self.cycle_gaps += int(np.count_nonzero(np.diff(c) != 1))
            self.last_cycle = int(c[-1])
            self.cycles += len(c)
            t, lat, mis = recs["t_ns"], recs["lateness_ns"], recs["missed"]
            w = (t - self.t0_ns) // self.window_ns
            for wi in np.unique(w).tolist():
                m = w == wi
                self._hist.setdefault(int(wi), LogHist()).add(lat[m])
                self._missed[int(wi)] = int(mis[m][-1])
            self._all.add(lat)
        elif topic == "/perception/frame":
            t = recs["t_pub_ns"]
            d = t - recs["t_frame_done_ns"]
            w = (t - self.t0_ns) // self.window_ns
            for wi in np.unique(w).tolist():
                self._perc.setdefault(int(wi), LogHist()).add(d[w == wi])

    def sample(self, now_ns: int, pids: dict[str, int], force: bool = False) -> None:
        if not force and now_ns < self._next_sample:
            return
        self._next_sample = now_ns + self.sample_ns
        for name, pid in pids.items():
            rss, fds = proc_sample(pid)
            self.samples.setdefault(name, []).append((int(now_ns), rss, fds))

    # -- report --------------------------------------------------------------------------------------
    def _slope(self, rows) -> float | None:
        pts = [(t, r) for t, r, _ in rows if r is not None]
        if len(pts) < 3:
            return None
        t = np.array([p[0] for p in pts], np.float64) / 3.6e12  # h
        r = np.array([p[1] for p in pts], np.float64)
        if t[-1] - t[0] > 2 * self.window_ns / 3.6e12:  # skip the first window (warm-up: caches, arenas)
            keep = t >= t[0] + self.window_ns / 3.6e12
            t, r = t[keep], r[keep]
        if len(t) < 3 or t[-1] - t[0] <= 0:
            return None
        return float(np.polyfit(t - t[0], r, 1)[0])

    def report(self, t_end_ns: int) -> dict:
        t0 = self.t0_ns or 0
        fl_t, fl_l = self.floor if self.floor is not None else (np.zeros(0, np.int64), np.zeros(0, np.int64))
        windows = []
        n_win = max(1, int(np.ceil((t_end_ns - t0) / self.window_ns)))
        missed_before = 0
        for w in range(n_win):
            a, b = t0 + w * self.window_ns, t0 + (w + 1) * self.window_ns
            h = self._hist.get(w, LogHist())
            lat = h.percentiles_us()
            fmask = (fl_t >= a) & (fl_t < b)
            fh = LogHist()
            fh.add(fl_l[fmask])
            flo = fh.percentiles_us() if fmask.any() else None
            per = self._perc.get(w)
            missed_end = self._missed.get(w, missed_before)
            row = {"t_min": round(w * self.window_ns / 6e10, 3),
                   "minutes": round((min(b, t_end_ns) - a) / 6e10, 3),
                   "cycles": h.n, "lateness_us": lat, "floor_us": flo,
                   "floor_cycles": int(fmask.sum()),
                   "ratio_p99": None, "ratio_p999": None,
                   "perception_p99_ms": None if per is None or not per.n else round(per.percentiles_us()["p99"] / 1e3, 3),
                   "overruns": missed_end - missed_before}
            missed_before = missed_end
            if flo is not None:
                for k, q in (("ratio_p99", "p99"), ("ratio_p999", "p999")):
                    if lat[q] is not None and flo[q]:
                        row[k] = round(lat[q] / flo[q], 3)
            windows.append(row)
        rss, slope, fds = {}, {}, {}
        for name, rows in self.samples.items():
            r = [x[1] for x in rows if x[1] is not None]
            f = [x[2] for x in rows if x[2] is not None]
            rss[name] = [round(r[0], 1), round(r[-1], 1)] if r else None
            s = self._slope(rows)
            slope[name] = None if s is None else round(s, 2)
            fds[name] = [f[0], f[-1]] if f else None
            fds[name + "_max"] = max(f) if f else None
        fds_constant = all(v is None or v[0] == v[1] for k, v in fds.items() if not k.endswith("_max"))
        return {"windows": windows, "rss_mb": rss, "rss_mb_per_h": slope,
                "fds": {k: v for k, v in fds.items() if not k.endswith("_max")},
                "fds_max": {k[:-4]: v for k, v in fds.items() if k.endswith("_max")},
                "fds_constant": fds_constant, "cycles": self.cycles, "cycle_gaps": self.cycle_gaps,
                "lateness_us": self._all.percentiles_us(), "floor_us": _floor_all(fl_l),
                "floor_info": self.floor_info}
