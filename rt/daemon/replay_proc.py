"""The replay OCT source process: B5-scans of a recording (``retinject simulate`` or a lab's own) published
into the ``frame`` slot at the recording's own frame rate, as a live scanner would deliver them.

Used with ``daemon.oct_source = "replay"`` (``daemon.replay_file``): the daemon's perception and control
then run on recorded images - to replay an experiment, or to run the real-time chain against real drives
(``daemon.sim_drives = false``) without a scanner. The images do not follow the robot, so the controller's
envelope (travel, age, plausibility) is what ends such a run. Frames are re-stamped on this machine's
monotonic clock: ``t_acq`` = the moment the frame would have been mid-acquisition (publication time minus
half a period), keeping the recorded spacing. When the recording ends, frames stop (the controller then
sees stale estimates and stops, as with a scanner that stops sending).
"""
from __future__ import annotations

import json
import time

import numpy as np


def run_replay(cfg_raw: dict, spec, fault_plan: list | None = None) -> int:
    from drivers.oct.sources import ReplaySource
    from rt.daemon import channels as ch
    from rt.daemon import faults as flt

    cfg, clock, chans, health = ch.attach_child(cfg_raw, spec, "world")
    try:
        src = ReplaySource(cfg.daemon.replay_file, loop=False)
        if src.geom.shape != tuple(spec.shape):
            raise ValueError(f"recording {cfg.daemon.replay_file} holds scans of shape {src.geom.shape}, "
                             f"the configured scan is {tuple(spec.shape)}")
        faults = flt.WorldFaults(fault_plan or [], chans.status, None)
        img = np.zeros(spec.shape, np.uint8)
        exit_rec = np.zeros((), ch.EXIT_DTYPE)
        first = src.next_frame(img_out=img)
        if first is None:
            raise ValueError(f"recording {cfg.daemon.replay_file} holds no frame")
        period = int(cfg.sim.frame_period * 1e9)
        health.set(stage=ch.STAGE_READY, info=json.dumps({"replay": cfg.daemon.replay_file,
                                                           "truncated": src.truncated}))
        # a recording is finite: none of it may go unseen, so wait for the control loop and for perception
        hrec = np.zeros((), ch.HEALTH_DTYPE)
        while not chans.exit_requested(exit_rec):
            chans.health["perception"].read(hrec)
            if chans.status.version() > 0 and int(hrec["stage"]) in (ch.STAGE_READY, ch.STAGE_RUNNING):
                break
            time.sleep(0.005)
        frames = 0
        prev_t = first.t_acq_ns
        fr = first
        t_next = clock.now_ns() + period
        while not chans.exit_requested(exit_rec):
            now = clock.now_ns()
            faults.poll(now)
            if fr is not None and now >= t_next and not faults.frames_stopped:
                out = faults.corrupt_frame(img, now)
                if out is not None:
                    r = chans.frame.begin()
                    r["frame_seq"] = fr.frame_seq
                    r["t_acq_ns"] = now - period // 2
                    r["image"] = out
                    r["t_done_ns"] = clock.now_ns()
                    chans.frame.commit()
                    frames += 1
                    health.beat(frames)
                fr = src.next_frame(img_out=img)
                if fr is not None:
                    step = fr.t_acq_ns - prev_t
                    period = step if step > 0 else period
                    prev_t = fr.t_acq_ns
                t_next += period
            if now - health.rec["t_ns"] > 100_000_000:
                health.beat(frames)
            time.sleep(0.001)
        src.close()
        health.set(stage=ch.STAGE_EXITED, info=json.dumps({"frames": frames}))
        return 0
    except Exception as e:
        health.set(stage=ch.STAGE_FAILED, error=f"{type(e).__name__}: {e}")
        return 1
    finally:
        chans.close()
