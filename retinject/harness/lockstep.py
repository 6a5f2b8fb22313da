"""The one lockstep loop: the daemon's control cycle (``retinject.rt.control.cycle.ControlCycle``: read -> update -> write
around the real ``Controller``) against a simulated eye, robot and estimate source on a ``SimClock``,
deterministic for a seed and as fast as the CPU allows.

Per control period, in the daemon's order: hooks' faults due now -> pump service (every ``pump_period_s``) ->
the eye advances to now with the needle where the robot put it -> the estimate source is polled -> read (drive
feedback, pump) -> update (``Controller.step``, with an operator command) -> observers -> write (set-points to
the robot) -> the robot and the clock advance by one period (more while a hook says the cycle overran).

Parts: any ``protocols.Robot``, ``protocols.Estimates``, ``protocols.Eye``; ``hooks`` (``LoopHooks``) let faults
in where the daemon's processes apply them; ``observers`` see every cycle (``Observer``: the score
``retinject.rt.scoring.InsertionScore`` is fed by ``ScoreObserver``; the experiments add their own).
"""
from __future__ import annotations

from retinject.vocab.clock import SimClock
from retinject.vocab.states import State
from retinject.rt.control.controller import Controller
from retinject.rt.control.cycle import ControlCycle
from retinject.rt.kinematics import Kinematics
from retinject.rt.scoring import BAND_UM, InsertionScore

_IDLE = int(State.IDLE)
#: the states that end a trial by default
TERMINAL = frozenset({int(State.INJECTED), int(State.DONE), int(State.FAULT), int(State.ESTOP), int(State.STOPPED)})


class LoopHooks:
    """Where a lockstep trial lets faults in: the points of the one loop that correspond to where the daemon's
    processes apply a fault plan (``retinject.rt.daemon.faults``). The default methods do nothing; a fault campaign
    (``retinject.experiments.chaos``) overrides them.

    * ``begin(trial)``: once, before the first cycle; ``trial`` is the ``Lockstep`` (``cfg``, ``eye``, ``tissue``
      (the same), ``world``, ``robot``, ``estimates``, ``pump_device``, ``pump``, ``controller``, ``clock``,
      ``out``, ``est_rec``, ``fb``);
    * ``before_cycle(t_ns)``: at the top of each cycle (world, drives, perception and pump faults due now);
    * ``overruns(t_ns)``: the control periods missed in the last second (the scheduler's count; fault
      ``overrun_storm``);
    * ``command(t_ns)``: the operator command of this cycle (0 none);
    * ``after_cycle(t_ns, gt)``: after the set-points went out (record the cycle; ``gt``: the eye's truth);
    * ``periods(t_ns)``: how many control periods this cycle took (1; more while the cycle overran: the
      scheduler skips the deadlines that passed, the drives hold the last set-point meanwhile);
    * ``finished(t_ns, state)``: True ends the trial (None: the default rule, a terminal state);
    * ``end(t_ns)``: after the last cycle, with the drives still on the bus (shut them down, check them).
    """

    def begin(self, trial) -> None:
        pass

    def before_cycle(self, t_ns: int) -> None:
        pass

    def overruns(self, t_ns: int) -> int:
        return 0

    def command(self, t_ns: int) -> int:
        return 0

    def after_cycle(self, t_ns: int, gt) -> None:
        pass

    def periods(self, t_ns: int) -> int:
        return 1

    def finished(self, t_ns: int, state: int):
        return None

    def end(self, t_ns: int) -> None:
        """After the last cycle, before the robot is closed (drives still on the bus)."""


class Observer:
    """Sees every cycle of a ``Lockstep`` (after the controller's update, before the set-points go out)."""

    def begin(self, loop: Lockstep) -> None:
        pass

    def cycle(self, loop: Lockstep, t_ns: int, state: int, gt, new_estimate: bool) -> None:
        pass


class ScoreObserver(Observer):
    """Feeds the one score (``retinject.rt.scoring.InsertionScore``) with the eye's truth at every control period."""

    def __init__(self, p: float, band_um: float = BAND_UM) -> None:
        self.p = float(p)
        self.band_um = float(band_um)
        self.score = InsertionScore(self.p, self.band_um)

    def begin(self, loop) -> None:
        self.score = InsertionScore(self.p, self.band_um)

    def cycle(self, loop, t_ns, state, gt, new_estimate) -> None:
        self.score.sample(state, gt.tip_xyz_m[2], gt.ilm_z_m, gt.rpe_z_m, gt.thickness_m, gt.rel_depth)


class Lockstep:
    """The loop over its parts. ``frame_period_s``: the OCT frame period the controller's estimate-age limit is
    counted in (default: the source's ``T_ns``, else ``sim.frame_period_ms``). ``controller``: a ready one
    (default ``Controller.from_config(cfg, frame period)``); ``pump``: a ``retinject.drivers.pump.PumpService`` (default: the
    configured syringe pump over the simulated pump device on this loop's clock).

    ``begin()`` / ``cycle(op_cmd)`` / ``finish()`` drive it step by step (tests send operator commands);
    ``run()`` does a whole trial. Attributes for tests and hooks: ``clock``, ``cc`` (the ``ControlCycle``) with
    ``est_rec`` / ``fb`` / ``out``, ``gt`` (the eye's truth this cycle), ``state``."""

    def __init__(self, cfg, eye, robot, estimates, *, hooks: LoopHooks | None = None, observers=(),
                 controller: Controller | None = None, pump=None, pump_period_s: float = 0.02,
                 frame_period_s: float | None = None, world=None) -> None:
        self.cfg = cfg
        self.eye = self.tissue = eye
        self.robot = robot
        self.estimates = estimates
        self.hooks = hooks
        self.observers = list(observers)
        self.world = world
        if frame_period_s is not None:
            fp_ns = int(round(frame_period_s * 1e9))
        else:
            fp_ns = int(getattr(estimates, "T_ns", 0)) or int(round(cfg.sim.frame_period * 1e9))
        self.frame_period_ns = fp_ns
        self.controller = controller if controller is not None else Controller.from_config(cfg, fp_ns)
        self.cc = ControlCycle(self.controller, Kinematics.from_config(cfg))
        self.est_rec, self.fb, self.out = self.cc.est, self.cc.fb, self.cc.out
        self.clock = SimClock(0)
        self.pump_device = None
        if pump is None:
            from retinject.drivers.pump import PumpService, SimPumpDevice, SimPumpSerial, SyringePump

            self.pump_device = SimPumpDevice(now_s=lambda: self.clock.now_ns() * 1e-9)
            p = cfg.pump
            pump = PumpService(SyringePump(SimPumpSerial(self.pump_device), p.address, p.timeout_s),
                               p.syringe_diameter_mm, p.rate_ul_min, p.volume_ul)
        self.pump = pump
        self.pump_period_ns = int(pump_period_s * 1e9)
        self._record_tip = getattr(estimates, "record_tip", None)
        self.gt = None
        self.state = int(State.INIT)
        self.cycles = 0

    # ------------------------------------------------------------------ step by step
    def begin(self) -> None:
        """A fresh trial at t = 0: robot, eye, estimates, records, controller and pump reset."""
        self.clock = SimClock(0)  # (the simulated pump reads self.clock through a closure)
        self.robot.reset(self.eye.tip0_xyz_m)
        self.eye.reset()
        self.estimates.reset()
        self.cc.reset(self.clock.now_ns())
        self.pump.configure()
        self.cc.pump(self.pump.state, 0.0)
        self._next_pump = 0
        self.state = int(State.INIT)
        self.cycles = 0
        self.gt = None
        if self.hooks is not None:
            self.hooks.begin(self)
        for ob in self.observers:
            ob.begin(self)

    def cycle(self, op_cmd: int = 0, op_reason: int = 0) -> int:
        """One control period; returns the supervisor state after it. ``op_reason``: a STOP's ``Reason``."""
        hooks, rob, eye, cc = self.hooks, self.robot, self.eye, self.cc
        t_ns = self.clock.now_ns()
        if hooks is not None:
            hooks.before_cycle(t_ns)
        if t_ns >= self._next_pump:
            st_p, vol = self.pump.service(int(self.out["pump_cmd"]))
            cc.pump(st_p, vol)
            self._next_pump += self.pump_period_ns
        eye.advance(t_ns * 1e-9, rob.tip_xyz())
        self.gt = gt = eye.ground_truth()
        if self._record_tip is not None:
            self._record_tip(t_ns, rob.axis_pos())
        new = self.estimates.poll(t_ns, eye, self.est_rec)
        f = rob.feedback()
        if hooks is not None:
            overruns = hooks.overruns(t_ns)
            op = hooks.command(t_ns) or op_cmd
        else:
            overruns = getattr(f, "overruns", 0)
            op = op_cmd
        cc.read(t_ns, f.pos_m, f.vel_m_s, f.ok, f.reason, overruns)
        st = self.state = cc.update(t_ns, int(op), int(op_reason))
        for ob in self.observers:
            ob.cycle(self, t_ns, st, gt, new)
        rob.command(cc.write(), cc.quick_stop)
        m = 1
        if hooks is not None:
            hooks.after_cycle(t_ns, gt)
            m = hooks.periods(t_ns)
        dt_ns = self.controller.dt_ns
        rob.step(self.controller.dt * m)
        self.clock.advance(dt_ns * m)
        self.cycles += 1
        return st

    def run_until(self, states, max_s: float = 40.0) -> int:
        """Cycle until the state is one of ``states`` (or ``max_s`` of simulated time passed)."""
        states = {int(s) for s in (states if hasattr(states, "__iter__") else (states,))}
        end = self.clock.now_ns() + int(max_s * 1e9)
        st = int(self.out["state"])
        while st not in states and self.clock.now_ns() < end:
            st = self.cycle()
        return st

    def loop(self, n_cycles: int, stop=TERMINAL, max_idle_s: float | None = None) -> int:
        """At most ``n_cycles`` cycles; ends after a cycle in a state of ``stop`` (or when the hooks say so), or
        when the trial has not left IDLE after ``max_idle_s`` of simulated time. Returns the last state."""
        hooks = self.hooks
        st = self.state
        for _ in range(int(n_cycles)):
            t_ns = self.clock.now_ns()
            st = self.cycle()
            end = hooks.finished(t_ns, st) if hooks is not None else None
            if end or (end is None and st in stop):
                break
            if max_idle_s is not None and st <= _IDLE and t_ns * 1e-9 > max_idle_s:
                break  # never started (e.g. no valid estimate to start from)
        if hooks is not None:
            hooks.end(self.clock.now_ns())
        return st
