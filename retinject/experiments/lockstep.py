"""One insertion trial in lockstep on a simulated clock: the daemon's control, perception and simulation code,
deterministic for a seed, as fast as the CPU allows.

Per control period ``dt`` (``control.rate_hz``), in the daemon's order (``rt.closed_loop`` is the pattern):
pump service (every 20 ms) -> the evaluation eye advances to now with the needle where the drives put it ->
estimate source polled -> drive feedback -> ``Controller.step`` -> set-points to the robot -> the clock advances.

Pluggable parts (same interfaces as ``rt.closed_loop``):

* robot ``CanRobot``: the real ``drivers.can.cia402_master.Cia402Master`` over an in-process python-can bus
  (``drivers.can.localbus.LocalBus``, a channel of its own per trial) to ``drivers.can.drive_sim.SimDrive`` axes served by
  ``DriveSimRunner.poll_once`` on the same simulated clock (start-up included). ``LagAxes`` (first-order lag
  stage, ``rt.closed_loop``) is the cheap alternative (``robot="lag"``).
* estimates ``PerceptionEstimates``: the scanner acquires back-to-back B5-scans (``SimWorld.acquire`` with the
  recorded tip history, so needle motion during the 115 ms acquisition is in the image); when a window has
  passed, the frame goes through the real ``rt.perception.Perception`` (ONNX segmenter + Numba geometry) and
  the estimate is published ``processing_s`` after the frame was complete (fixed: deterministic; or the
  measured wall time of ``Perception.process`` with ``processing_s=None``). A frame that completes while the
  previous one is still being processed waits; a newer one replaces it (never queue up), as in the daemon.
  ``labels="truth"`` replaces the segmenter by the renderer's exact labels (geometry still real).
  ``TruthEstimates`` (``rt.closed_loop``) is the perception-free alternative (``estimates="truth"``).

The evaluation eye is a second ``Tissue`` with the world's parameters, advanced every control period, so the
scores use the exact state at 500 Hz while the world's own tissue is only sampled at the slices' times.

Outcome (``run_trial`` -> dict; lengths um, times s), the definitions used by ``retinject experiment targeting``:

* ``final_error_um``: |tip - L_target| (true, axial) at the end of the injection, ``L_target = ILM + p (RPE - ILM)``
  of the deformed tissue under the tip (the daemon's summary uses the same definition);
  ``final_error_signed_um`` (+ = too deep), ``final_error_pct`` = of the local retina thickness.
* ``success``: the injection ran to the end (pump DONE -> INJECTED), and during the whole injection the tip was
  inside the retina (0 < relative depth < 1) and within ``band_um`` (default 30 um, the anatomical target band
  the paper cites as 25-30 um) of ``L_target``, and the tip never reached the RPE at any time of the trial.
* ``rpe_breach``: the tip reached (or passed) the deformed RPE at any control period.
* ``insertion_time_s``: START (leaving IDLE) -> arrival (HOLD).
"""
from __future__ import annotations

import itertools
import math
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from retinject.vocab.clock import SimClock
from retinject.vocab.estimate import F_BAD_INPUT, F_LAYERS_FOUND, F_NEEDLE_FOUND, empty_estimate
from rt.kinematics import Kinematics
from retinject.vocab.states import Reason, State

BAND_UM = 30.0  # the anatomical target band around L_target (paper: 25-30 um)
_IDLE = int(State.IDLE)
_TERMINAL = (int(State.INJECTED), int(State.DONE), int(State.FAULT), int(State.ESTOP), int(State.STOPPED))
_CH = itertools.count()


class TrialError(Exception):
    """A trial could not be set up (bad specification, drives did not start)."""


# ---------------------------------------------------------------------------------------------- robots
class CanRobot:
    """The CiA 402 master and simulated drives on a private in-process channel (``drivers.can.localbus``, python-can
    ``BusABC`` like ``virtual`` without its deep copies), in lockstep.

    ``reset(tip0)`` records the needle start (the stage is at 0 after start-up); ``command`` sets the axis
    velocity set-points through ``rt.kinematics``; ``step(dt)`` = one ``master.cycle`` (reads the TPDOs of the
    previous SYNC, sends RPDOs + SYNC), the drives handle them and step their dynamics to now, then the clock
    advances. ``tip_xyz`` is the true tip (drive positions), feedback is what the master read from the bus."""

    def __init__(self, cfg) -> None:
        from drivers.can.cia402_master import Cia402Master
        from drivers.can.localbus import LocalBus
        from drivers.can.drive_sim import DriveSimRunner, SimDrive

        self.kin = Kinematics.from_config(cfg)
        n = len(cfg.can.nodes)
        if self.kin.n_axes != n or n != 3:
            raise TrialError(f"CanRobot simulates a Cartesian 3-axis stage: robot.kinematics has {self.kin.n_axes} "
                             f"rows and can.nodes {n} entries (need 3 and 3)")
        self.clock = SimClock(0)
        ch = f"retinject-lockstep-{os.getpid()}-{next(_CH)}"
        self._bus_m = LocalBus(ch)
        self._bus_d = LocalBus(ch)
        cpm = float(cfg.robot.counts_per_mm)
        self.drives = [SimDrive(int(nid), counts_per_mm=cpm, start_s=0.0) for nid in cfg.can.nodes]
        self.runner = DriveSimRunner(self._bus_d, self.drives, clock=lambda: self.clock.now_ns() * 1e-9)
        self.master = Cia402Master(cfg, bus=self._bus_m, clock=self.clock)
        self._sp = np.zeros(n)
        self._pos = np.zeros(n)
        self.tip0 = np.zeros(3)
        self.quick_stopped = False

        def pump() -> None:
            self.clock.advance(1_000_000)
            self.runner.poll_once(self.clock.now_ns() * 1e-9)

        try:
            self.master.configure(pump=pump)
            self.master.activate()
        except Exception as e:  # Cia402StartupError / RuntimeError, with the node and object named
            self.close()
            raise TrialError(f"simulated drives did not start: {e}") from None
        self.startup_sim_s = self.clock.now_ns() * 1e-9

    def reset(self, tip0_xyz_m) -> None:
        self.tip0 = np.asarray(tip0_xyz_m, np.float64).copy()
        self._base = np.array([d.position_m for d in self.drives])
        self._sp[:] = 0.0
        self.quick_stopped = False

    def command(self, v_insert: float, v_z: float, quick_stop: bool) -> None:
        if quick_stop and not self.quick_stopped:
            self.quick_stopped = True
            self.master.quick_stop()
        self.kin.axis_velocity(v_insert, v_z, self._sp)

    def step(self, dt_s: float) -> None:
        now = self.clock.now_ns()
        self.master.cycle(self._sp, now)
        self.runner.poll_once(now * 1e-9)
        self.clock.advance(int(round(dt_s * 1e9)))

    def axis_pos(self) -> np.ndarray:
        for i, d in enumerate(self.drives):
            self._pos[i] = d.position_m - self._base[i]
        return self._pos

    def tip_xyz(self) -> np.ndarray:
        return self.tip0 + self.axis_pos()

    def fill_feedback(self, fb, t_ns: int) -> None:
        f = self.master.fb
        s, z = self.kin.insertion_of_axes(f.pos_m - self._base)
        vs, vz = self.kin.insertion_of_axes(f.vel_m_s)
        fb["t_ns"] = t_ns
        fb["s_m"] = s
        fb["v_s_m_s"] = vs
        fb["z_m"] = z
        fb["v_z_m_s"] = vz
        fb["drives_ok"] = 1 if f.ok else 0
        fb["drive_reason"] = int(f.reason)

    def close(self) -> None:
        for b in (self._bus_m, self._bus_d):
            try:
                b.shutdown()
            except Exception:
                pass


class LagRobot:
    """``rt.closed_loop.LagAxes`` with the ``axis_pos`` accessor used for the tip history."""

    def __init__(self, cfg) -> None:
        from rt.closed_loop import LagAxes

        self._a = LagAxes(cfg)
        self.startup_sim_s = 0.0

    def reset(self, tip0):
        self._a.reset(tip0)

    def command(self, v, vz, qs):
        self._a.command(v, vz, qs)

    def step(self, dt):
        self._a.step(dt)

    def axis_pos(self):
        return self._a.pos

    def tip_xyz(self):
        return self._a.tip_xyz()

    def fill_feedback(self, fb, t_ns):
        self._a.fill_feedback(fb, t_ns)

    def close(self):
        pass


# ---------------------------------------------------------------------------------------------- estimates
class TruthLabels:
    """Segmenter stand-in: the renderer's exact labels of the frame being processed (full resolution)."""

    row_scale = 1.0
    col_scale = 1.0

    def __init__(self) -> None:
        self.labels = None

    def warmup(self) -> None:
        pass

    def segment(self, vol):
        return self.labels


def _gap_at(ok: np.ndarray, c0: int) -> tuple[int, int]:
    a = b = c0
    while a > 0 and not ok[a - 1]:
        a -= 1
    while b < ok.shape[0] - 1 and not ok[b + 1]:
        b += 1
    return a, b


def _inpaint_gap(cv2, labels_slice, cls, obs_rows, a, b, row_scale, out) -> None:
    """OpenCV Navier-Stokes inpainting of the layer mask over columns [a, b]; first occurrence -> out[a:b+1]."""
    nc = obs_rows.shape[0]
    lo_c, hi_c = max(a - 24, 0), min(b + 25, nc)
    near = obs_rows[lo_c:hi_c]
    near = near[np.isfinite(near)]
    if near.size == 0:
        return
    nr = labels_slice.shape[0]
    r0 = int(max(near.min() / row_scale - 40, 0))
    r1 = int(min(near.max() / row_scale + 41, nr))
    img = np.where(labels_slice[r0:r1, lo_c:hi_c] == cls, 255, 0).astype(np.uint8)
    mask = np.zeros_like(img)
    mask[:, a - lo_c:b - lo_c + 1] = 255
    res = cv2.inpaint(img, mask, 3, cv2.INPAINT_NS)
    for c in range(a, b + 1):
        hit = np.nonzero(res[:, c - lo_c] >= 128)[0]
        if hit.size:
            out[c] = (r0 + float(hit[0]) + 0.5) * row_scale - 0.5


def paper_fill(labels_slice: np.ndarray, cls: int, obs_rows: np.ndarray, row_scale: float, cols=None) -> tuple[np.ndarray, str]:
    """The paper's inpainting of one layer in one B-scan: OpenCV Navier-Stokes inpainting (``cv2.INPAINT_NS``,
    radius 3) of that layer's label mask over each gap of the observed rows (``obs_rows``, full-resolution
    rows per label column, NaN = not observed), then the layer's first occurrence in each inpainted column.
    ``cols``: only the gaps containing these label columns. Returns (rows, how): observed rows kept; where the
    diffusion leaves no layer pixel (or OpenCV is not installed: how = 'bridge') a straight line between the
    gap's rims."""
    ok = np.isfinite(obs_rows)
    out = obs_rows.astype(np.float64).copy()
    if ok.sum() < 2:
        return out, "none"
    try:
        import cv2
    except ImportError:
        cv2 = None
    nc = obs_rows.shape[0]
    todo = range(nc) if cols is None else [int(min(max(round(c), 0), nc - 1)) for c in cols]
    seen = set()
    for c0 in todo:
        if ok[c0] or c0 in seen:
            continue
        a, b = _gap_at(ok, c0)
        seen.update(range(a, b + 1))
        if cv2 is not None:
            _inpaint_gap(cv2, labels_slice, cls, obs_rows, a, b, row_scale, out)
    how = "opencv_ns" if cv2 is not None else "bridge"
    miss = ~np.isfinite(out)
    if miss.any():
        c = np.nonzero(ok)[0]
        out[miss] = np.interp(np.nonzero(miss)[0], c, obs_rows[ok])
    return out, how


def paper_layer_row(labels_slice: np.ndarray, cls: int, obs_rows: np.ndarray, cf: float, row_scale: float) -> tuple[float, str]:
    """``paper_fill`` evaluated at label column ``cf`` (only the gap there is inpainted): (row, how)."""
    nc = obs_rows.shape[0]
    c0 = int(min(max(round(cf), 0), nc - 1))
    if math.isfinite(obs_rows[c0]):
        return float(obs_rows[c0]), "observed"
    rows, how = paper_fill(labels_slice, cls, obs_rows, row_scale, cols=[c0])
    if np.isfinite(obs_rows).sum() < 2:
        return math.nan, how
    # sub-column position: interpolate between the two neighbouring filled columns
    c_lo = int(math.floor(min(max(cf, 0), nc - 1)))
    c_hi = min(c_lo + 1, nc - 1)
    f = min(max(cf, 0), nc - 1) - c_lo
    return float(rows[c_lo] * (1 - f) + rows[c_hi] * f), how


def paper_inpaint(perception, rec, geom, target_p: float) -> str:
    """Ablation: replace our robust spline fill of the ILM/RPE under the needle's shadow by the paper's
    OpenCV inpainting (``paper_layer_row``) at the tip A-scan; the record's layer, thickness, relative-depth
    and target fields are recomputed. Frames where a layer is observed at the tip A-scan are unchanged.
    Returns how the ILM was obtained ('' when nothing was done)."""
    g = perception.geometry
    labels = perception.last_labels
    s = int(rec["tip_slice"])
    if labels is None or s < 0 or not (int(rec["flags"]) & F_NEEDLE_FOUND):
        return ""
    seg = perception.segmenter
    rs, cs = float(seg.row_scale), float(seg.col_scale)
    cf = (float(rec["tip_ascan"]) + 0.5) / cs - 0.5
    nc = labels.shape[2]
    ax = geom.spacing.axial_m
    vals, hows = [], []
    for k, cls in ((1, 2), (2, 3)):
        r, how = paper_layer_row(labels[s], cls, g.rows[k, s, :nc], cf, rs)
        if not math.isfinite(r):
            return ""
        vals.append(r * ax)
        hows.append(how)
    ilm, rpe = vals
    th = rpe - ilm
    if not th > 0:
        return ""
    tip = float(rec["tip_z_m"])
    rec["ilm_z_m"] = ilm
    rec["rpe_z_m"] = rpe
    rec["ilm_row"] = ilm / ax
    rec["rpe_row"] = rpe / ax
    rec["thickness_m"] = th
    rec["rel_depth"] = (tip - ilm) / th
    rec["target_z_m"] = ilm + target_p * th
    rec["dist_m"] = ilm + target_p * th - tip
    return hows[0]


def frame_errors(frame, layers, rec, geom) -> dict | None:
    """Estimate minus the frame's exact truth (m): tip depth (against the tip while the tip slice was acquired),
    ILM and RPE at the estimated tip A-scan of the tip slice, thickness there, lateral tip error (A-scans).
    ``layers``: (ilm_rows, rpe_rows) exact rows per slice as rendered. None when the estimate is unusable."""
    f = int(rec["flags"])
    if not (f & F_NEEDLE_FOUND) or (f & F_BAD_INPUT):
        return None
    s = int(rec["tip_slice"])
    if not 0 <= s < geom.n_slices:
        return None
    ax = geom.spacing.axial_m
    a = float(rec["tip_ascan"])
    cols = np.arange(geom.n_ascans)
    tip_true = frame.tips_xyz_m[s]
    out = {
        "tip_m": float(rec["tip_z_m"]) - float(tip_true[2]),
        "tip_lateral_ascans": a - float(tip_true[0]) / geom.spacing.lateral_m,
        "ilm_m": math.nan, "rpe_m": math.nan, "thickness_m": math.nan,
        "ilm_inpainted": bool(f & 4), "rpe_inpainted": bool(f & 8),
    }
    if f & F_LAYERS_FOUND and math.isfinite(a):
        ilm_t = float(np.interp(a, cols, layers[0][s])) * ax
        rpe_t = float(np.interp(a, cols, layers[1][s])) * ax
        out["ilm_m"] = float(rec["ilm_z_m"]) - ilm_t
        out["rpe_m"] = float(rec["rpe_z_m"]) - rpe_t
        out["thickness_m"] = float(rec["thickness_m"]) - (rpe_t - ilm_t)
        out["true_thickness_m"] = rpe_t - ilm_t
    return out


def world_layers(world) -> tuple[np.ndarray, np.ndarray]:
    """Copies of the exact ILM/RPE rows (n_slices, n_ascans) of the frame just acquired (as rendered)."""
    return world._ilm.copy(), world._rpe.copy()


class PerceptionEstimates:
    """Renders every B5-scan and runs the real perception on it (see the module docstring)."""

    def __init__(self, world, perception, *, labels: str = "model", processing_s: float | None = 0.05,
                 inpaint: str = "ours", keep_errors: bool = True) -> None:
        from drivers.oct.sim_source import TipHistory

        if labels not in ("model", "truth"):
            raise TrialError(f"labels={labels!r}: use 'model' (the ONNX segmenter) or 'truth' (renderer labels)")
        if inpaint not in ("ours", "paper"):
            raise TrialError(f"inpaint={inpaint!r}: use 'ours' or 'paper'")
        if processing_s is not None and not (0.0 <= processing_s <= 2.0):
            raise TrialError(f"processing time {processing_s!r} s must be within 0..2 s (or None = measured)")
        self.world = world
        self.perception = perception
        self.labels = labels
        self.processing_s = processing_s
        self.inpaint = inpaint
        self.keep_errors = keep_errors
        self.T_ns = world.frame_period_ns
        self.geom = world.geom
        self._hist_cls = TipHistory
        self._rec = empty_estimate()
        # fault hooks (``retinject.experiments.chaos``): off in ordinary trials
        self.faulted = False  # use the fault-aware poll (set before the trial starts)
        self.world_faults = None  # rt.daemon.faults.WorldFaults
        self.perception_dead = False  # perc_hang / perc_crash: nothing is processed any more
        self.extra_ns = 0  # perc_slow: extra processing time per frame (ns)
        self.reset()

    def reset(self) -> None:
        self.world.reset()
        if hasattr(self.perception, "reset"):
            self.perception.reset()  # a new eye: forget perception's temporal reference
        self.hist = self._hist_cls(self.world.tip0_xyz_m, n=4096)
        self.next_start_ns = 0
        self.busy_until_ns = 0
        self.waiting = None  # (t_done_ns, frame info) of a frame waiting for a busy perception
        self.pending: list[tuple[int, np.ndarray]] = []
        self.ready: list = []  # fault-aware poll: (t_available_ns, t_done_ns, frame) not yet taken
        self.published = 0
        self.frames = 0
        self.invalid = 0
        self.errors: list[dict] = []
        self.proc_wall_s: list[float] = []

    def record_tip(self, t_ns: int, axis_pos) -> None:
        self.hist.record(t_ns, axis_pos)

    def _process(self, t_done_ns: int) -> None:
        fr = self.world.acquire(t_done_ns - self.T_ns, self.hist.at, labels=True)
        self.frames += 1
        self._perceive(fr, t_done_ns, max(t_done_ns, self.busy_until_ns), world_layers(self.world) if self.keep_errors else None)

    def _perceive(self, fr, t_done_ns: int, t_start: int, layers=None) -> None:
        """Run the perception on frame ``fr`` (complete at ``t_done_ns``, processing starting at ``t_start``)
        and queue its estimate for publication after the processing time."""
        if self.labels == "truth":
            self.perception.segmenter.labels = fr.labels
        rec = self._rec
        t0 = time.perf_counter()
        self.perception.process(fr.image, fr.t_acq_ns, fr.frame_seq, rec, None)
        if self.inpaint == "paper":
            paper_inpaint(self.perception, rec, self.geom, self.perception.target_p)
        wall = time.perf_counter() - t0
        self.proc_wall_s.append(wall)
        proc = wall if self.processing_s is None else self.processing_s
        t_pub = t_start + int(round(proc * 1e9)) + self.extra_ns
        self.busy_until_ns = t_pub
        r = rec.copy()
        r["t_frame_done_ns"] = t_done_ns
        r["t_pub_ns"] = t_pub
        self.pending.append((t_pub, r))
        f = int(r["flags"])
        if not (f & F_NEEDLE_FOUND and f & F_LAYERS_FOUND) or f & F_BAD_INPUT:
            self.invalid += 1
        if layers is not None:
            e = frame_errors(fr, layers, r, self.geom)
            if e is not None:
                e["phase"] = fr.truth.phase
                self.errors.append(e)

    def poll(self, t_ns: int, tissue, est_rec) -> bool:
        if self.faulted:
            return self._poll_faulted(t_ns, est_rec)
        t_done = self.next_start_ns + self.T_ns
        if t_ns >= t_done:
            self.next_start_ns = t_done
            if t_done >= self.busy_until_ns:
                self._process(t_done)
            else:
                self.waiting = t_done  # a newer frame replaces an older waiting one
        if self.waiting is not None and t_ns >= self.busy_until_ns:
            # the frame that waited is rendered with the history as it was when it completed (it is in the past)
            t_w, self.waiting = self.waiting, None
            self._process(t_w)
        return self._publish(t_ns, est_rec)

    def _publish(self, t_ns: int, est_rec) -> bool:
        if self.pending and t_ns >= self.pending[0][0]:
            _, r = self.pending.pop(0)
            est_rec[()] = r
            self.published += 1
            return True
        return False

    def _poll_faulted(self, t_ns: int, est_rec) -> bool:
        """``poll`` with the fault hooks, in the daemon's order: the scanner renders every frame when its window
        has passed (unless frames are stopped), the world's faults corrupt or hold it back (``world_faults``,
        ``rt.daemon.faults.WorldFaults``), and the perception takes the newest frame available whenever it is
        idle (older ones are replaced), unless it is dead (``perception_dead``) or slowed (``extra_ns``)."""
        wf = self.world_faults
        t_done = self.next_start_ns + self.T_ns
        if t_ns >= t_done:
            self.next_start_ns = t_done
            if wf is None or not wf.frames_stopped:
                fr = self.world.acquire(t_done - self.T_ns, self.hist.at, labels=self.labels == "truth")
                self.frames += 1
                img = fr.image if wf is None else wf.corrupt_frame(fr.image, t_done)
                if img is not None and not self.perception_dead:  # (nobody would ever take it)
                    hold = 0 if wf is None else int(wf.hold_ns())
                    fr.image = img.copy()  # the world's buffers are overwritten by the next acquisition
                    if fr.labels is not None:
                        fr.labels = fr.labels.copy()
                    self.ready.append((t_done + hold, t_done, fr))
        if self.ready and not self.perception_dead and t_ns >= self.busy_until_ns:
            k = -1
            for i, x in enumerate(self.ready):
                if x[0] <= t_ns:
                    k = i
            if k >= 0:
                t_av, _, fr = self.ready[k]
                del self.ready[:k + 1]
                self._perceive(fr, t_av, max(t_av, self.busy_until_ns))
        return self._publish(t_ns, est_rec)


# ---------------------------------------------------------------------------------------------- trial
@dataclass
class TrialSpec:
    """One trial. ``overrides``: extra ``section.key`` configuration values (ablations)."""

    seed: int
    method: str = "virtual_layer"
    p: float = 0.6
    v_max_mm_s: float = 0.3
    estimates: str = "perception"  # perception | truth
    labels: str = "auto"  # model | truth | auto (model when models/onnx/segmenter.onnx exists)
    robot: str = "can"  # can | lag
    processing_ms: float | None = 50.0  # None: measured wall time (not deterministic)
    inpaint: str = "ours"  # ours | paper
    band_um: float = BAND_UM
    max_s: float = 40.0  # simulated seconds before a trial is given up
    max_idle_s: float = 5.0  # a trial that has not started moving after this long ends (never started)
    trace: bool = False
    ablation: str = "baseline"  # name of the ablation variant (for the tables; the changes are in the fields)
    overrides: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


METHODS = ("virtual_layer", "fixed_point")


MIN_MODEL_DICE = 0.5  # 'auto' uses the ONNX model only when its recorded validation Dice reaches this per class


def model_path(cfg):
    from pathlib import Path

    p = Path(cfg.segmenter.model)
    if not p.is_absolute():
        p = Path(__file__).resolve().parents[2] / p
    return p


def model_available(cfg) -> bool:
    """Whether the configured ONNX segmenter (and its metadata) exists."""
    p = model_path(cfg)
    return p.exists() and p.with_suffix(".json").exists()


def model_usable(cfg) -> tuple[bool, str]:
    """(usable, why): the model exists and its metadata's validation Dice for needle, ILM and RPE are each
    >= ``MIN_MODEL_DICE`` (a placeholder export from a short training run is not used by 'auto')."""
    import json

    if not model_available(cfg):
        return False, f"no model at {model_path(cfg)}"
    try:
        meta = json.loads(model_path(cfg).with_suffix(".json").read_text())
        dice = (meta.get("validation") or {}).get("dice") or {}
        low = {c: round(float(dice.get(c, 0.0)), 3) for c in ("needle", "ilm", "rpe") if float(dice.get(c, 0.0)) < MIN_MODEL_DICE}
    except (ValueError, OSError, TypeError, AttributeError) as e:
        return False, f"unreadable model metadata: {e}"
    if low:
        return False, f"model validation Dice below {MIN_MODEL_DICE}: {low}"
    return True, "ok"


def resolve_labels(cfg, labels: str) -> str:
    """'auto' -> 'model' when ``model_usable`` else 'truth'; 'model'/'truth' unchanged."""
    if labels == "auto":
        return "model" if model_usable(cfg)[0] else "truth"
    if labels not in ("model", "truth"):
        raise TrialError(f"labels={labels!r}: use auto, model or truth")
    return labels


def trial_config(spec: TrialSpec):
    from retinject.config import load_config

    if spec.method not in METHODS:
        raise TrialError(f"method {spec.method!r}: use one of {', '.join(METHODS)}")
    o = {"control.auto_start": True, "control.auto_retract": True, "control.method": spec.method,
         "control.target_p": float(spec.p), "control.v_max_mm_s": float(spec.v_max_mm_s),
         "sim.seed": int(spec.seed), "sim.randomize_eye": True}
    o.update(spec.overrides or {})
    return load_config().with_overrides(o)


_PERCEPTION_CACHE: dict = {}


def _perception(cfg, labels: str):
    """One Perception per process and configuration (the ONNX session and Numba caches are the costly part)."""
    from rt.perception import Perception

    key = (labels, repr(sorted(cfg.raw["geometry"].items())), repr(sorted(cfg.raw["segmenter"].items())),
           repr(sorted(cfg.raw["scan"].items())))
    p = _PERCEPTION_CACHE.get(key)
    if p is None:
        seg = TruthLabels() if labels == "truth" else None
        p = Perception(cfg, segmenter=seg)
        p.warmup()
        _PERCEPTION_CACHE[key] = p
    p.target_p = float(cfg.control.target_p)
    return p


def run_trial(spec: TrialSpec, hooks=None) -> dict:
    """Run one lockstep trial; returns the outcome dict (see the module docstring) with the spec and timings.
    ``hooks``: a ``LoopHooks`` (fault campaigns) or None."""
    from drivers.sim.tissue import Tissue
    from drivers.sim.world import SimWorld
    from rt.closed_loop import TruthEstimates

    wall0 = time.perf_counter()
    cfg = trial_config(spec)
    world = SimWorld(cfg, seed=int(spec.seed))
    geom = world.geom
    tissue = Tissue(world.params, geom, angle_deg=cfg.robot.insertion_angle_deg)
    tissue.motion = world.motion  # the same eye motion (None: the params' sinusoids)
    T = world.frame_period_ns * 1e-9
    p = float(cfg.control.target_p)
    labels = resolve_labels(cfg, spec.labels)
    if spec.estimates == "perception":
        perc = _perception(cfg, labels)
        proc = None if spec.processing_ms is None else spec.processing_ms * 1e-3
        est = PerceptionEstimates(world, perc, labels=labels, processing_s=proc, inpaint=spec.inpaint,
                                  keep_errors=hooks is None)
    elif spec.estimates == "truth":
        lat = (0.5 * T + (spec.processing_ms or 50.0) * 1e-3,) * 2
        est = TruthEstimates(geom, p, T, lat, seed=int(spec.seed), motion_cfg=cfg)
        labels = "none"
    else:
        raise TrialError(f"estimates={spec.estimates!r}: use 'perception' or 'truth'")
    if spec.robot == "can":
        rob = CanRobot(cfg)
    elif spec.robot == "lag":
        rob = LagRobot(cfg)
    else:
        raise TrialError(f"robot={spec.robot!r}: use 'can' or 'lag'")
    try:
        out = _loop(cfg, spec, tissue, rob, est, p, T, hooks, world)
    finally:
        rob.close()
    out["labels"] = labels
    out["eye"] = {k: float(v) for k, v in world.params.as_dict().items()}
    out["wall_s"] = time.perf_counter() - wall0
    if isinstance(est, PerceptionEstimates):
        out["frames"] = est.frames
        out["frames_invalid"] = est.invalid
        pw = np.asarray(est.proc_wall_s) * 1e3
        out["perception_wall_ms_p50"] = float(np.median(pw)) if pw.size else None
        errs = est.errors
        for k in ("tip_m", "ilm_m", "rpe_m"):
            v = np.array([e[k] for e in errs if math.isfinite(e[k])]) * 1e6
            out[f"est_{k[:-2]}_abs_mean_um"] = float(np.abs(v).mean()) if v.size else None
    return out


class LoopHooks:
    """Where a lockstep trial lets faults in: the points of the one loop that correspond to where the daemon's
    processes apply a fault plan (``rt.daemon.faults``). The default methods do nothing; a fault campaign
    (``retinject.experiments.chaos``) overrides them.

    * ``begin(trial)``: once, before the first cycle; ``trial`` has the parts (``cfg``, ``tissue``
      (evaluation eye), ``world``, ``robot``, ``estimates``, ``pump_device``, ``controller``, ``clock``, ``out``);
    * ``before_cycle(t_ns)``: at the top of each cycle (world, drives, perception and pump faults due now);
    * ``overruns(t_ns)``: the control periods missed in the last second (the scheduler's count; fault
      ``overrun_storm``);
    * ``command(t_ns)``: the operator command of this cycle (0 none);
    * ``after_cycle(t_ns, gt)``: after ``Controller.step`` (record the cycle; ``gt``: the evaluation eye's truth);
    * ``periods(t_ns)``: how many control periods this cycle took (1; more while the cycle overran: the
      scheduler skips the deadlines that passed, the drives hold the last set-point meanwhile);
    * ``finished(t_ns, state)``: True ends the trial (None: the default rule, a terminal state);
    * ``end(t_ns)``: after the last cycle, with the drives still on the bus (shut them down, check them).
    """

    def begin(self, trial) -> None:
        pass

    def before_cycle(self, t_ns: int) -> None:
        pass

    def overruns(self, t_ns: int) -> int:
        return 0

    def command(self, t_ns: int) -> int:
        return 0

    def after_cycle(self, t_ns: int, gt) -> None:
        pass

    def periods(self, t_ns: int) -> int:
        return 1

    def finished(self, t_ns: int, state: int):
        return None

    def end(self, t_ns: int) -> None:
        """After the last cycle, before the robot is closed (drives still on the bus)."""


class _TrialParts:
    """What ``LoopHooks.begin`` gets (attributes only)."""

    def __init__(self, **kw) -> None:
        self.__dict__.update(kw)


def _loop(cfg, spec, tissue, rob, est, p, T, hooks=None, world=None) -> dict:
    from drivers.pump import PumpService, SimPumpDevice, SimPumpSerial, SyringePump
    from rt.control.controller import Controller
    from retinject.vocab.records import empty_command, empty_feedback

    clock = SimClock(0)
    ctl = Controller(cfg, frame_period_s=T)
    dev = SimPumpDevice(now_s=lambda: clock.now_ns() * 1e-9)
    pc = cfg.pump
    pump = PumpService(SyringePump(SimPumpSerial(dev), pc.address, pc.timeout_s), pc.syringe_diameter_mm,
                       pc.rate_ul_min, pc.volume_ul)
    est_rec, fb, out = empty_estimate(), empty_feedback(), empty_command()
    dt_ns = ctl.dt_ns
    dt = dt_ns * 1e-9
    rob.reset(tissue.tip0_xyz_m)
    tissue.reset()
    est.reset()
    ctl.reset(clock.now_ns())
    pump.configure()
    pump_state, pump_vol = pump.state, 0.0
    if hooks is not None:
        hooks.begin(_TrialParts(cfg=cfg, tissue=tissue, world=world, robot=rob, estimates=est, pump_device=dev,
                                pump=pump, controller=ctl, clock=clock, out=out, est_rec=est_rec, fb=fb))
    next_pump, pump_ns = 0, 20_000_000
    record_tip = getattr(est, "record_tip", None)
    n = int(spec.max_s / dt) + 1
    trace_every = max(1, int(round(0.01 / dt)))
    trace = [] if spec.trace else None
    transitions = []
    prev = -1
    t_start = t_arrive = t_inj0 = t_inj1 = math.nan
    inj_err, inj_rel = [], []
    last_inj = None
    past_rpe = False
    min_margin = math.inf
    max_rel = -math.inf
    st = int(State.INIT)
    band = spec.band_um * 1e-6
    op = 0
    max_idle = spec.max_idle_s + (float(cfg.motion.warmup_s) if cfg.control.motion_compensation else 0.0)
    tan_a = math.tan(math.radians(cfg.robot.insertion_angle_deg))
    tip0 = np.asarray(tissue.tip0_xyz_m, np.float64)
    m_start = math.nan
    trk = {int(State.HOLD): [], int(State.INJECT): []}  # needle Z (beside insertion) minus eye motion, m
    pred_err = []  # controller's predicted eye motion since START minus the true one, m
    frame_err = []  # perception's one-frame prediction error, m
    eye_hi = []  # the eye's motion during hold and injection (the disturbance), m
    for k in range(n):
        t_ns = clock.now_ns()
        if hooks is not None:
            hooks.before_cycle(t_ns)
        if t_ns >= next_pump:
            pump_state, pump_vol = pump.service(int(out["pump_cmd"]))
            next_pump += pump_ns
        tip = rob.tip_xyz()
        tissue.advance(t_ns * 1e-9, tip)
        gt = tissue.ground_truth()
        if record_tip is not None:
            record_tip(t_ns, rob.axis_pos())
        if est.poll(t_ns, tissue, est_rec):
            fe = float(est_rec["mo_pred_err_m"])
            if fe == fe and st >= int(State.APPROACH):
                frame_err.append(fe)
        rob.fill_feedback(fb, t_ns)
        fb["pump_state"] = int(pump_state)
        fb["pump_volume_ul"] = pump_vol
        if hooks is not None:
            fb["overruns_1s"] = hooks.overruns(t_ns)
            op = hooks.command(t_ns)
        ctl.step(t_ns, est_rec, fb, op, out)
        st = int(out["state"])
        tip_z = gt.tip_xyz_m[2]
        L = gt.ilm_z_m + p * gt.thickness_m
        err = tip_z - L
        if st != prev:
            transitions.append((round(t_ns * 1e-9, 4), State(st).name, Reason(int(out["reason"])).name))
            t = t_ns * 1e-9
            if st == State.APPROACH and math.isnan(t_start):
                t_start = t
                m_start = gt.eye_motion_z_m
            if st == State.HOLD and math.isnan(t_arrive):
                t_arrive = t
            if st == State.INJECT and math.isnan(t_inj0):
                t_inj0 = t
            if st == State.INJECTED and math.isnan(t_inj1):
                t_inj1 = t
            prev = st
        if st in trk:
            # the needle's axial motion that is not insertion (tip z minus travel * sin a) against the eye's
            z_mc = (tip[2] - tip0[2]) - (tip[0] - tip0[0]) * tan_a
            trk[st].append(z_mc - gt.eye_motion_z_m)
            eye_hi.append(gt.eye_motion_z_m)
            ez = float(out["eye_z_pred_m"])
            if ez == ez:
                pred_err.append(ez - (gt.eye_motion_z_m - m_start))
        if st == State.INJECT:
            inj_err.append(err)
            inj_rel.append(gt.rel_depth)
            last_inj = (err, gt.thickness_m, gt.rel_depth)
        margin = gt.rpe_z_m - tip_z
        min_margin = min(min_margin, margin)
        past_rpe = past_rpe or margin <= 0.0
        max_rel = max(max_rel, gt.rel_depth)
        if trace is not None and k % trace_every == 0:
            trace.append((t_ns * 1e-9, st, tip_z, gt.ilm_z_m, gt.rpe_z_m, L, float(est_rec["tip_z_m"]),
                          float(est_rec["target_z_m"]), float(out["v_insert_m_s"]), float(out["v_z_m_s"]),
                          gt.eye_motion_z_m, float(out["eye_z_pred_m"])))
        rob.command(float(out["v_insert_m_s"]), float(out["v_z_m_s"]), bool(out["quick_stop"]))
        if hooks is None:
            rob.step(dt)
            clock.advance(dt_ns)
            if st in _TERMINAL:
                break
        else:
            hooks.after_cycle(t_ns, gt)
            m = hooks.periods(t_ns)
            rob.step(dt * m)
            clock.advance(dt_ns * m)
            end = hooks.finished(t_ns, st)
            if end or (end is None and st in _TERMINAL):
                break
        if st <= _IDLE and t_ns * 1e-9 > max_idle:
            break  # never started (e.g. no valid estimate to start from)
    if hooks is not None:
        hooks.end(clock.now_ns())
    ie = np.abs(np.asarray(inj_err))
    injected = not math.isnan(t_inj1)
    inside = bool(len(inj_rel)) and all(0.0 < r < 1.0 for r in inj_rel)
    in_band = bool(ie.size) and float(ie.max()) <= band
    res = {
        "spec": spec.as_dict(),
        "seed": int(spec.seed), "ablation": spec.ablation, "method": spec.method, "p": float(spec.p), "v_max_mm_s": float(spec.v_max_mm_s),
        "final_state": State(st).name, "final_reason": Reason(int(out["reason"])).name,
        "injected": injected,
        "final_error_um": abs(last_inj[0]) * 1e6 if last_inj else None,
        "final_error_signed_um": last_inj[0] * 1e6 if last_inj else None,
        "final_error_pct": abs(last_inj[0]) / last_inj[1] * 100.0 if last_inj else None,
        "thickness_um": last_inj[1] * 1e6 if last_inj else None,
        "final_rel_depth": last_inj[2] if last_inj else None,
        "inject_err_abs_max_um": float(ie.max() * 1e6) if ie.size else None,
        "inside_during_injection": inside,
        "in_band_during_injection": in_band,
        "rpe_breach": bool(past_rpe),
        "min_rpe_margin_um": min_margin * 1e6,
        "max_rel_depth": max_rel,
        "success": bool(injected and inside and in_band and not past_rpe),
        "insertion_time_s": t_arrive - t_start if not (math.isnan(t_arrive) or math.isnan(t_start)) else None,
        "t_inject_s": None if math.isnan(t_inj0) else t_inj0,
        "sim_s": clock.now_ns() * 1e-9,
        "transitions": transitions,
    }
    # ILM tracking residual: change of the needle-to-ILM axial distance not caused by insertion (about its mean
    # over the phase), and the motion predictor's error (control rate, about its mean; one frame ahead)
    for name, st_ in (("hold", int(State.HOLD)), ("inject", int(State.INJECT))):
        v = np.asarray(trk[st_])
        res[f"track_{name}_rms_um"] = float(np.sqrt(np.mean((v - v.mean()) ** 2)) * 1e6) if v.size else None
        res[f"track_{name}_max_um"] = float(np.abs(v - v.mean()).max() * 1e6) if v.size else None
    pe = np.asarray(pred_err)
    res["motion_pred_err_rms_um"] = float(np.sqrt(np.mean((pe - pe.mean()) ** 2)) * 1e6) if pe.size else None
    res["motion_pred_err_max_um"] = float(np.abs(pe - pe.mean()).max() * 1e6) if pe.size else None
    fe = np.asarray(frame_err)
    res["motion_frame_err_rms_um"] = float(np.sqrt(np.mean(fe ** 2)) * 1e6) if fe.size else None
    ev = np.asarray(eye_hi)
    res["eye_motion_rms_um"] = float(np.sqrt(np.mean((ev - ev.mean()) ** 2)) * 1e6) if ev.size else None
    if trace is not None:
        res["trace_cols"] = ["t_s", "state", "tip_z_m", "ilm_z_m", "rpe_z_m", "target_z_m", "est_tip_z_m",
                             "est_target_z_m", "v_insert_m_s", "v_z_m_s", "eye_z_m", "eye_z_pred_m"]
        res["trace"] = [list(map(float, r)) for r in trace]
    return res
