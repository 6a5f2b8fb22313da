"""The simulated world process: the eye + the OCT scanner, with the needle where the drives put it.

Runs outside the control process (as a real scanner does), unpinned, at normal priority so that it never
starves the control loop. It

* reads the simulated stage positions (``axes`` slot, written by the drives process every millisecond)
  every millisecond between renders into a preallocated history (t, x, y, z),
* acquires a B5-scan every ``sim.frame_period_ms``: when a window [t, t + T) has passed, the frame is
  rendered with the needle where the history says it was at each slice's sampling time and published
  into the ``frame`` slot (a newer frame replaces an unread one),
* keeps the simulator's ground truth (``truth`` slot + ``truth_ring`` per frame) and the closest the tip
  came to the RPE (for the run summary and the fault suite).

Needle tip = ``SimWorld.tip0_xyz_m`` + stage position (x, y, z) in m (a Cartesian 3-axis stage).

Many insertions: when the parent's ``insertion`` slot names a new insertion (written after the controller
brought the needle back to its start pose), the world puts in a new eye (``SimWorld`` with that seed, the
eye drawn anew when ``sim.randomize_eye``), restarts its acquisition window at once (no frame mixes two
eyes), resets the ground-truth extremes and answers in the ``eye`` slot with the time of the swap.
"""
from __future__ import annotations

import collections
import json
import time

import numpy as np


class TipHistory:
    """Preallocated ring of (t_ns, tip xyz) written by the drive thread, read by the acquisition."""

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


def run_world(cfg_raw: dict, spec, fault_plan: list | None = None) -> int:
    """Process entry point (spawned by the daemon)."""
    from rt.daemon import channels as ch
    from rt.daemon import faults as flt

    cfg, clock, chans, health = ch.attach_child(cfg_raw, spec, "world")
    try:
        from drivers.sim.world import SimWorld

        world = SimWorld(cfg)
        if len(cfg.can.nodes) != 3:
            raise ValueError("the simulated world needs 3 axes (x, y, z stage); can.nodes has %d" % len(cfg.can.nodes))
        hist = TipHistory(world.tip0_xyz_m)
        axes = np.zeros((), ch.AXES_DTYPE)
        pos = np.zeros(3, np.float64)
        axes_ver = 0
        faults = flt.WorldFaults(fault_plan or [], chans.status, world.tissue, world=world)
        late: collections.deque = collections.deque()  # (t_release_ns, frame_seq, t_acq_ns, image) of late frames

        def publish(seq, t_acq, image):
            r = chans.frame.begin()
            r["frame_seq"] = seq
            r["t_acq_ns"] = t_acq
            r["image"] = image
            r["t_done_ns"] = clock.now_ns()
            chans.frame.commit()

        # warm-up: the first render compiles/loads the Numba kernels (0.2 s from cache, seconds when the cache
        # is cold); do it before READY, then put the eye back to rest
        tip0 = world.tip0_xyz_m
        world.acquire(0, lambda t: tip0, labels=False)
        world.reset()
        truth = np.zeros((), ch.TRUTH_DTYPE)
        truth["min_rpe_margin_m"] = np.inf
        truth["max_rel_depth"] = -np.inf
        exit_rec = np.zeros((), ch.EXIT_DTYPE)
        period = world.frame_period_ns
        health.set(stage=ch.STAGE_READY, info=json.dumps({"eye_seed": world.seed, "frame_period_ms": period / 1e6}))
        t_start = clock.now_ns()
        frames = 0
        next_truth = 0
        ins = np.zeros((), ch.INSERTION_DTYPE)
        eye = np.zeros((), ch.EYE_DTYPE)
        eye["seed"] = world.seed
        eye["t_swap_ns"] = t_start
        chans.eye.write(eye)
        ins_ver = 0
        while not chans.exit_requested(exit_rec):
            v = chans.insertion.version()
            if v != ins_ver and chans.insertion.read(ins) > 0:
                ins_ver = v
                if int(ins["index"]) != int(eye["index"]):
                    world = SimWorld(cfg, seed=int(ins["seed"]))
                    world.acquire(0, lambda t, _p=world.tip0_xyz_m: _p, labels=False)  # loads the new renderer's kernels
                    world.reset()
                    faults.tissue = world.tissue
                    faults.world = world
                    hist = TipHistory(world.tip0_xyz_m)
                    late.clear()
                    if v := chans.axes.version():
                        chans.axes.read(axes)
                        axes_ver = v
                        pos[:] = axes["pos_m"][:3]
                    t_start = clock.now_ns()
                    hist.record(t_start, pos)
                    truth["min_rpe_margin_m"] = np.inf
                    truth["max_rel_depth"] = -np.inf
                    eye["index"] = ins["index"]
                    eye["seed"] = world.seed
                    eye["t_swap_ns"] = t_start
                    chans.eye.write(eye)
            v = chans.axes.version()
            if v != axes_ver and chans.axes.read(axes) > 0:
                axes_ver = v
                pos[:] = axes["pos_m"][:3]
                hist.record(int(axes["t_ns"]), pos)
            now = clock.now_ns()
            faults.poll(now)
            while late and now >= late[0][0]:  # fault oct_late: frames published after their hold time
                publish(*late.popleft()[1:])
            if now >= t_start + period and not faults.frames_stopped:
                f = world.acquire(t_start, hist.at, labels=False)
                t_start += period
                if now - t_start > 2 * period:  # fell behind (host pause): resynchronise, never burst
                    t_start = now - now % period
                img = faults.corrupt_frame(f.image, now)
                if img is not None:
                    g = f.truth
                    truth["t_ns"] = f.t_acq_ns
                    truth["frame_seq"] = f.frame_seq
                    truth["tip_x_m"], truth["tip_y_m"], truth["tip_z_m"] = g.tip_xyz_m
                    truth["ilm_z_m"] = g.ilm_z_m
                    truth["rpe_z_m"] = g.rpe_z_m
                    truth["rel_depth"] = g.rel_depth
                    truth["punctured"] = g.punctured
                    truth["phase"] = ch.PHASES.index(g.phase)
                    hold = faults.hold_ns()
                    if faults.delay_frame(now):
                        pass
                    elif hold:
                        late.append((now + hold, f.frame_seq, f.t_acq_ns, img.copy()))
                    else:
                        publish(f.frame_seq, f.t_acq_ns, img)
                    chans.truth_ring.push(truth)
                    frames += 1
                    health.beat(frames)
            elif now >= t_start + period:
                t_start += period
            if now - health.rec["t_ns"] > 100_000_000:
                health.beat(frames)
            if now >= next_truth:  # ground-truth margin to the RPE at the current tip, 200 Hz
                next_truth = now + 5_000_000
                tip = hist.at(now)
                ilm_z, rpe_z = world.tissue.layer_z(tip[0], tip[1])
                ilm_z, rpe_z = float(np.asarray(ilm_z)), float(np.asarray(rpe_z))
                margin = rpe_z - tip[2]
                if margin < truth["min_rpe_margin_m"]:
                    truth["min_rpe_margin_m"] = margin
                rel = (tip[2] - ilm_z) / max(rpe_z - ilm_z, 1e-9)
                if rel > truth["max_rel_depth"]:
                    truth["max_rel_depth"] = rel
                truth["axis_pos_m"] = pos
                chans.truth.write(truth)
            time.sleep(0.001)
        health.set(stage=ch.STAGE_EXITED)
        return 0
    except Exception as e:  # report and exit non-zero: the parent stops the run with the reason
        import traceback

        health.set(stage=ch.STAGE_FAILED, error=f"{type(e).__name__}: {e}", info=traceback.format_exc()[-390:])
        return 1
    finally:
        chans.close()
