"""retinject.tools.calibrate.ilm_edge: the ILM edge lag that geometry.ilm_edge_offset_rows is set from."""
import json

import pytest

from retinject.tools.calibrate import ilm_edge


def test_edge_lag_measured_on_simulated_frames():
    r = ilm_edge.measure(frames=3)
    assert r["points"] > 3000  # every label column of 5 slices x 250 columns, nearly all refined
    assert 0.5 < r["median_rows"] < 3.0 and r["p05_rows"] < r["median_rows"] < r["p95_rows"]
    # the configured offset is this measurement on 400 frames; 3 frames scatter around it
    assert abs(r["median_rows"] - r["configured_rows"]) < 1.0


def test_cli_prints_and_refuses_bad_input(capsys):
    assert ilm_edge.main(["--frames", "2", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert "ILM edge lag" in out[0] and json.loads(out[-1])["frames"] == 2
    assert ilm_edge.main(["--frames", "0"]) == 2
    err = capsys.readouterr().err
    assert "need at least one frame" in err and "Traceback" not in err
    with pytest.raises(SystemExit):
        ilm_edge.main(["--frames", "many"])
