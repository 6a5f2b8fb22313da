"""The ``OctSource`` contract (``retinject.drivers.oct.sources``): the registry (built-ins, entry points, bad names and
broken plugins), ``read_into`` on the simulator and a recording with an injected clock, drops, bad input."""
import importlib.metadata as md
import math
import sys

import numpy as np
import pytest

from retinject.drivers.oct import sources as S
from retinject.drivers.oct.recording import RecordingWriter
from retinject.drivers.sim.world import SimWorld
from retinject.config import load_config
from retinject.vocab.clock import SimClock
from retinject.vocab.scan import ScanError, ScanGeometry

SMALL = ["scan.n_ascans=250", "scan.lateral_um=16", "scan.n_rows=512"]
U45 = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4)])

PLUGIN = '''
import numpy as np
from retinject.drivers.oct.sources import FrameStamp, OctSource
from retinject.vocab.scan import ScanGeometry

class Toy(OctSource):
    """Grey volumes, one every 50 ms of the injected clock; every third one dropped."""
    @classmethod
    def from_config(cls, cfg, *, clock=None):
        return cls(clock)
    def _open(self):
        self.geom = ScanGeometry(5, 32, 16)
        self.frame_period_ns = 50_000_000
        self.n = 0
    def _read_internal(self, img, timeout_s):
        self.clock.sleep_until(self.clock.now_ns() + self.frame_period_ns)
        self.n += 1
        if self.n % 3 == 0:
            self._drop(f"volume {self.n}: B-scan 2 missing")
            return None
        img[...] = self.n
        return FrameStamp(self.clock.now_ns() - self.frame_period_ns // 2, self.n)

class NotASource:
    pass
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """A plugin module on sys.path and entry points for it (importlib.metadata monkeypatched)."""
    (tmp_path / "rj_toy_plugin.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    eps = md.EntryPoints([
        md.EntryPoint("toy", "rj_toy_plugin:Toy", S.ENTRY_POINT_GROUP),
        md.EntryPoint("notasource", "rj_toy_plugin:NotASource", S.ENTRY_POINT_GROUP),
        md.EntryPoint("broken", "rj_no_such_module:Thing", S.ENTRY_POINT_GROUP),
        md.EntryPoint("other", "rj_toy_plugin:Toy", "some.other.group"),
    ])
    real = md.entry_points

    def fake(**kw):
        if kw.get("group") == S.ENTRY_POINT_GROUP:
            return eps.select(group=S.ENTRY_POINT_GROUP)
        return real(**kw)

    monkeypatch.setattr(md, "entry_points", fake)
    yield
    sys.modules.pop("rj_toy_plugin", None)


def test_builtins_resolve_without_entry_points(monkeypatch):
    monkeypatch.setattr(md, "entry_points", lambda **kw: md.EntryPoints([]))
    from retinject.drivers.oct.replay_source import ReplaySource
    from retinject.drivers.oct.sim_source import SimOctSource

    assert S.source_class("sim") is SimOctSource and S.source_class("replay") is ReplaySource
    assert S.available_sources() == ["leica", "replay", "sim"]
    from retinject.drivers.oct.leica import LeicaSource

    assert S.source_class("leica") is LeicaSource
    assert S.SimOctSource is SimOctSource  # the old import path still works


def test_plugin_through_an_entry_point(plugin):
    assert {"toy", "sim", "replay"} <= set(S.available_sources()) and "other" not in S.available_sources()
    clock = SimClock(0)
    src = S.open_source("toy", load_config(), clock=clock)
    assert type(src).__name__ == "Toy" and src.frame_period_ns == 50_000_000 and src.simulator is None
    img = np.zeros(src.geom.shape, np.uint8)
    got = [src.read_into(img, 0.1) for _ in range(6)]
    assert [g.frame_seq if g else None for g in got] == [1, 2, None, 4, 5, None]
    assert got[0].t_acq_ns == 25_000_000 and int(img[0, 0, 0]) == 5
    assert src.stats.frames == 4 and src.stats.dropped == 2 and "B-scan 2 missing" in src.stats.last_drop_reason
    assert src.stats.last_drop_t_ns == 300_000_000
    src.close()
    with pytest.raises(S.EndOfStream):
        src.read_into(img, 0.0)


@pytest.mark.parametrize("name, msg", [
    ("nope", "unknown OCT source 'nope': installed sources are"),
    ("broken", "could not be loaded: ModuleNotFoundError"),
    ("notasource", "is not an OctSource subclass"),
])
def test_bad_source_names_give_one_clear_line(plugin, name, msg):
    with pytest.raises(S.OctSourceError, match=msg) as e:
        S.source_class(name)
    assert "\n" not in str(e.value) and isinstance(e.value, S.UserError)


def test_register_source_in_process(plugin):
    from rj_toy_plugin import Toy

    S.register_source("toy2", Toy)
    S.register_source("toy3", "rj_toy_plugin:Toy")
    try:
        assert S.source_class("toy2") is Toy and S.source_class("toy3") is Toy
        with pytest.raises(S.OctSourceError, match="neither"):
            S.register_source("bad", object)
    finally:
        S._REGISTERED.pop("toy2", None)
        S._REGISTERED.pop("toy3", None)


def test_source_options_and_config_names():
    cfg = load_config(overrides=["daemon.oct_source_options=path=/data/v.npy, rate_hz = 9"])
    assert S.source_options(cfg) == {"path": "/data/v.npy", "rate_hz": "9"}
    with pytest.raises(S.OctSourceError, match="key=value"):
        S.source_options(load_config(overrides=["daemon.oct_source_options=novalue"]))
    assert load_config(overrides=["daemon.oct_source=my-scanner.v2"]).daemon.oct_source == "my-scanner.v2"
    from retinject.config import ConfigError

    with pytest.raises(ConfigError, match="not a source name"):
        load_config(overrides=["daemon.oct_source=../evil"])


def test_open_checks_what_a_source_promises():
    class NoPeriod(S.OctSource):
        @classmethod
        def from_config(cls, cfg, *, clock=None):
            return cls(clock)

        def _open(self):
            self.geom = ScanGeometry(5, 16, 16)

        def _read_internal(self, img, timeout_s):
            return None

    with pytest.raises(S.OctSourceError, match="frame_period_ns must be a positive int"):
        NoPeriod.from_config(None).open()


def test_sim_source_in_real_time_with_an_injected_clock():
    cfg = load_config(overrides=SMALL)
    clock = SimClock(1_000_000_000)
    src = S.open_source("sim", cfg, clock=clock)
    T = src.frame_period_ns
    assert T == int(round(cfg.sim.frame_period * 1e9)) and src.simulator is src
    img = np.zeros(src.geom.shape, np.uint8)
    assert src.read_into(img, 0.001) is None and clock.now_ns() == 1_001_000_000  # waited 1 ms of its timeout
    with pytest.raises(ScanError, match="read_into"):
        src.read_into(np.zeros((5, 8, 8), np.uint8), 0.0)
    with pytest.raises(ScanError, match="read_into"):
        src.read_into(np.zeros(src.geom.shape, np.float32), 0.0)
    st = src.read_into(img, None)  # blocks to the end of the first acquisition window
    assert st == (1_000_000_000 + T // 2, 0) and clock.now_ns() == 1_000_000_000 + T and img.any()
    # the needle goes where the stage puts it: tip = tip0 + axis positions
    pos = np.array([0.2e-3, 0.0, 0.2e-3])
    src.record_tip(clock.now_ns(), pos)
    st = src.read_into(img, None)
    assert st.frame_seq == 1 and np.allclose(src.last_truth().tip_xyz_m, src.world.tip0_xyz_m + pos)
    tip, ilm_z, rpe_z = src.truth_at(clock.now_ns())
    assert np.allclose(tip, src.world.tip0_xyz_m + pos) and ilm_z < rpe_z
    # a host pause of 1 s: one frame, then back in step with the clock (no burst of old windows)
    clock.advance(1_000_000_000)
    assert src.read_into(img, 0.0) is not None and src.read_into(img, 0.0) is None
    # a new eye restarts the acquisition at the swap; frame_seq keeps counting
    t_swap = clock.now_ns()
    src.new_eye(7, t_swap)
    assert src.eye_seed == 7 and src.eye_t_ns == t_swap
    st = src.read_into(img, None)
    assert st.frame_seq == 3 and st.t_acq_ns == t_swap + T // 2


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    cfg = load_config(overrides=SMALL)
    w = SimWorld(cfg, seed=3)
    tip0 = w.tip0_xyz_m
    path = tmp_path_factory.mktemp("rec") / "r.mcap"
    imgs = []
    with RecordingWriter(path, w.geom) as wr:
        for k, t0 in enumerate((0, 200_000_000, 400_000_000, 700_000_000)):  # 200, 200, 300 ms apart
            f = w.acquire(t0, lambda t: tip0 + U45 * 0.3e-3 * t * 1e-9, labels=False)
            imgs.append(f.image.copy())
            wr.write(f.image, f.t_acq_ns, 10 + k)
    return path, imgs


def test_replay_source_paces_a_recording_and_ends(recording):
    path, imgs = recording
    clock = SimClock(5_000_000_000)
    cfg = load_config(overrides=SMALL + ["daemon.oct_source=replay", f"daemon.replay_file={path}",
                                         "daemon.sim_drives=false"])
    src = S.open_source("replay", cfg, clock=clock)
    assert src.finite and src.simulator is None and src.frame_period_ns == 200_000_000  # from the recording
    img = np.zeros(src.geom.shape, np.uint8)
    got = []
    while True:
        try:
            st = src.read_into(img, 0.05)
        except S.EndOfStream as e:
            assert "end of the recording" in str(e)
            break
        if st is not None:
            got.append((clock.now_ns(), st))
            assert np.array_equal(img, imgs[len(got) - 1])
    t = [g[0] - 5_000_000_000 for g in got]
    assert t == [200_000_000, 400_000_000, 600_000_000, 900_000_000]  # the recorded spacing, from the first read
    assert [g[1].frame_seq for g in got] == [10, 11, 12, 13]
    assert all(st.t_acq_ns == tn - 100_000_000 for tn, st in got)  # mid-acquisition: half a period before
    assert src.stats.frames == 4 and src.stats.dropped == 0


def test_replay_of_one_frame_uses_the_fallback_period(tmp_path):
    cfg = load_config(overrides=SMALL)
    w = SimWorld(cfg)
    p = tmp_path / "one.mcap"
    with RecordingWriter(p, w.geom) as wr:
        f = w.acquire(0, lambda t: w.tip0_xyz_m, labels=False)
        wr.write(f.image, f.t_acq_ns, 0)
    assert S.ReplaySource(p, fallback_period_ns=90_000_000).frame_period_ns == 90_000_000
