"""The daemon's side of the live view (``retinject run --view``, issue 18): start the view process, restart
it when it dies, and hand it the few things only the parent knows.

The view (``python -m retinject.view``: an upper layer, started by module path so that ``rt`` never imports
it) is a separate, lowest-priority process. It attaches the run's channels and only *reads* them
(seqlock reads of the latest-value slots: it never consumes a ring, never writes a slot the real-time
processes read, never makes a producer wait). Its death never stops the insertion: the parent notes it as an
event and starts it again after a back-off (1 s, doubling to 30 s, reset after a minute of good running).

The parent adds two blocks of its own for it, named with the run's prefix (created here, unlinked in
``close``):

* ``vstats`` (slot, parent -> view, ~10 Hz): the control loop's lateness and cost over the last second of
  cycles the parent drained from ``cycle_ring`` (that ring has one consumer: the parent), the missed periods
  and the perception latency of the last frames;
* ``vevents`` (ring, parent -> view): the daemon's events (operator commands and their verdicts, state
  changes, faults with their messages, processes). A full ring drops the event (counted): the daemon never
  waits for the view.

The view lowers its own priority first (``view.nice``, 19 by default) and runs on every CPU (or on
``view.cpus``). It gets its
start parameters (channel spec, configuration, operator token, socket path, the two block
names) as one JSON object on its standard input, so the token never appears on a command line. The token
(``view.token``, or one generated here) is printed once, by the daemon, on standard error.
"""
from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from dataclasses import asdict

import numpy as np

from retinject.rt.daemon.shm import Ring, SeqlockSlot

VIEW_MODULE = "retinject.view"  # started as ``python -m``: the daemon does not import it

#: parent -> view: control-loop timing over the last ``window_s`` of drained cycles, perception latency over
#: the last ``frames`` frames (us / ms as named; NaN where nothing was seen yet)
VIEW_STATS_DTYPE = np.dtype([
    ("t_ns", np.int64), ("cycles", np.int64), ("window_s", np.float64),
    ("late_p50_us", np.float64), ("late_p99_us", np.float64), ("late_max_us", np.float64),
    ("cost_p99_us", np.float64), ("missed", np.int64),
    ("frames", np.int64), ("perc_p50_ms", np.float64), ("perc_p99_ms", np.float64),
    ("events_dropped", np.int64), ("view_restarts", np.int64),
], align=True)

#: one daemon event for the view: its monotonic time, kind (``fault``, ``operator``, ``state``, ...), text
VIEW_EVENT_DTYPE = np.dtype([("t_ns", np.int64), ("kind", "S16"), ("text", "S368")], align=True)

_WINDOW = 1024  # cycles kept for the percentiles (~2 s at 500 Hz; the window is the last second of them)
_FRAMES = 64


class ViewLink:
    """Owned by the daemon's parent: ``start()`` once READY, ``service(now_ns)`` every loop, ``tap(topic,
    records)`` from the telemetry drain, ``event(ev)`` from the daemon's event log, ``close()`` at shutdown.
    Nothing here raises into the daemon: a failure is returned as text for the daemon's event log."""

    def __init__(self, cfg, spec, socket_path: str, run_dir: str) -> None:
        self.cfg = cfg
        self.spec = spec
        self.socket_path = os.path.abspath(socket_path)
        self.run_dir = str(run_dir)
        v = cfg.view
        self.token = v.token or secrets.token_urlsafe(18)
        self.token_generated = not v.token
        p = spec.prefix
        self.stats_slot = SeqlockSlot(VIEW_STATS_DTYPE, name=f"{p}_vstats", create=True)
        self.events = Ring(VIEW_EVENT_DTYPE, 512, name=f"{p}_vevents", create=True)
        self._stats = np.zeros((), VIEW_STATS_DTYPE)
        for k in VIEW_STATS_DTYPE.names:
            if VIEW_STATS_DTYPE[k].kind == "f":
                self._stats[k] = np.nan
        self._ev = np.zeros((), VIEW_EVENT_DTYPE)
        self._late = np.full(_WINDOW, np.nan)
        self._cost = np.full(_WINDOW, np.nan)
        self._tcyc = np.zeros(_WINDOW, np.int64)
        self._ci = 0
        self._perc = np.full(_FRAMES, np.nan)
        self._fi = 0
        self._cycles = 0
        self._missed = 0
        self._frames = 0
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self._backoff_s = 1.0
        self._restart_at = 0
        self._t_started = 0
        self._last_stats = 0
        self._closed = False
        self.figures: dict = {}

    # ------------------------------------------------------------------ process
    def banner(self) -> str:
        v = self.cfg.view
        parts = []
        if v.console:
            parts.append(f"console http://{v.host}:{v.console_port or '<free port>'}/")
        if v.foxglove:
            parts.append(f"Foxglove ws://{v.host}:{v.foxglove_port or '<free port>'}")
        tok = (f"operator token {self.token} (generated, printed once; open the console as "
               f"http://{v.host}:{v.console_port or '<port>'}/#token={self.token})") if self.token_generated \
            else "operator token from view.token"
        return "live view: " + ", ".join(parts) + "; " + tok

    def start(self) -> str:
        """Start the view process; returns what to record ('' nothing)."""
        init = {
            "spec": asdict(self.spec), "config": self.cfg.as_dict(), "token": self.token,
            "socket": self.socket_path, "run_dir": self.run_dir, "parent_pid": os.getpid(),
            "stats_slot": self.stats_slot.name, "events_ring": self.events.name,
        }
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        try:
            h = signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the group; the parent decides
            try:
                self.proc = subprocess.Popen([sys.executable, "-m", VIEW_MODULE], stdin=subprocess.PIPE, env=env,
                                             close_fds=True)
            finally:
                signal.signal(signal.SIGINT, h)
            self.proc.stdin.write(json.dumps(init).encode())
            self.proc.stdin.close()
        except (OSError, ValueError) as e:
            self.proc = None
            self._restart_at = time.monotonic_ns() + int(self._backoff_s * 1e9)
            return f"view process could not be started: {e}"
        self._t_started = time.monotonic_ns()
        return f"view started (pid {self.proc.pid})"

    def service(self, now_ns: int) -> str:
        """Every parent loop: publish the stats (~10 Hz), restart a dead view. Returns an event text or ''."""
        if self._closed:
            return ""
        msg = ""
        try:
            if now_ns - self._last_stats > 100_000_000:
                self._last_stats = now_ns
                self._publish_stats(now_ns)
            p = self.proc
            if p is not None and p.poll() is not None:
                code = p.returncode
                self.proc = None
                if now_ns - self._t_started > 60e9:
                    self._backoff_s = 1.0
                self._restart_at = now_ns + int(self._backoff_s * 1e9)
                msg = f"view process exited (code {code}): restarting in {self._backoff_s:g} s; the insertion goes on"
                self._backoff_s = min(30.0, self._backoff_s * 2)
            elif p is None and self._restart_at and now_ns >= self._restart_at:
                self._restart_at = 0
                self.restarts += 1
                msg = self.start()
        except Exception as e:  # the view never takes the daemon down
            msg = f"view: {type(e).__name__}: {e}"
        return msg

    # ------------------------------------------------------------------ data the view cannot read itself
    def tap(self, topic: str, recs) -> None:
        try:
            if topic == "/control/cycle" and len(recs):
                n = min(len(recs), _WINDOW)
                idx = (self._ci + np.arange(n)) % _WINDOW
                self._late[idx] = recs["lateness_ns"][-n:] / 1e3
                self._cost[idx] = recs["cost_ns"][-n:] / 1e3
                self._tcyc[idx] = recs["t_ns"][-n:]
                self._ci = (self._ci + n) % _WINDOW
                self._cycles += len(recs)
                self._missed = int(recs["missed"][-1])
            elif topic == "/perception/frame" and len(recs):
                d = (recs["t_pub_ns"] - recs["t_frame_done_ns"]) / 1e6
                n = min(len(d), _FRAMES)
                idx = (self._fi + np.arange(n)) % _FRAMES
                self._perc[idx] = d[-n:]
                self._fi = (self._fi + n) % _FRAMES
                self._frames += len(recs)
        except Exception:
            pass

    def _publish_stats(self, now_ns: int) -> None:
        s = self._stats
        s["t_ns"] = now_ns
        s["cycles"] = self._cycles
        if self._cycles:
            t_last = int(self._tcyc[(self._ci - 1) % _WINDOW])
            sel = (self._tcyc > t_last - 1_000_000_000) & np.isfinite(self._late)
            if sel.any():
                lat = self._late[sel]
                s["window_s"] = 1.0
                s["late_p50_us"], s["late_p99_us"] = np.percentile(lat, (50, 99))
                s["late_max_us"] = float(lat.max())
                s["cost_p99_us"] = float(np.percentile(self._cost[sel], 99))
        s["missed"] = self._missed
        pf = self._perc[np.isfinite(self._perc)]
        if pf.size:
            s["perc_p50_ms"], s["perc_p99_ms"] = np.percentile(pf, (50, 99))
        s["frames"] = self._frames
        s["events_dropped"] = int(self.events.drops)
        s["view_restarts"] = self.restarts
        self.stats_slot.write(s)

    def event(self, ev: dict) -> None:
        """One daemon event into the view's ring (dropped, counted, when the view does not keep up)."""
        if self._closed:
            return
        try:
            r = self._ev
            r["t_ns"] = int(ev.get("t_ns", 0))
            r["kind"] = str(ev.get("kind", ""))[:16].encode("ascii", "replace")
            r["text"] = str(ev.get("text", "")).encode("utf-8", "replace")[:367]
            self.events.push(r)
        except Exception:
            pass

    def sample(self) -> dict:
        """The view process's CPU (s and % of one core since it started), RSS (MB) and restarts."""
        from retinject.rt.daemon.rtutil import rss_mb

        out = {"restarts": self.restarts, "events_dropped": int(self.events.drops)}
        p = self.proc
        if p is None or p.poll() is not None:
            return out | {"running": False}
        try:
            with open(f"/proc/{p.pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            cpu_s = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
            wall = (time.monotonic_ns() - self._t_started) / 1e9
            out |= {"cpu_s": round(cpu_s, 2), "cpu_percent": round(100.0 * cpu_s / wall, 2) if wall > 0 else None,
                    "wall_s": round(wall, 1)}
        except (OSError, IndexError, ValueError):
            pass
        return out | {"running": True, "rss_mb": rss_mb(p.pid), "pid": p.pid}

    def close(self) -> None:
        """Stop the view process (SIGTERM, then SIGKILL after 3 s) and remove the two blocks; ``figures`` keeps
        the last ``sample()``."""
        if self._closed:
            return
        try:
            self.figures = self.sample()
        except Exception:
            self.figures = {}
        self._closed = True
        p = self.proc
        if p is not None and p.poll() is None:
            try:
                p.terminate()
                p.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=2.0)
            except OSError:
                pass
        for b in (self.stats_slot, self.events):
            try:
                b.close()
                b.unlink()
            except Exception:
                pass
        try:  # where the view listened (written by the view): stale now
            os.unlink(os.path.join(self.run_dir, f"view-{os.getpid()}.json"))
        except OSError:
            pass
