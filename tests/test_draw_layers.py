"""tools/docs/draw_layers.py: the layer picture of docs/ARCHITECTURE.md, drawn from the code's imports."""
from __future__ import annotations

from pathlib import Path

from retinject.tools.docs import draw_layers as dl

ROOT = Path(__file__).resolve().parents[1]


def test_graph_has_every_layer_and_points_down_mostly():
    nodes, edges = dl.graph(ROOT)
    assert {dl.layer(n) for n in nodes} == {"vocab", "config", "drivers", "rt", "top"}
    # (graph names are the folders' short names: retinject.rt.daemon, also once installed as retinject.rt.daemon)
    want = {dl.short(n) for n in ("retinject.vocab", "retinject.config", "retinject.rt.daemon", "retinject.drivers.can", "retinject.commands")}
    assert want <= nodes
    assert (dl.short("retinject.rt.daemon"), dl.short("retinject.drivers.can")) in edges and dl.kind("retinject.rt.daemon", "retinject.drivers.can") == "entry"
    assert dl.kind("retinject.drivers.can", "retinject.rt.kinematics") == "breaks" and dl.kind("retinject.rt.control", "retinject.vocab") == "ok"
    ok = sum(1 for e in edges if dl.kind(*e) == "ok")
    assert ok > len(edges) // 2


def test_draws_the_same_svg_twice(tmp_path):
    a, b = tmp_path / "a.svg", tmp_path / "b.svg"
    ra, rb = dl.draw(ROOT, a), dl.draw(ROOT, b)
    assert ra["packages"] == rb["packages"] > 15
    text = a.read_text()
    assert text.lstrip().startswith("<?xml") and "<svg" in text
    for name in ("retinject.vocab", "retinject.config", "retinject.commands"):  # text stays text
        assert f">{name}<" in text, name
    assert a.read_bytes() == b.read_bytes()  # deterministic: regenerating changes nothing when the code did not


def test_refuses_a_directory_that_is_not_the_tree(tmp_path, capsys):
    assert dl.main(["--root", str(tmp_path), "--out", str(tmp_path / "x.svg")]) == 2
    assert "not a retinject source tree" in capsys.readouterr().err
    assert not (tmp_path / "x.svg").exists()
