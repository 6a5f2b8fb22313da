"""03 - Drive a simulated CiA 402 drive with the CAN master.

One simulated servo axis (``SimDrive``, node 1) and the CiA 402 master on an in-process CAN bus (``LocalBus``),
in lockstep with a simulated clock: ``configure`` brings the drive to OPERATION ENABLED over NMT and SDO,
``activate`` allows commands, then every ``cycle`` (500 Hz) sends the velocity set-point (RPDO) and the SYNC and
reads the position the drive reported (TPDO). The master takes its parameters as a plain record
(``CanMasterParams``); a daemon builds it from its configuration with ``CanMasterParams.from_config(cfg)``.

    python examples/03_drive_a_simulated_cia402_drive.py
"""
from __future__ import annotations

from retinject.vocab.cia402 import DS402
from retinject.drivers.can.cia402_master import CanMasterParams, Cia402Master
from retinject.drivers.can.drive_sim import DriveSimRunner, SimDrive
from retinject.drivers.can.localbus import LocalBus
from retinject.vocab.clock import SimClock

VELOCITY = 0.5e-3  # m/s
SECONDS = 1.0


def main() -> float:
    """Returns the drive's position after ``SECONDS`` at ``VELOCITY`` (m)."""
    params = CanMasterParams(nodes=(1,), rate_hz=500.0)
    clock = SimClock(0)
    master_bus, drive_bus = LocalBus("example-03"), LocalBus("example-03")
    drive = SimDrive(1, counts_per_mm=params.counts_per_mm)
    runner = DriveSimRunner(drive_bus, [drive], clock=lambda: clock.now_ns() * 1e-9)
    master = Cia402Master(params, bus=master_bus, clock=clock)

    def pump() -> None:  # start-up waits for the drive's answers: let 1 ms of simulated time pass
        clock.advance(1_000_000)
        runner.poll_once(clock.now_ns() * 1e-9)

    try:
        master.configure(pump=pump)
        print(f"node 1: {DS402(drive.state).name} after {clock.now_ns() * 1e-6:.0f} ms of simulated start-up; "
              f"{master.bus_load}")
        master.activate()
        for k in range(int(SECONDS * params.rate_hz)):
            fb = master.cycle([VELOCITY], clock.now_ns())
            runner.poll_once(clock.now_ns() * 1e-9)
            clock.advance(master.period_ns)
            if k % 100 == 0:
                print(f"t = {k / params.rate_hz:.2f} s: position {fb.pos_m[0] * 1e3:.4f} mm, "
                      f"velocity {fb.vel_m_s[0] * 1e3:.3f} mm/s, {fb.describe()}")
        if not fb.ok:
            raise SystemExit(f"the drive faulted: {fb.describe()}")
        print(f"after {SECONDS:g} s at {VELOCITY * 1e3:g} mm/s: position {fb.pos_m[0] * 1e3:.4f} mm "
              f"(the drive itself: {drive.position_m * 1e3:.4f} mm)")
        return float(fb.pos_m[0])
    finally:
        print("shutdown:", master.shutdown(pump=pump))
        master_bus.shutdown()
        drive_bus.shutdown()


if __name__ == "__main__":
    main()
