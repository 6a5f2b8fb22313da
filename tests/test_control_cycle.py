"""The control cycle as read / update / write (retinject.rt.control.cycle.ControlCycle), and the cycle's telemetry slot:
the command and feedback records copied whole, read back under the flat /control/cycle names."""
import math

import numpy as np
import pytest

from retinject.harness import sim_config
from retinject.vocab.records import PumpState
from retinject.vocab.states import Command, State
from retinject.rt.control.controller import Controller
from retinject.rt.control.cycle import ControlCycle
from retinject.rt.kinematics import Kinematics


def _cycle():
    cfg = sim_config({})
    return cfg, ControlCycle(Controller.from_config(cfg), Kinematics.from_config(cfg))


def test_read_assembles_the_feedback_through_the_kinematics():
    cfg, cc = _cycle()
    a = math.radians(cfg.robot.insertion_angle_deg)
    pos = np.array([100e-6 * math.cos(a), 0.0, 100e-6 * math.sin(a) + 20e-6])  # 100 um along the axis, 20 um Z
    cc.pump(PumpState.INFUSING, 3.5)
    cc.read(123, pos, pos * 0.01, True, 0, overruns=4)
    fb = cc.fb
    assert int(fb["t_ns"]) == 123 and int(fb["drives_ok"]) == 1 and int(fb["overruns_1s"]) == 4
    assert float(fb["s_m"]) == pytest.approx(100e-6, abs=1e-9) and float(fb["z_m"]) == pytest.approx(20e-6, abs=1e-9)
    assert float(fb["v_s_m_s"]) == pytest.approx(1e-6, abs=1e-10)
    assert int(fb["pump_state"]) == PumpState.INFUSING and float(fb["pump_volume_ul"]) == 3.5
    cc.read(124, pos, pos, False, 37)
    assert int(fb["drives_ok"]) == 0 and int(fb["drive_reason"]) == 37


def test_update_and_write():
    cfg, cc = _cycle()
    cc.reset(0)
    dt = cc.controller.dt_ns
    for k in range(1, 4):
        cc.read(k * dt, np.zeros(3), np.zeros(3), True, 0)
        st = cc.update(k * dt)
    assert st == State.IDLE  # drives ready
    assert np.all(cc.write() == 0.0) and not cc.quick_stop
    cc.read(4 * dt, np.zeros(3), np.zeros(3), True, 0)
    assert cc.update(4 * dt, int(Command.ESTOP)) == State.ESTOP and cc.quick_stop
    # write() is the command through the kinematics
    cc.out["v_insert_m_s"] = 1e-4
    cc.out["v_z_m_s"] = 2e-5
    v = cc.write()
    assert np.allclose(v, Kinematics.from_config(cfg).axis_velocity(1e-4, 2e-5, np.zeros(3)))


def test_the_cycle_slot_reads_as_the_flat_telemetry_record():
    from retinject.vocab.records import empty_command, empty_feedback
    from retinject.rt.daemon.channels import CYCLE_RECORD, CYCLE_SLOT
    from retinject.rt.daemon.telemetry import CYCLE_DTYPE

    assert CYCLE_RECORD.itemsize == CYCLE_SLOT.itemsize
    assert set(CYCLE_DTYPE.names) <= set(CYCLE_RECORD.names)
    slot = np.zeros(2, CYCLE_SLOT)
    out, fb = empty_command(), empty_feedback()
    out["state"], out["v_insert_m_s"], out["pred_dist_m"], out["target_z_m"], out["flags"] = 7, 1e-4, 3e-6, 1.2e-3, 5
    fb["s_m"], fb["v_s_m_s"], fb["drives_ok"], fb["pump_state"], fb["drive_reason"] = 2e-4, 1e-5, 1, 2, 33
    slot[1]["cmd"] = out
    slot[1]["fb"] = fb
    r = slot.view(CYCLE_RECORD)[1]
    assert (r["state"], r["v_cmd_m_s"], r["dist_m"], r["target_z_m"], r["flags"]) == (7, 1e-4, 3e-6, 1.2e-3, 5)
    assert (r["s_meas_m"], r["v_meas_m_s"], r["drives_ok"], r["pump_state"], r["drive_reason"]) == (2e-4, 1e-5, 1, 2, 33)
