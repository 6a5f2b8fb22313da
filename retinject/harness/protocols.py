"""What the lockstep harness needs of its parts (``typing.Protocol``s: any object with these methods will do).

* ``Robot``: the drives and the stage that carries the needle (``robots.LagAxes``, ``robots.CanRobot``);
* ``Estimates``: where the estimates come from (``estimates.TruthEstimates``, and the renderer + perception
  source ``retinject.experiments.lockstep.PerceptionEstimates``);
* ``Eye``: the tissue the needle goes into (``retinject.drivers.sim.tissue.Tissue``, ``eyes.RigidEye``).

Units: m, m/s, s; times in ns of the harness's ``SimClock``.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable


class DriveFeedback(Protocol):
    """One cycle's drive feedback (the shape of ``retinject.drivers.can.cia402_master.CanFeedback``)."""

    pos_m: object  # axis positions (n_axes,), m
    vel_m_s: object  # axis velocities (n_axes,), m/s
    ok: bool  # every drive enabled without fault
    reason: int  # a ``Reason`` of a drive fault (0 none)


@runtime_checkable
class Robot(Protocol):
    def reset(self, tip0_xyz_m) -> None:
        """A new insertion with the needle tip at ``tip0_xyz_m`` (3,) m; the stage keeps where it is."""

    def feedback(self) -> DriveFeedback:
        """The drive feedback the controller reads this cycle."""

    def command(self, axis_vel_m_s, quick_stop: bool) -> None:
        """This cycle's axis velocity set-points (m/s); ``quick_stop``: the controller's ESTOP."""

    def step(self, dt_s: float) -> None:
        """Advance the drives by ``dt_s`` (one or more control periods)."""

    def tip_xyz(self) -> object:
        """The true needle tip (3,) m."""

    def axis_pos(self) -> object:
        """The true axis positions (n_axes,) m (the scanner's tip history)."""

    def close(self) -> None:
        """Release the bus and drives (idempotent)."""


@runtime_checkable
class Estimates(Protocol):
    def reset(self) -> None:
        """A new insertion: forget frames and pending estimates."""

    def poll(self, t_ns: int, eye, est_rec) -> bool:
        """Publish into the 0-d ``ESTIMATE_DTYPE`` record ``est_rec`` what became available by ``t_ns``; True when a
        new record was published this cycle."""


@runtime_checkable
class Eye(Protocol):
    tip0_xyz_m: object  # the needle's start (3,) m, above the ILM

    def reset(self) -> None:
        """The undeformed eye at t = 0."""

    def advance(self, t_s: float, tip_xyz_m) -> None:
        """Step the tissue to ``t_s`` with the needle tip at ``tip_xyz_m``."""

    def ground_truth(self):
        """Truth now: ``tip_xyz_m``, ``ilm_z_m``, ``rpe_z_m``, ``thickness_m``, ``rel_depth`` (and for the
        simulated eye ``eye_motion_z_m``, ``punctured``, ...)."""

    def layer_rows(self, ilm_out, rpe_out) -> None:
        """The ILM / RPE rows (n_slices, n_ascans) of the deformed eye."""
