"""04 - a custom OCT source: B5-scans from a numpy file, registered by name and run through perception.

A source keeps the ``OctSource`` contract (``drivers/oct/sources.py``): ``from_config`` (parameters, no I/O),
``_open`` (sets ``geom`` and ``frame_period_ns``) and ``_read_internal(img, timeout_s)`` (fills ``img`` with one
whole volume and returns its ``FrameStamp``; None on timeout; ``EndOfStream`` at the end). For the daemon,
install it as an entry point - ``[project.entry-points."retinject.oct_sources"] npy = "mypkg:NpySource"`` in
your package's pyproject.toml - and set ``daemon.oct_source = "npy"``, ``daemon.oct_source_options =
"path=volumes.npy"``. A script can ``register_source`` it for its own process, as here.

    python examples/04_custom_oct_source.py [--frames N]
"""
import argparse
import json
import math

import numpy as np

from retinject.drivers.oct.sources import (EndOfStream, FrameStamp, OctSource, OctSourceError, open_source, register_source,
                                 source_options)
from retinject.vocab.scan import ScanGeometry


class NpySource(OctSource):
    """Volumes of an (N, slices, rows, A-scans) uint8 .npy file, one per ``period_ms`` of the injected clock."""

    finite = True  # a file: the daemon starts reading once perception and control are ready

    @classmethod
    def from_config(cls, cfg, *, clock=None):
        src, opts = cls(clock), source_options(cfg)
        src.path, src.period_ms, src.spacing = opts.get("path", ""), float(opts.get("period_ms", 115)), cfg.scan_geometry().spacing
        return src

    def _open(self):
        try:
            self.vols = np.load(self.path, mmap_mode="r")
        except (OSError, ValueError) as e:
            raise OctSourceError(f"npy source: cannot read {self.path!r}: {e}") from None
        if self.vols.ndim != 4 or self.vols.dtype != np.uint8:
            raise OctSourceError(f"npy source: {self.path} holds {self.vols.dtype} {self.vols.shape}, not (N, 5, rows, A-scans) uint8")
        self.geom = ScanGeometry(*self.vols.shape[1:], self.spacing)
        self.frame_period_ns, self.k, self.t_next = int(self.period_ms * 1e6), 0, None

    def _read_internal(self, img, timeout_s):
        if self.k >= len(self.vols):
            raise EndOfStream(f"{self.path}: all {self.k} volumes served")
        now = self.clock.now_ns()
        if self.t_next is None:
            self.t_next = now + self.frame_period_ns  # the first volume is complete one period from now
        if timeout_s is not None and self.t_next - now > timeout_s * 1e9:
            self.clock.sleep_until(now + int(timeout_s * 1e9))
            return None
        self.clock.sleep_until(self.t_next)
        img[...] = self.vols[self.k]
        self.k, self.t_next = self.k + 1, self.t_next + self.frame_period_ns
        return FrameStamp(self.t_next - self.frame_period_ns - self.frame_period_ns // 2, self.k - 1)  # mid-acquisition


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--out", default="volumes.npy", help="where the example writes its volumes (default: %(default)s)")
    args = ap.parse_args(argv)
    from retinject.drivers.sim.world import SimWorld
    from retinject.config import load_config
    from retinject.vocab.estimate import empty_estimate
    from retinject.rt.perception import Perception

    # the "file": a few simulated B5-scans with the needle going from above the ILM to relative depth 0.5
    world = SimWorld(load_config())
    T, tip0, a = world.frame_period_ns, world.tip0_xyz_m, world.tissue.angle_rad
    u = np.array([math.cos(a), 0.0, math.sin(a)])
    travel = world.tissue.travel_to_rel_depth(0.5)
    vols, truth = [], []
    for k in range(args.frames):
        f = world.acquire(k * T, lambda t: tip0 + u * travel * t / (args.frames * T), labels=False)
        vols.append(f.image.copy())  # acquire() reuses its buffer
        truth.append(f.truth.rel_depth)
    np.save(args.out, np.stack(vols))

    register_source("npy", NpySource)
    cfg = load_config(overrides=["daemon.oct_source=npy", f"daemon.oct_source_options=path={args.out},period_ms=115"])
    perc, est, out = Perception(cfg), empty_estimate(), []
    perc.warmup()
    with open_source(cfg.daemon.oct_source, cfg) as src:
        img = np.zeros(src.geom.shape, np.uint8)
        while True:
            try:
                st = src.read_into(img, timeout_s=0.5)
            except EndOfStream:
                break
            if st is not None:
                perc.process(img, st.t_acq_ns, st.frame_seq, est, src.clock)
                out.append({"frame_seq": st.frame_seq, "rel_depth": float(est["rel_depth"]), "truth": truth[st.frame_seq]})
                print(f"frame {st.frame_seq}: relative depth {out[-1]['rel_depth']:+.3f} (truth {out[-1]['truth']:+.3f})")
    print(json.dumps({"frames": len(out), "dropped": src.stats.dropped, "estimates": out}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
