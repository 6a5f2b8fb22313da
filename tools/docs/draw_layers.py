"""Draw the layer / package import graph from the code's imports (docs/ARCHITECTURE.md's picture).

    python -m retinject.tools.docs.draw_layers [--out docs/layers.svg] [--root .]

Every module of ``retinject/``, ``rt/``, ``drivers/`` and ``tools/`` is parsed with ``ast`` (function-level
imports included; nothing is imported), its imports are summed per package (``retinject.rt.daemon``, ``retinject.drivers.can``,
``retinject.commands`` ...), and the packages are drawn in their layer's band, bottom to top: vocabulary,
drivers and configuration, rt, the top (CLI, commands, experiments, tools). An arrow points from importer to
imported, its width grows with the number of module-to-module imports; a red arrow breaks the layer rule
(upward, drivers -> configuration, rt -> drivers outside ``retinject.rt.daemon``), a dashed one is ``retinject.rt.daemon`` -> drivers,
which only the daemon's process entry points may do (``tests/test_layers.py`` checks that per module). matplotlib only; the SVG is deterministic.
"""
from __future__ import annotations

import argparse
import ast
import sys
from collections import Counter
from pathlib import Path

PACKAGES = ("retinject", "rt", "drivers", "tools")
MAPPED = ("rt", "drivers", "tools")
#: band (0 = bottom) and title of each layer
LAYERS = {"vocab": (0, "vocabulary"), "config": (1, "configuration"), "drivers": (1, "drivers"),
          "rt": (2, "rt (what the daemon runs)"), "top": (3, "CLI, commands, experiments, tools")}
COLORS = {"vocab": "#d9ead3", "config": "#fff2cc", "drivers": "#fce5cd", "rt": "#cfe2f3", "top": "#ead1dc"}


def short(name: str) -> str:
    """``retinject.rt.x`` -> ``rt.x`` (and drivers, tools): the folder names."""
    parts = name.split(".")
    return ".".join(parts[1:]) if len(parts) > 1 and parts[0] == "retinject" and parts[1] in MAPPED else name


def modules(root: Path) -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            if "__pycache__" in p.parts:
                continue
            parts = list(p.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """Project modules ``name`` imports anywhere in its file (short names)."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(short(a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = short(node.module)
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.add(sub if sub in known else mod)
    return {m for m in out if m.split(".")[0] in PACKAGES}


def node_of(mod: str) -> str:
    """The package a module is drawn in: two name parts (``retinject.rt.daemon``, ``retinject.vocab``)."""
    parts = mod.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 else parts[0]


def layer(node: str) -> str:
    node = short(node)
    if node in ("retinject", "retinject.vocab"):
        return "vocab"
    if node == "retinject.config":
        return "config"
    top = node.split(".")[0]
    return top if top in ("rt", "drivers") else "top"


def graph(root: Path) -> tuple[set[str], Counter]:
    """Packages and (importer package, imported package) -> number of module imports."""
    mods = modules(root)
    known = set(mods)
    nodes = {node_of(m) for m in mods} - {"retinject", "rt", "drivers", "tools"}
    edges: Counter = Counter()
    for m, p in mods.items():
        a = node_of(m)
        for imp in imports(m, p, known):
            b = node_of(imp)
            if a != b and a in nodes and b in nodes:
                edges[(a, b)] += 1
    return nodes, edges


def kind(a: str, b: str) -> str:
    """ok | breaks (against the layers) | entry (retinject.rt.daemon -> drivers: allowed from the process entry points)."""
    a, b = short(a), short(b)
    la, lb = layer(a), layer(b)
    if (la, lb) == ("rt", "drivers"):
        return "entry" if a == short("retinject.rt.daemon") else "breaks"  # short(): the same after the mapping
    if LAYERS[lb][0] > LAYERS[la][0] or (la, lb) in (("drivers", "config"), ("config", "drivers")):
        return "breaks"
    return "ok"


def place(nodes: set[str], edges: Counter) -> dict[str, tuple[float, float]]:
    """Band per layer; within a band, an order that shortens the arrows (two barycentre sweeps)."""
    bands: dict[int, list[str]] = {}
    for n in sorted(nodes):
        bands.setdefault(LAYERS[layer(n)][0], []).append(n)
    for b in bands:  # config beside drivers, vocabulary alone: a stable start, then sweeps
        bands[b].sort(key=lambda n: (layer(n) != "config", n))
    x = {n: i / max(1, len(ns) - 1) if len(ns) > 1 else 0.5 for ns in bands.values() for i, n in enumerate(ns)}
    for _ in range(2):
        for b in sorted(bands):
            def bary(n):
                nb = [x[m] for (u, v), _ in edges.items() for m in ((v,) if u == n else (u,) if v == n else ())]
                return sum(nb) / len(nb) if nb else x[n]
            bands[b].sort(key=lambda n: (round(bary(n), 6), n))
            for i, n in enumerate(bands[b]):
                x[n] = i / max(1, len(bands[b]) - 1) if len(bands[b]) > 1 else 0.5
    return {n: (0.06 + 0.88 * x[n], float(LAYERS[layer(n)][0])) for n in nodes}


def draw(root: Path, out: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    matplotlib.rcParams["svg.hashsalt"] = "retinject-layers"  # stable ids: the same code draws the same file
    matplotlib.rcParams["svg.fonttype"] = "none"  # text stays text (small, searchable)
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

    nodes, edges = graph(root)
    pos = place(nodes, edges)
    fig, ax = plt.subplots(figsize=(15, 9))
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.8, 3.5)
    ax.axis("off")
    for name, (band, title) in LAYERS.items():
        if name == "config":
            continue
        t = title if name != "drivers" else "drivers  |  configuration"
        ax.add_patch(FancyBboxPatch((-0.01, band - 0.42), 1.02, 0.84, boxstyle="round,pad=0,rounding_size=0.02",
                                    fc="#f7f7f7", ec="#cccccc", lw=0.8, zorder=0))
        ax.text(-0.005, band + 0.36, t, fontsize=10, color="#555555", va="top", ha="left", zorder=1)
    counts = {"ok": 0, "breaks": 0, "entry": 0}
    for (a, b), n in sorted(edges.items()):
        k = kind(a, b)
        counts[k] += 1
        (x0, y0), (x1, y1) = pos[a], pos[b]
        style = {"ok": dict(color="#777777", ls="-"), "breaks": dict(color="#cc0000", ls="-"),
                 "entry": dict(color="#1f5fa8", ls="--")}[k]
        rad = 0.0 if y0 != y1 else 0.35
        ax.add_patch(FancyArrowPatch((x0, y0), (x1, y1), arrowstyle="-|>", mutation_scale=9,
                                     connectionstyle=f"arc3,rad={rad}", lw=0.5 + 0.35 * min(n, 8) ** 0.5 * 1.5,
                                     alpha=0.55 if k == "ok" else 0.9, shrinkA=14, shrinkB=14, zorder=2, **style))
    for n, (x, y) in sorted(pos.items()):
        ax.text(x, y, n, ha="center", va="center", fontsize=8.5, zorder=3,
                bbox=dict(boxstyle="round,pad=0.35", fc=COLORS[layer(n)], ec="#444444", lw=0.8))
    ax.text(0.5, -0.5, f"{len(nodes)} packages, {len(edges)} package-to-package imports (arrow: importer -> imported; "
            f"width ~ number of module imports).\nRed: against the layers ({counts['breaks']}); dashed blue: retinject.rt.daemon -> "
            f"drivers ({counts['entry']}), allowed only from its process entry points (tests/test_layers.py checks "
            "each module).\nDrawn from the code's imports by: python -m retinject.tools.docs.draw_layers",
            ha="center", va="top", fontsize=8.5, color="#333333", linespacing=1.5)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format=out.suffix.lstrip(".") or "svg", bbox_inches="tight", metadata={"Date": None})
    plt.close(fig)
    return {"out": str(out), "packages": len(nodes), "edges": len(edges), **counts}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m retinject.tools.docs.draw_layers", description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(Path(__file__).resolve().parents[2]), help="repository root")
    ap.add_argument("--out", default=None, help="SVG (or PNG) to write (default: ROOT/docs/layers.svg)")
    a = ap.parse_args(argv)
    root = Path(a.root)
    if not all((root / p).is_dir() for p in PACKAGES):
        print(f"draw_layers: {root} is not a retinject source tree (needs {', '.join(PACKAGES)})", file=sys.stderr)
        return 2
    res = draw(root, Path(a.out) if a.out else root / "docs" / "layers.svg")
    print(f"{res['out']}: {res['packages']} packages, {res['edges']} imports between them "
          f"({res['breaks']} against the layers, {res['entry']} retinject.rt.daemon -> drivers)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
