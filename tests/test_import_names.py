"""Every ``from retinject.X import name`` in the project names something that module defines, module-level and
function-level imports alike, read with ``ast`` (nothing is imported).

A function-level import runs only when its function does: when a name moves to another module, such an import
breaks silently until that path runs (``retinject leica-sim --follow`` imported ``send_command`` from
``rt/daemon/operator.py`` after it had moved to ``rt/daemon/opclient.py``: its watcher thread died on the
ImportError and the scanner never followed the daemon, a whole insertion ran to a drive's position limit)."""
from __future__ import annotations

import ast
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("retinject", "rt", "drivers", "tools", "tests", "benchmarks", "examples")
MAPPED = {"rt": "rt", "drivers": "drivers", "tools": "tools"}  # retinject.rt -> rt/ (the source-checkout hook)


def module_path(mod: str) -> Path | None:
    """The source file of project module ``mod`` (``retinject.rt.x`` -> ``rt/x.py``), or None."""
    parts = mod.split(".")
    if parts[0] != "retinject":
        return None
    if len(parts) > 1 and parts[1] in MAPPED:
        base = ROOT / MAPPED[parts[1]]
        rest = parts[2:]
    else:
        base = ROOT / "retinject"
        rest = parts[1:]
    p = base.joinpath(*rest)
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    if (p / "__init__.py").is_file():
        return p / "__init__.py"
    return None


def _bound_names(body, out: set) -> None:
    """Names bound at a module's top level (inside if/try/with blocks too)."""
    for n in body:
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(n.name)
        elif isinstance(n, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            targets = n.targets if isinstance(n, ast.Assign) else [n.target]
            for t in targets:
                for x in ast.walk(t):
                    if isinstance(x, ast.Name):
                        out.add(x.id)
        elif isinstance(n, (ast.Import, ast.ImportFrom)):
            for a in n.names:
                out.add(a.asname or a.name.split(".")[0])
        elif isinstance(n, (ast.If, ast.Try, ast.With, ast.For, ast.While)):
            for field in ("body", "orelse", "finalbody"):
                _bound_names(getattr(n, field, []) or [], out)
            for h in getattr(n, "handlers", []) or []:
                _bound_names(h.body, out)


@lru_cache(maxsize=None)
def defined(path: Path) -> tuple[frozenset, bool]:
    """(names bound at top level, whether the module can produce any name: ``__getattr__`` or ``import *``)."""
    tree = ast.parse(path.read_text())
    names: set = set()
    _bound_names(tree.body, names)
    star = any(isinstance(n, ast.ImportFrom) and any(a.name == "*" for a in n.names) for n in ast.walk(tree))
    return frozenset(names), "__getattr__" in names or star


def test_every_imported_project_name_exists():
    bad = []
    for d in SOURCES:
        for f in sorted((ROOT / d).rglob("*.py")):
            if ".venv" in f.parts:
                continue
            for n in ast.walk(ast.parse(f.read_text())):
                if not (isinstance(n, ast.ImportFrom) and n.level == 0 and n.module
                        and n.module.split(".")[0] == "retinject"):
                    continue
                where = f"{f.relative_to(ROOT)}:{n.lineno}"
                p = module_path(n.module)
                if p is None:
                    bad.append(f"{where}: no module {n.module}")
                    continue
                names, anything = defined(p)
                if anything:
                    continue
                for a in n.names:
                    if a.name == "*" or a.name in names or module_path(f"{n.module}.{a.name}") is not None:
                        continue
                    bad.append(f"{where}: {n.module} has no {a.name!r}")
    assert not bad, "\n".join(bad)


def test_the_check_sees_a_moved_name(tmp_path):
    """The check itself: a name the module does not bind is not found; one it binds in a try block is."""
    p = tmp_path / "m.py"
    p.write_text("try:\n    import json as fast\nexcept ImportError:\n    fast = None\ndef f():\n    pass\n")
    names, anything = defined(p)
    assert {"fast", "f"} <= names and "send_command" not in names and not anything
    assert module_path("retinject.rt.daemon.opclient") == ROOT / "rt" / "daemon" / "opclient.py"
    assert "send_command" not in defined(module_path("retinject.rt.daemon.operator"))[0]
