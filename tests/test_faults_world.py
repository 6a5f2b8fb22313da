"""The world-side fault kinds of ``rt/daemon/faults.py`` do what their names say, checked through the real
perception chain (segmenter + geometry) on simulated frames, without the daemon (fast).

A simulated insertion is advanced until the tip is in the retina; then each corruption is applied to that
frame and perception must see what the fault claims: no needle, no layers, a bad frame, a retina that
jumped."""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from retinject.vocab.estimate import F_BAD_INPUT, F_LAYERS_FOUND, F_NEEDLE_FOUND, empty_estimate

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "onnx" / "segmenter.onnx"
_T = itertools.count(20)  # frame slots of the shared world (time never goes back)


@pytest.fixture(scope="module")
def setup():
    from retinject.drivers.sim.world import SimWorld
    from retinject.config import load_config

    cfg = load_config()
    w = SimWorld(cfg)
    u = np.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4)])
    tip0 = w.tip0_xyz_m
    # drive the needle 0.15 mm (axial) past the resting ILM under the tip: inside the retina
    ilm0, rpe0 = w.tissue.layer_z(tip0[0], tip0[1])
    travel = (ilm0 - tip0[2] + 0.12 * (rpe0 - ilm0) + 60e-6) / u[2]
    period = w.frame_period_ns
    frames = []
    for k in range(12):
        s = travel * min(1.0, (k + 1) / 10)
        f = w.acquire(k * period, lambda t, s=s: tip0 + s * u, labels=False)
        frames.append(f.image.copy())
    return cfg, w, tip0 + travel * u, period


def _perceive(cfg, img):
    from retinject.vocab.clock import MonotonicClock
    from retinject.rt.perception import Perception

    p = _perceive.p = getattr(_perceive, "p", None) or Perception(cfg)
    p.reset()
    est = empty_estimate()
    p.process(img, 1, 1, est, MonotonicClock())
    return int(est["flags"]), est


def _faults(w, kind, **kw):
    from retinject.rt.daemon.faults import WorldFaults

    wf = WorldFaults([{"kind": kind, **kw}], None, w.tissue, world=w)
    wf._apply({"kind": kind, **kw}, 0)
    return wf


needs_model = pytest.mark.skipif(not MODEL.exists(), reason="shipped segmenter model missing")


@needs_model
def test_clean_frame_has_needle_and_layers(setup):
    cfg, w, tip, period = setup
    f = w.acquire(next(_T) * period, lambda t: tip, labels=False)
    flags, est = _perceive(cfg, f.image)
    assert flags & F_NEEDLE_FOUND and flags & F_LAYERS_FOUND, hex(flags)


@needs_model
@pytest.mark.parametrize("kind,hidden", [("oct_no_needle", F_NEEDLE_FOUND), ("oct_no_layers", F_LAYERS_FOUND)],
                         ids=["no_needle_hides_the_needle", "no_layers_hides_ilm_and_rpe"])
def test_rerender_hides_what_it_should(setup, kind, hidden):
    cfg, w, tip, period = setup
    f = w.acquire(next(_T) * period, lambda t: tip, labels=False)
    img = _faults(w, kind, frames=1).corrupt_frame(f.image, 0)
    flags, _ = _perceive(cfg, img)
    assert not flags & hidden, hex(flags)


@needs_model
@pytest.mark.parametrize("kind", ["oct_zeros", "oct_saturated"])
def test_blank_and_saturated_frames_are_bad_input(setup, kind):
    cfg, w, tip, period = setup
    f = w.acquire(next(_T) * period, lambda t: tip, labels=False)
    img = _faults(w, kind, frames=1).corrupt_frame(f.image, 0)
    flags, _ = _perceive(cfg, img)
    assert flags & F_BAD_INPUT, hex(flags)


def test_corruption_lasts_the_given_number_of_frames_and_late_frames_are_held():
    from retinject.drivers.sim.world import SimWorld
    from retinject.config import load_config

    w = SimWorld(load_config())
    wf = _faults(w, "oct_zeros", frames=2)
    img = np.full((2, 4, 4), 9, np.uint8)
    assert wf.corrupt_frame(img.copy(), 0).max() == 0
    assert wf.corrupt_frame(img.copy(), 0).max() == 0
    assert wf.corrupt_frame(img.copy(), 0).max() == 9
    late = _faults(w, "oct_late", delay_ms=250.0, frames=2)
    assert [late.hold_ns(), late.hold_ns(), late.hold_ns()] == [250_000_000, 250_000_000, 0]


def test_eye_jump_moves_the_whole_retina_in_the_truth():
    from retinject.drivers.sim.world import SimWorld
    from retinject.config import load_config

    w = SimWorld(load_config())
    tip0 = w.tip0_xyz_m
    a = w.acquire(0, lambda t: tip0, labels=False).truth
    _faults(w, "eye_jump", amplitude_um=300.0)
    b = w.acquire(w.frame_period_ns, lambda t: tip0, labels=False).truth
    assert b.ilm_z_m - a.ilm_z_m == pytest.approx(300e-6, abs=2e-6)
    assert b.rpe_z_m - a.rpe_z_m == pytest.approx(300e-6, abs=2e-6)
