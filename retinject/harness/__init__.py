"""The lockstep harness: the daemon's control cycle against simulated parts on a simulated clock.

``Lockstep(cfg, eye, robot, estimates, hooks=..., observers=...)`` (``lockstep.py``) is the one loop, used by the
experiments (``retinject.experiments``) and the tests; its parts follow the ``typing.Protocol``s in
``protocols.py`` (``Robot``, ``Estimates``, ``Eye``). Ready parts: ``robots.LagAxes``, ``robots.CanRobot``,
``estimates.TruthEstimates``, ``eyes.RigidEye``; ``trials.make_trial`` / ``rigid_trial`` build the control
tests' trial. Every trial is scored by ``retinject.rt.scoring.InsertionScore`` (the daemon's score too).
See ``examples/02_closed_loop_in_lockstep.py``.
"""
from .estimates import TruthEstimates
from .eyes import RigidEye
from .lockstep import TERMINAL, Lockstep, LoopHooks, Observer, ScoreObserver
from .protocols import Estimates, Eye, Robot
from .robots import CanRobot, LagAxes, RobotError
from .trials import LATENCY_MODELS, ControlTrial, TrialResult, make_trial, rigid_trial, sim_config

__all__ = ["CanRobot", "ControlTrial", "Estimates", "Eye", "LATENCY_MODELS", "LagAxes", "Lockstep", "LoopHooks",
           "Observer", "RigidEye", "Robot", "RobotError", "ScoreObserver", "TERMINAL", "TrialResult", "TruthEstimates",
           "make_trial", "rigid_trial", "sim_config"]
