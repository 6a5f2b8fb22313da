"""One ``HELP`` per command: ``retinject --help`` shows each command module's own line, and stays light."""
from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys

import retinject.commands
from retinject import cli


def test_every_command_module_is_a_command():
    mods = {m.name for m in pkgutil.iter_modules(retinject.commands.__path__) if not m.name.startswith("_")}
    assert {v.rsplit(".", 1)[1] for v in cli.COMMANDS.values()} == mods


def test_help_lines_are_the_modules_own():
    p = cli.build_parser()
    sub = next(a for a in p._actions if a.dest == "command")
    shown = {c.dest: c.help for c in sub._choices_actions}
    for name, mod in cli.COMMANDS.items():
        m = importlib.import_module(mod)
        assert isinstance(m.HELP, str) and m.HELP.strip() and "\n" not in m.HELP, mod
        assert shown[name] == m.HELP, name
        assert sub.choices[name].description == m.HELP
    assert "inject" in shown["ctl"]


def test_help_imports_nothing_heavy():
    code = ("import sys\nfrom retinject import cli\ncli.build_parser()\n"
            "heavy = {'numpy', 'numba', 'onnxruntime', 'torch', 'can', 'canopen', 'matplotlib', 'mcap', 'rt', 'drivers',\n"
            "         'tools', 'retinject.rt', 'retinject.drivers', 'retinject.tools'}\n"
            "names = {m.split('.')[0] for m in sys.modules} | {'.'.join(m.split('.')[:2]) for m in sys.modules}\n"
            "print(sorted(names & heavy))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def test_missing_command_module_is_reported(monkeypatch, capsys):
    monkeypatch.setitem(cli.COMMANDS, "nothing", "retinject.commands.nothing_here")
    assert cli.main(["nothing"]) == 2
    assert "not available in this build" in capsys.readouterr().err
