"""The OCT process: one ``retinject.drivers.oct.sources.OctSource`` (``daemon.oct_source``: ``sim``, ``replay`` or a plugin's
name) -> the ``frame`` slot, as a scanner delivers them (a newer frame replaces an unread one).

Runs unpinned at normal priority, so that it never starves the control loop. It opens the source (the
simulator's warm-up render happens there), checks its geometry against the configured scan, announces the
source's own frame period in the ``source`` slot (the parent hands it to the controller with the go) and
becomes READY. Then, every millisecond or so: ``read_into`` with a short timeout; each whole volume is
published with its mid-acquisition stamp; the source's counters (frames, drops and the last drop's reason)
are mirrored into the ``source`` slot; the fault plan's OCT faults (``retinject.rt.daemon.faults.WorldFaults``) are
applied to what is published. A recording (``src.finite``) is read only once control and perception are
ready, so that none of it goes unseen; at its end (``EndOfStream``) frames stop and the process keeps beating
(the controller sees the estimates go stale and stops the needle, as with a scanner that stops sending).

The simulator (``src.simulator``, the ``SimulatorHook``) gets more: the stage positions from the ``axes`` slot
(the needle where the drives put it: tip = ``SimWorld.tip0_xyz_m`` + stage position), a new eye when the
parent's ``insertion`` slot names a new insertion (answered in the ``eye`` slot with the swap time: no frame
mixes two eyes), and the ground truth: ``truth_ring`` per frame, the ``truth`` slot at 200 Hz with the closest
the tip came to the RPE and the deepest relative depth (for the run summary and the fault suite).
"""
from __future__ import annotations

import collections
import json
import time

import numpy as np

READ_TIMEOUT_S = 0.001  # the loop's pace: a volume is published within about this of its completion
TRUTH_PERIOD_NS = 5_000_000  # ground-truth margins at 200 Hz


def _source_info(src) -> dict:
    info = {"source": type(src).__name__, "frame_period_ms": src.frame_period_ns / 1e6}
    sim = src.simulator
    if sim is not None:
        info["eye_seed"] = int(sim.eye_seed)
    for k in ("path", "truncated"):
        v = getattr(src, k, None)
        if v is not None:
            info[k] = str(v)
    return info


def run_oct(cfg_raw: dict, spec, fault_plan: list | None = None) -> int:
    """Process entry point (spawned by the daemon)."""
    from retinject.drivers.oct.sources import EndOfStream, OctSourceError, open_source
    from retinject.rt.daemon import channels as ch
    from retinject.rt.daemon import faults as flt

    cfg, clock, chans, health = ch.attach_child(cfg_raw, spec, "oct")
    src = None
    try:
        name = str(cfg.daemon.oct_source)
        src = open_source(name, cfg, clock=clock)
        if tuple(src.geom.shape) != tuple(spec.shape):
            raise OctSourceError(f"OCT source {name!r} delivers volumes of shape {tuple(src.geom.shape)}, the "
                                 f"configured scan is {tuple(spec.shape)}: set scan.* to the source's")
        sim = src.simulator
        faults = flt.WorldFaults(fault_plan or [], chans.status, None, world=getattr(sim, "world", None))
        img = np.zeros(spec.shape, np.uint8)
        late: collections.deque = collections.deque()  # (t_release_ns, frame_seq, t_acq_ns, image) of late frames
        exit_rec = np.zeros((), ch.EXIT_DTYPE)
        stats = src.stats
        srec = np.zeros((), ch.SOURCE_DTYPE)
        srec["frame_period_ns"] = src.frame_period_ns
        srec["simulated"] = sim is not None
        srec["name"] = name.encode()[:31]
        seen = [-1, -1, -1]  # frames, dropped, reconnects last written

        def write_source(now: int, ended: bool = False) -> None:
            srec["frames"], srec["dropped"], srec["reconnects"] = stats.frames, stats.dropped, stats.reconnects
            srec["last_drop_t_ns"] = stats.last_drop_t_ns
            srec["last_drop_reason"] = stats.last_drop_reason.encode("utf-8", "replace")[:199]
            srec["ended"] = ended
            srec["t_ns"] = now
            chans.source.write(srec)
            seen[:] = [stats.frames, stats.dropped, stats.reconnects]

        def publish(seq, t_acq, image):
            r = chans.frame.begin()
            r["frame_seq"] = seq
            r["t_acq_ns"] = t_acq
            r["image"] = image
            r["t_done_ns"] = clock.now_ns()
            chans.frame.commit()

        truth = np.zeros((), ch.TRUTH_DTYPE)
        truth["min_rpe_margin_m"] = np.inf
        truth["max_rel_depth"] = -np.inf
        axes = np.zeros((), ch.AXES_DTYPE)
        pos = np.zeros(3, np.float64)
        axes_ver = ins_ver = 0
        ins = np.zeros((), ch.INSERTION_DTYPE)
        eye = np.zeros((), ch.EYE_DTYPE)
        if sim is not None:
            if len(cfg.can.nodes) != 3:
                raise OctSourceError("the simulated scanner needs 3 axes (x, y, z stage); can.nodes has "
                                     f"{len(cfg.can.nodes)}")
            eye["seed"] = sim.eye_seed
            eye["t_swap_ns"] = sim.eye_t_ns
            chans.eye.write(eye)
        write_source(clock.now_ns())
        health.set(stage=ch.STAGE_READY, info=json.dumps(_source_info(src)))
        if src.finite:  # a recording: none of it may go unseen, so wait for the control loop and for perception
            hrec = np.zeros((), ch.HEALTH_DTYPE)
            while not chans.exit_requested(exit_rec):
                chans.health["perception"].read(hrec)
                if chans.status.version() > 0 and int(hrec["stage"]) in (ch.STAGE_READY, ch.STAGE_RUNNING):
                    break
                health.beat(0)
                time.sleep(0.005)
        frames = 0
        ended = False
        next_truth = 0
        while not chans.exit_requested(exit_rec):
            if sim is not None:
                v = chans.insertion.version()
                if v != ins_ver and chans.insertion.read(ins) > 0:
                    ins_ver = v
                    if int(ins["index"]) != int(eye["index"]):
                        sim.new_eye(int(ins["seed"]))  # acquisition restarts once the new eye is warm
                        t_swap = sim.eye_t_ns
                        faults.world = getattr(sim, "world", None)
                        faults.tissue = getattr(faults.world, "tissue", None)
                        late.clear()
                        if chans.axes.version():
                            chans.axes.read(axes)
                            pos[:] = axes["pos_m"][:3]
                        sim.record_tip(t_swap, pos)
                        truth["min_rpe_margin_m"] = np.inf
                        truth["max_rel_depth"] = -np.inf
                        eye["index"] = ins["index"]
                        eye["seed"] = sim.eye_seed
                        eye["t_swap_ns"] = sim.eye_t_ns
                        chans.eye.write(eye)
                v = chans.axes.version()
                if v != axes_ver and chans.axes.read(axes) > 0:
                    axes_ver = v
                    pos[:] = axes["pos_m"][:3]
                    sim.record_tip(int(axes["t_ns"]), pos)
            now = clock.now_ns()
            faults.poll(now)
            while late and now >= late[0][0]:  # fault oct_late: frames published after their hold time
                publish(*late.popleft()[1:])
            st = None
            if not ended:
                try:
                    st = src.read_into(img, READ_TIMEOUT_S)
                except EndOfStream as e:
                    ended = True
                    write_source(clock.now_ns(), ended=True)
                    health.set(info=json.dumps({**_source_info(src), "frames": frames, "end": str(e)[:200]}))
            else:
                time.sleep(READ_TIMEOUT_S)
            if st is not None and not faults.frames_stopped:  # oct_stop / oct_pause: the volume is not passed on
                out = faults.corrupt_frame(img, now)
                if out is not None:
                    g = sim.last_truth() if sim is not None else None
                    if g is not None:
                        truth["t_ns"] = st.t_acq_ns
                        truth["frame_seq"] = st.frame_seq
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
                        late.append((now + hold, st.frame_seq, st.t_acq_ns, out.copy()))
                    else:
                        publish(st.frame_seq, st.t_acq_ns, out)
                    if g is not None:
                        chans.truth_ring.push(truth)
                    frames += 1
                    health.beat(frames)
            now = clock.now_ns()
            if (stats.frames, stats.dropped, stats.reconnects) != tuple(seen):
                write_source(now, ended)
            if now - health.rec["t_ns"] > 100_000_000:
                health.beat(frames)
            if sim is not None and now >= next_truth:  # ground-truth margin to the RPE at the current tip
                next_truth = now + TRUTH_PERIOD_NS
                tip, ilm_z, rpe_z = sim.truth_at(now)
                margin = rpe_z - tip[2]
                if margin < truth["min_rpe_margin_m"]:
                    truth["min_rpe_margin_m"] = margin
                rel = (tip[2] - ilm_z) / max(rpe_z - ilm_z, 1e-9)
                if rel > truth["max_rel_depth"]:
                    truth["max_rel_depth"] = rel
                truth["axis_pos_m"] = pos
                chans.truth.write(truth)
        write_source(clock.now_ns(), ended)
        health.set(stage=ch.STAGE_EXITED, info=json.dumps({**_source_info(src), "frames": frames,
                                                           "dropped": stats.dropped}))
        return 0
    except Exception as e:  # report and exit non-zero: the parent stops the run with the reason
        import traceback

        from retinject.vocab.errors import UserError

        tb = "" if isinstance(e, UserError) else traceback.format_exc()[-390:]
        health.set(stage=ch.STAGE_FAILED, error=f"{type(e).__name__}: {e}" if not isinstance(e, UserError) else str(e),
                   info=tb)
        return 1
    finally:
        if src is not None:
            src.close()
        chans.close()
