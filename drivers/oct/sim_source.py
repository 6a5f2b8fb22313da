"""The simulated scanner as an ``OctSource`` (``daemon.oct_source = "sim"``): a ``SimWorld`` (eye + renderer)
acquiring a B5-scan every ``sim.frame_period_ms``, with the needle where the stage's axis positions put it.

Real time (``read_into``, the daemon's OCT process): acquisition windows ``[t, t + T)`` back to back on the
injected clock from ``open()`` on; when a window has passed, its volume is rendered with the needle where the
tip history (``record_tip``) says it was at each slice's sampling time. Falling more than two periods behind (a
host pause) resynchronises to the clock: never a burst of old frames. Offline (``next_frame``): acquisitions
back to back from ``t0_ns`` (or at ``t_start_ns``), the needle from ``tip_of_t``; no pacing.

The simulator's extras are the ``SimulatorHook`` (``src.simulator is src``): ``record_tip``, ``new_eye``,
``last_truth``, ``truth_at``, plus ``world`` (the current ``SimWorld``, for fault injection), ``eye_seed`` and
``eye_t_ns`` (when the current eye's acquisition started). Needle tip = ``SimWorld.tip0_xyz_m`` + stage
position (x, y, z) in m (a Cartesian 3-axis stage). ``frame_seq`` keeps counting across eyes.
"""
from __future__ import annotations

import numpy as np

from retinject.drivers.oct.sources import FrameStamp, OctFrame, OctSource, OctSourceError


class TipHistory:
    """Preallocated ring of (t_ns, tip xyz m): written as stage positions arrive, read by the acquisition."""

    def __init__(self, tip0, n: int = 8192) -> None:
        self.tip0 = np.asarray(tip0, np.float64)
        self.t = np.zeros(n, np.int64)
        self.xyz = np.zeros((n, 3), np.float64)
        self.n = n
        self.head = 0

    def record(self, t_ns: int, pos3) -> None:
        i = self.head % self.n
        self.xyz[i, 0] = self.tip0[0] + pos3[0]
        self.xyz[i, 1] = self.tip0[1] + pos3[1]
        self.xyz[i, 2] = self.tip0[2] + pos3[2]
        self.t[i] = t_ns
        self.head += 1

    def at(self, t_ns: int) -> np.ndarray:
        """Tip at ``t_ns`` (linear interpolation; clamped to the oldest/newest sample)."""
        h = self.head
        if h == 0:
            return self.tip0.copy()
        n = min(h, self.n)
        lo, hi = h - n, h - 1
        t = self.t
        if t_ns >= t[hi % self.n]:
            return self.xyz[hi % self.n].copy()
        if t_ns <= t[lo % self.n]:
            return self.xyz[lo % self.n].copy()
        while hi - lo > 1:  # binary search over the ring in logical order
            mid = (lo + hi) // 2
            if t[mid % self.n] <= t_ns:
                lo = mid
            else:
                hi = mid
        a, b = lo % self.n, hi % self.n
        ta, tb = t[a], t[b]
        w = 0.0 if tb == ta else (t_ns - ta) / (tb - ta)
        return self.xyz[a] * (1.0 - w) + self.xyz[b] * w


class SimOctSource(OctSource):
    """Frames from a ``SimWorld`` (see the module docstring). ``tip_of_t(t_ns) -> xyz m`` gives the needle for
    offline use; without it the tip history (``record_tip``) does. ``world_factory(seed)`` builds the world of a
    new eye (``new_eye``); ``from_config`` wires it to ``SimWorld(cfg, seed=...)``."""

    def __init__(self, world, tip_of_t=None, t0_ns: int = 0, labels: bool = True, *, clock=None,
                 world_factory=None, warm: bool = False) -> None:
        super().__init__(clock)
        self._set_world(world)
        self.tip_of_t = tip_of_t
        self._next_t = int(t0_ns)
        self.labels = labels
        self.world_factory = world_factory
        self.warm = warm
        self.last_sim_frame = None
        self._seq_base = 0
        self.eye_t_ns = int(t0_ns)
        self.simulator = self
        self._opened = True  # usable offline at once; open() (real time) anchors the acquisition to the clock
        self._rt = False

    @classmethod
    def from_config(cls, cfg, *, clock=None) -> "SimOctSource":
        from retinject.drivers.sim.world import SimWorld

        if len(cfg.can.nodes) != 3:
            raise OctSourceError("the simulated scanner needs 3 axes (x, y, z stage); can.nodes has "
                                 f"{len(cfg.can.nodes)}")
        src = cls(SimWorld(cfg), labels=False, clock=clock, world_factory=lambda seed: SimWorld(cfg, seed=seed),
                  warm=True)
        src._opened = False  # the daemon's open(): warm-up and the clock anchor
        return src

    def _set_world(self, world) -> None:
        self.world = world
        self.geom = world.geom
        self.frame_period_ns = int(world.frame_period_ns)
        self.hist = TipHistory(world.tip0_xyz_m)

    @property
    def eye_seed(self) -> int:
        return int(self.world.seed)

    def _warm_world(self) -> None:
        """The first render loads (or compiles) the Numba kernels: done before the clock starts, then the eye
        is put back to rest."""
        tip0 = self.world.tip0_xyz_m
        self.world.acquire(0, lambda t: tip0, labels=False)
        self.world.reset()

    def _open(self) -> None:
        if self.warm:
            self._warm_world()
        self._rt = True
        self._next_t = self.clock.now_ns()
        self.eye_t_ns = self._next_t

    # -- SimulatorHook ------------------------------------------------------------------------------
    def record_tip(self, t_ns: int, axis_pos_m) -> None:
        self.hist.record(int(t_ns), axis_pos_m)

    def new_eye(self, seed: int, t_ns: int | None = None) -> None:
        """A new eye (its world from ``world_factory``, warmed up) from ``t_ns`` on (default: the clock once the
        new world is ready, so that no window overlaps its warm-up); the acquisition window restarts there and
        ``eye_t_ns`` says when. The needle stays where the history last had it."""
        if self.world_factory is None:
            raise OctSourceError("this simulated source was built without a world factory: no new eye")
        last = self.hist.xyz[(self.hist.head - 1) % self.hist.n] - self.hist.tip0 if self.hist.head else np.zeros(3)
        self._seq_base += self.world.frame_seq
        self._set_world(self.world_factory(int(seed)))
        if self.warm:
            self._warm_world()  # loads the new renderer's kernels
        if t_ns is None:
            t_ns = self.clock.now_ns()
        self.hist.record(int(t_ns), last)
        self._next_t = int(t_ns)
        self.eye_t_ns = int(t_ns)
        self.last_sim_frame = None

    def last_truth(self):
        f = self.last_sim_frame
        return None if f is None else f.truth

    def truth_at(self, t_ns: int):
        tip = self.hist.at(int(t_ns))
        ilm_z, rpe_z = self.world.tissue.layer_z(tip[0], tip[1])
        return tip, float(np.asarray(ilm_z)), float(np.asarray(rpe_z))

    # -- real time ----------------------------------------------------------------------------------
    def _read_internal(self, img, timeout_s):
        clock, T = self.clock, self.frame_period_ns
        due = self._next_t + T
        now = clock.now_ns()
        if now < due:
            if timeout_s is None:
                clock.sleep_until(due)
            elif timeout_s > 0:
                clock.sleep_until(min(due, now + int(timeout_s * 1e9)))
            now = clock.now_ns()
            if now < due:
                return None
        t = self._next_t
        tip = self.tip_of_t if self.tip_of_t is not None else self.hist.at
        f = self.world.acquire(t, tip, img_out=img, labels=False)
        self._next_t = t + T
        if now - self._next_t > 2 * T:  # fell behind (host pause): resynchronise, never burst
            self._next_t = now - now % T
        self.last_sim_frame = f
        return FrameStamp(f.t_acq_ns, self._seq_base + f.frame_seq)

    # -- offline ------------------------------------------------------------------------------------
    def next_frame(self, img_out=None, lab_out=None, t_start_ns=None) -> OctFrame:
        self._check_out(img_out, lab_out)
        t = self._next_t if t_start_ns is None else int(t_start_ns)
        tip = self.tip_of_t if self.tip_of_t is not None else self.hist.at
        f = self.world.acquire(t, tip, img_out=img_out, lab_out=lab_out, labels=self.labels)
        self._next_t = t + self.frame_period_ns
        self.last_sim_frame = f
        self.stats.frames += 1
        return OctFrame(f.image, f.labels, f.t_acq_ns, self._seq_base + f.frame_seq, f.truth)
