"""The perception process: newest B5-scan -> segmentation -> geometry -> estimate, one frame at a time.

Pinned to its own core (``daemon.perception_cpu``), ONNX Runtime with one intra-op thread. It waits for a
new version of the ``frame`` slot (polling every 0.5 ms: a newer frame replaces an unprocessed one, frames
never queue), copies it, runs ``retinject.rt.perception.Perception`` and publishes the estimate into the ``estimate``
slot with every timestamp (acquisition, frame complete, segmentation, geometry, publication), then pushes
the same record to the telemetry ring. A bad frame gives an estimate flagged ``F_BAD_INPUT``; it never
stops the process. An exception inside the loop is reported in the health slot and ends the process: the
controller then sees the estimate go stale and stops the needle.

Many insertions: when the parent arms a new insertion (``insertion`` slot), the first frame acquired after
its epoch (the new eye) starts with a fresh temporal reference (``Perception.reset``) and the new target p.
"""
from __future__ import annotations

import json
import time

import numpy as np


def run_perception(cfg_raw: dict, spec, fault_plan: list | None = None) -> int:
    from retinject.rt.daemon import channels as ch
    from retinject.rt.daemon import faults as flt
    from retinject.rt.daemon.rtutil import apply_rt, freeze_gc
    from retinject.rt.daemon.telemetry import FRAME_DTYPE

    cfg, clock, chans, health = ch.attach_child(cfg_raw, spec, "perception")
    try:
        # pin now, but SCHED_FIFO only after the warm-up: a CPU-bound FIFO task (Numba compiling a cold cache)
        # would eat the CPU's RT budget and get the simulated drives on the same CPU throttled
        apply_rt(cfg.daemon.perception_cpu, None, lock_memory=False, want_rt=cfg.daemon.rt)
        from retinject.rt.perception import Perception

        perc = Perception(cfg)
        perc.warmup()
        # no mlockall here: faulting in ~400 MB of model and kernel arenas is a long non-preemptible stretch in the
        # kernel (no PREEMPT_RT) that would stall the simulated drives on this CPU; nothing here is swapped anyway
        rt_info = apply_rt(cfg.daemon.perception_cpu, cfg.daemon.perception_priority or None, lock_memory=False,
                           want_rt=cfg.daemon.rt)
        trig = flt.Trigger(fault_plan or [], flt.PERCEPTION_KINDS, chans.status)
        frame = np.zeros((), ch.frame_dtype(spec.shape))
        est = np.zeros((), np.dtype(chans.estimate.dtype))
        rec = np.zeros((), FRAME_DTYPE)
        for n in FRAME_DTYPE.names:
            if FRAME_DTYPE[n].kind == "f":
                rec[n] = np.nan
        exit_rec = np.zeros((), ch.EXIT_DTYPE)
        freeze_gc()
        health.set(stage=ch.STAGE_READY, info=json.dumps({"rt": rt_info}, default=str))
        last = chans.frame.version()
        ins = np.zeros((), ch.INSERTION_DTYPE)
        ins_ver = 0
        ins_done = 0  # index of the insertion whose reset was done (0: the first, nothing to reset)
        ins_epoch = -1
        ins_p = float("nan")
        slow_ns = 0
        frames = 0
        names = est.dtype.names
        while not chans.exit_requested(exit_rec):
            for f in trig.due(clock.now_ns()):
                if f["kind"] == "perc_crash":
                    import os

                    os._exit(3)
                elif f["kind"] == "perc_hang":
                    while True:
                        time.sleep(1.0)
                elif f["kind"] == "perc_slow":
                    slow_ns = int(float(f.get("extra_ms", 200.0)) * 1e6)
                elif f["kind"] == "perc_motion_blind":
                    perc.motion_blind = True
            v = chans.frame.version()
            if v == last:
                now = clock.now_ns()
                if now - health.rec["t_ns"] > 100_000_000:  # alive while waiting for frames
                    health.beat(frames)
                time.sleep(0.0005)
                continue
            if chans.frame.read(frame) < 0:
                continue
            last = v
            iv = chans.insertion.version()
            if iv != ins_ver and chans.insertion.read(ins) > 0:
                ins_ver = iv
                ins_p = float(ins["p"])
                if ins_p == ins_p:
                    perc.target_p = ins_p  # the target of the insertion (START --p)
                if ins["armed"] and int(ins["index"]) != ins_done:
                    ins_epoch = int(ins["epoch_ns"])
            if ins_epoch >= 0 and int(frame["t_acq_ns"]) > ins_epoch:
                perc.reset()
                ins_done = int(ins["index"])
                ins_epoch = -1
            perc.process(frame["image"], int(frame["t_acq_ns"]), int(frame["frame_seq"]), est, clock)
            if slow_ns:
                t_end = clock.now_ns() + slow_ns
                while clock.now_ns() < t_end:
                    time.sleep(0.001)
            est["t_frame_done_ns"] = frame["t_done_ns"]
            est["t_pub_ns"] = clock.now_ns()
            chans.estimate.write(est)
            for n in names:
                rec[n] = est[n]
            chans.perc_ring.push(rec)
            # every n-th frame for telemetry; every frame for the live view (issue 18: it shows each one)
            if cfg.view.enabled or (cfg.daemon.record_frames_every and frames % cfg.daemon.record_frames_every == 0):
                labels = perc.last_labels
                if labels is not None and labels.shape == tuple(spec.label_shape):
                    r = chans.labels.begin()
                    r["frame_seq"] = frame["frame_seq"]
                    r["shape"] = labels.shape
                    r["labels"] = labels
                    chans.labels.commit()
            frames += 1
            health.beat(frames)
        health.set(stage=ch.STAGE_EXITED)
        return 0
    except Exception as e:
        import traceback

        health.set(stage=ch.STAGE_FAILED, error=f"{type(e).__name__}: {e}", info=traceback.format_exc()[-390:])
        return 1
    finally:
        chans.close()
