"""The simulated drives process: one ``SimDrive`` (CiA 402, CSV) per configured node, on the CAN bus.

Real drives are separate devices; so are these: their own process, so that neither the control loop nor
the OCT renderer (which holds the GIL between its Numba kernels) can delay a drive's answer to SYNC. The
runner steps every drive each millisecond; after each step the stage positions (m) go into the ``axes``
slot, which the simulated world reads to place the needle. Drive and bus faults of a fault plan are
applied here.
"""
from __future__ import annotations

import gc
import json
import threading
import time

import numpy as np


def run_drives(cfg_raw: dict, spec, fault_plan: list | None = None) -> int:
    import can

    from retinject.drivers.can.drive_sim import DriveSimRunner, SimDrive
    from retinject.rt.daemon import channels as ch
    from retinject.rt.daemon import faults as flt
    from retinject.rt.daemon.rtutil import apply_rt

    cfg, clock, chans, health = ch.attach_child(cfg_raw, spec, "drives")
    bus = None
    try:
        nodes = list(cfg.can.nodes)
        bus = can.Bus(interface=cfg.can.interface, channel=cfg.can.channel, bitrate=cfg.can.bitrate)
        drives = [SimDrive(n, counts_per_mm=cfg.robot.counts_per_mm, start_s=time.monotonic()) for n in nodes]
        faults = flt.DriveFaults(fault_plan or [], drives, chans.status, cfg.can.channel, bus=type(bus))
        pos = np.zeros(len(nodes), np.float64)
        axes = np.zeros((), ch.AXES_DTYPE)
        exit_rec = np.zeros((), ch.EXIT_DTYPE)
        stop = threading.Event()
        steps = [0]

        def on_step(now_s, runner):
            n = steps[0] = steps[0] + 1
            t = clock.now_ns()
            axes["t_ns"] = t
            axes["pos_m"][: len(pos)] = pos
            chans.axes.write(axes)
            if n % 20 == 0:
                faults.poll(t)
                if chans.exit_requested(exit_rec):
                    stop.set()
            if n % 200 == 0:
                health.beat(n)

        runner = DriveSimRunner(bus, drives, positions_out=pos, on_step=on_step)
        rt_info = apply_rt(cfg.daemon.perception_cpu, cfg.daemon.drives_priority or None, lock_memory=False,
                           want_rt=cfg.daemon.rt)
        # the long-lived heap (imports, the drives' object dictionaries: ~40k objects) out of the collector's
        # view: a full collection of it takes 20-30 ms on these machines (more when they are busy), a stall
        # that would make the drives answer SYNC late; later collections scan only the frames' own objects
        t0 = time.perf_counter()
        gc.collect()
        gc.freeze()
        gc_ms = round((time.perf_counter() - t0) * 1e3, 1)
        health.set(stage=ch.STAGE_READY, info=json.dumps({"nodes": nodes, "rt": rt_info, "gc_collect_ms": gc_ms},
                                                          default=str)[:399])
        runner.run(stop)
        health.set(stage=ch.STAGE_EXITED, info=json.dumps({"frames_in": runner.frames_in, "send_errors": runner.send_errors,
                                                             "faults_fired": [f["kind"] for f in faults.fired]}))
        return 0
    except Exception as e:
        import traceback

        health.set(stage=ch.STAGE_FAILED, error=f"{type(e).__name__}: {e}", info=traceback.format_exc()[-390:])
        return 1
    finally:
        if bus is not None:
            bus.shutdown()
        chans.close()
