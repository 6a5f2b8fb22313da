"""02: one autonomous insertion in lockstep: the real controller against the simulated eye, on a simulated clock.

The loop is ``retinject.harness.Lockstep``: per control period it runs the daemon's control cycle (read drive
feedback -> ``Controller.step`` -> write set-points) against an eye, a robot and an estimate source, each an
object that follows a ``typing.Protocol`` (``retinject.harness.protocols``). Every trial is scored by the one
score the daemon also uses (``retinject.rt.scoring``). Runs in a few seconds:

    python examples/02_closed_loop_in_lockstep.py [--p 0.6] [--seed 0] [--json]
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from retinject.drivers.sim.tissue import EyeParams, Tissue  # noqa: E402
from retinject.harness import LagAxes, Lockstep, ScoreObserver, TruthEstimates, sim_config  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--p", type=float, default=0.6, help="target relative depth (0 ILM, 1 RPE)")
    ap.add_argument("--seed", type=int, default=0, help="eye seed (0: the default eye)")
    ap.add_argument("--json", action="store_true", help="the score as one JSON object")
    a = ap.parse_args(argv)
    if not 0.05 <= a.p <= 0.95:
        print("02_closed_loop_in_lockstep: --p must be within 0.05..0.95", file=sys.stderr)
        return 2
    # an unattended insertion (auto start/retract), a short injection
    cfg = sim_config({"control.target_p": a.p, "pump.volume_ul": 10.0, "sim.randomize_eye": a.seed > 0})
    geom = cfg.scan_geometry()
    eye = Tissue(EyeParams.sample(np.random.default_rng(a.seed)) if a.seed else EyeParams.default(), geom)
    robot = LagAxes(cfg)  # or retinject.harness.CanRobot(cfg): the CiA 402 master and simulated drives
    estimates = TruthEstimates(geom, a.p, frame_period_s=0.115, seed=a.seed)  # ground truth + noise, ~30 ms late
    score = ScoreObserver(a.p)
    loop = Lockstep(cfg, eye, robot, estimates, observers=[score])
    loop.begin()
    state = loop.loop(n_cycles=40 * 500)  # at most 40 s at 500 Hz; ends at INJECTED (or a stop)
    r = score.score.result()
    if a.json:
        print(json.dumps({"state": int(state), **r}))
    else:
        print(f"ended in state {state} after {loop.clock.now_ns() / 1e9:.1f} s simulated: "
              f"success {r['success']}, final error {r['final_error_um']:.1f} um "
              f"({r['final_error_pct']:.1f} % of the thickness), RPE breached {r['rpe_breach']}")
    return 0 if r["success"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
