"""No allocation in steady state: tracemalloc over many control steps shows no growth, and one step's
transient peak is a few hundred bytes (Python floats/tuples that are freed in the same step)."""
import gc
import tracemalloc

from retinject.harness import sim_config
from retinject.rt.control.controller import Controller
from retinject.vocab.records import PumpState, empty_command, empty_feedback
from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND, MO_READY, MO_VALID, empty_estimate
from retinject.vocab.states import State


class Plant:
    """Minimal in-place plant: rigid layers, perfect axis, estimates every 57 cycles, 30 ms late."""

    def __init__(self, ctl):
        self.c = ctl
        self.est, self.fb, self.out = empty_estimate(), empty_feedback(), empty_command()
        self.fb["drives_ok"] = 1
        self.fb["pump_state"] = int(PumpState.IDLE)
        self.s = 0.0
        self.z = 0.0
        self.k = 0
        self.seq = 0

    def steps(self, n):
        c, est, fb, out = self.c, self.est, self.fb, self.out
        dt_ns = c.dt_ns
        for _ in range(n):
            self.k += 1
            t = self.k * dt_ns
            if self.k % 57 == 0:
                self.seq += 1
                tacq = t - 30_000_000
                sa = c.ring.interp(tacq)[0]
                est["frame_seq"] = self.seq
                est["t_acq_ns"] = tacq
                est["flags"] = F_NEEDLE_FOUND | F_LAYERS_FOUND
                est["tip_z_m"] = 0.9e-3 + (sa if sa == sa else 0.0) * c.sin_a
                est["ilm_z_m"] = 1.0e-3
                est["rpe_z_m"] = 1.49e-3
                est["confidence"] = 1.0
                est["tip_conf"] = est["ilm_conf"] = est["rpe_conf"] = 1.0
                est["ilm_median_z_m"] = 1.0e-3
                # a ready motion model (breathing + heartbeat): the compensation's per-cycle prediction runs
                est["mo_flags"] = MO_VALID | MO_READY
                est["mo_t_ref_ns"] = tacq
                for k, v in (("mo_z_m", 0.0), ("mo_v_m_s", 1e-6), ("mo_a1_m", 40e-6), ("mo_b1_m", 20e-6),
                             ("mo_w1_rad_s", 1.8), ("mo_g1", 1.0), ("mo_a2_m", 8e-6), ("mo_b2_m", -3e-6),
                             ("mo_w2_rad_s", 7.5), ("mo_g2", 0.9), ("mo_var_m2", 1e-12), ("mo_var_rate_m2_s", 1e-11),
                             ("mo_pvv_m2_s2", 1e-12)):
                    est[k] = v
            fb["t_ns"] = t
            fb["s_m"] = self.s
            fb["z_m"] = self.z
            c.step(t, est, fb, 0, out)
            if out["pump_cmd"] == 1:
                fb["pump_state"] = int(PumpState.INFUSING)
            self.s += out["v_insert_m_s"].item() * c.dt
            self.z += out["v_z_m_s"].item() * c.dt  # ideal Z axis (the compensation moves it; motion supervision checks it)


def test_no_allocation_in_steady_state():
    cfg = sim_config({"control.motion_compensation": True, "control.compression_prediction": True,
                      "control.auto_inject": True, "control.hold_s": 1.0})
    c = Controller.from_config(cfg)
    p = Plant(c)
    p.steps(4000)  # through APPROACH and INSERT into HOLD/INJECT: every code path warmed up
    assert c.state in (State.HOLD, State.INJECT, State.INSERT), c.state
    gc.collect()
    tracemalloc.start()
    try:
        p.steps(200)
        before, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        p.steps(8000)
        after, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    growth = after - before
    assert growth <= 256, f"memory grew by {growth} bytes over 8000 steps"
    assert peak - before <= 4096, f"transient peak {peak - before} bytes"
    print(f"growth {growth} B over 8000 steps, transient peak {peak - before} B")
