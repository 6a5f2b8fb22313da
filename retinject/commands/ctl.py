"""``retinject ctl``: operator commands to a running daemon over its Unix socket."""
from __future__ import annotations

import json

HELP = "operator commands to a running daemon: start|pause|resume|stop|retract|estop|inject|status|reset"
ACTIONS = ("start", "pause", "resume", "stop", "retract", "estop", "inject", "status", "reset")


def add_arguments(p) -> None:
    p.add_argument("action", metavar="COMMAND", choices=ACTIONS,
                   help="what to ask the daemon (reset: end this insertion and prepare the next one in the same daemon)")
    from retinject.commands._args import nonempty, number

    p.add_argument("--p", type=float, default=None, metavar="P",
                   help="start: target relative depth of this insertion (0 ILM, 1 RPE; default: control.target_p)")
    p.add_argument("--seed", type=int, default=None,
                   help="reset: seed of the next simulated eye (default: sim.seed + insertion number)")
    p.add_argument("--socket", type=nonempty("--socket path"), help="operator socket path (default: daemon.socket of the configuration)")
    p.add_argument("--config", type=nonempty("--config path"), help="TOML configuration to take the socket path from")
    p.add_argument("--timeout", type=number(float, 0.0, 600.0, lo_open=True), default=3.0,
                   help="seconds to wait for the answer, 0 < s <= 600 (default 3)")
    p.add_argument("--json", action="store_true", help="print the daemon's reply as one JSON object")


def run(args) -> int:
    import sys

    from retinject.vocab.errors import UserError
    from retinject.rt.daemon.opclient import send_command

    if not (0 < args.timeout <= 600):
        raise UserError(f"--timeout {args.timeout}: expected 0 < seconds <= 600")
    extra = {}
    if args.p is not None:
        if args.action != "start":
            raise UserError(f"--p goes with 'start' (the target of the insertion it starts), not {args.action!r}")
        if not (0.05 <= args.p <= 0.95):
            raise UserError(f"--p {args.p:g}: expected 0.05 <= p <= 0.95 (relative depth: 0 ILM, 1 RPE)")
        extra["p"] = args.p
    if args.seed is not None:
        if args.action != "reset":
            raise UserError(f"--seed goes with 'reset' (the next eye), not {args.action!r}")
        if not (0 <= args.seed < 2**31):
            raise UserError(f"--seed {args.seed}: expected 0 <= seed < 2^31")
        extra["seed"] = args.seed
    path = args.socket
    if path is None:
        from retinject.config import load_config

        path = load_config(args.config).daemon.socket
    reply = send_command(path, args.action, timeout=args.timeout, **extra)
    if args.json:
        print(json.dumps(reply))
    elif reply.get("ok"):
        rest = {k: v for k, v in reply.items() if k not in ("ok", "cmd")}
        if args.action == "status":
            for k, v in rest.items():
                if k == "fault" and isinstance(v, dict):  # one line an operator can act on
                    v = f"{v.get('reason')} {v.get('message', '')}".strip()
                print(f"{k}: {v}")
        elif rest.get("accepted") is True and "from_state" in rest:
            print(f"{args.action}: accepted ({rest['from_state']} -> {rest.get('state')}, {rest.get('reason')})")
        else:
            print(f"{args.action}: ok" + (f" ({', '.join(f'{k}={v}' for k, v in rest.items())})" if rest else ""))
    if not reply.get("ok"):
        # a refused command: the controller's reason (it names the command and the state), exit status 1
        print(f"retinject ctl {args.action}: {reply.get('error') or 'refused (no reason given)'}", file=sys.stderr)
        return 1
    return 0
