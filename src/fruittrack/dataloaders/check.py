"""``fruittrack check``: read a few frames of a recording and say what the data looks like and what is wrong
before a long run (the usual failures: depth scale, intrinsics of another resolution, depth not registered to
colour, an 8-bit depth image, dropped frames, a fruit gate that holds no depth).

Library code: returns a frozen :class:`CheckReport`; the CLI prints it. ``preflight`` (run by map/associate)
raises on the first error of the cheap checks.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..errors import FruittrackError, InputError
from .base import timestamps_of

log = logging.getLogger(__name__)

Severity = Literal["ok", "warn", "error"]


@dataclass(frozen=True)
class Check:
    name: str
    severity: Severity
    message: str


@dataclass(frozen=True)
class CheckReport:
    source: str
    format: str
    checks: tuple
    suggested_gate_m: tuple | None = None  # (min, max) metres from the depth histogram
    depth_shift_px: tuple | None = None  # (dx, dy) of depth against colour, where the edges line up best

    @property
    def ok(self) -> bool:
        return not self.errors

    @property
    def errors(self) -> list:
        return [c for c in self.checks if c.severity == "error"]

    def get(self, name: str) -> Check | None:
        return next((c for c in self.checks if c.name == name), None)

    def to_text(self) -> str:
        mark = {"ok": "ok   ", "warn": "WARN ", "error": "ERROR"}
        lines = [f"{self.source} ({self.format})"]
        lines += [f"  {mark[c.severity]} {c.name:<11} {c.message}" for c in self.checks]
        n_err, n_warn = len(self.errors), sum(c.severity == "warn" for c in self.checks)
        lines.append(f"  -> {'cannot be mapped: ' + self.errors[0].message if n_err else 'can be mapped'}"
                     f" ({n_err} error(s), {n_warn} warning(s))")
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------- pieces


def depth_edge_shift(rgb: np.ndarray, depth_m: np.ndarray, max_shift_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Scores of horizontal and vertical shifts ``s`` in -max..max (2s+1,) each: how well depth discontinuities
    at pixel x line up with colour edges at x + s. Computed at half resolution; shift s is 2 pixels."""
    import cv2

    g = cv2.resize(rgb.mean(axis=2).astype(np.float32), None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    d = depth_m[::2, ::2][: g.shape[0], : g.shape[1]].astype(np.float32)
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)
    thr = np.quantile(mag, 0.85) if mag.size else 0.0
    colour_edges = (mag > max(thr, 1e-6)).astype(np.float32)
    # Depth discontinuities: a jump of more than 5 % of the depth between valid neighbours.
    dv = d > 0
    jump_x = np.zeros_like(d, dtype=bool)
    jump_y = np.zeros_like(d, dtype=bool)
    both = dv[:, 1:] & dv[:, :-1]
    jump_x[:, 1:] = both & (np.abs(d[:, 1:] - d[:, :-1]) > 0.05 * np.minimum(d[:, 1:], d[:, :-1]))
    both = dv[1:] & dv[:-1]
    jump_y[1:] = both & (np.abs(d[1:] - d[:-1]) > 0.05 * np.minimum(d[1:], d[:-1]))
    depth_edges = cv2.dilate((jump_x | jump_y).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(np.float32)
    S = max(1, max_shift_px // 2)
    h, w = g.shape
    out = []
    for axis in (1, 0):
        scores = np.zeros(2 * S + 1)
        for k, s in enumerate(range(-S, S + 1)):
            if axis == 1:
                a, b = depth_edges[:, S: w - S], colour_edges[:, S + s: w - S + s]
            else:
                a, b = depth_edges[S: h - S], colour_edges[S + s: h - S + s]
            n = a.sum()
            scores[k] = float((a * b).sum() / n) if n > 0 else 0.0
        out.append(scores)
    return out[0], out[1]


def best_shift(scores: np.ndarray) -> tuple[int, float]:
    """Shift (px at full resolution, depth against colour) of the highest score and its contrast: peak over the
    median score (1 = no evidence)."""
    S = (len(scores) - 1) // 2
    k = int(np.argmax(scores))
    med = float(np.median(scores))
    contrast = float(scores[k] / med) if med > 0 else 0.0
    return -2 * (k - S), contrast  # depth edge at x matches colour at x+s: depth is shifted by -s


def suggest_gate(depths_m: np.ndarray, bin_m: float = 0.02) -> tuple[float, float] | None:
    """The extent of the nearest dominant mode of the depth histogram (the first surface the camera faces: the
    canopy of the row, where the fruit hang): from the peak outwards until the histogram falls below 3 % of the
    peak or rises again after a valley, rounded outwards to 0.1 m."""
    d = depths_m[(depths_m > 0) & np.isfinite(depths_m)]
    if len(d) < 100:
        return None
    top = float(np.quantile(d, 0.995)) + bin_m
    hist, edges = np.histogram(d, bins=max(int(np.ceil(top / bin_m)), 1), range=(0.0, top))
    h = np.convolve(hist, np.ones(5) / 5, mode="same")
    peaks = [k for k in range(len(h)) if h[k] > 0 and h[k] >= h[max(k - 1, 0)] and h[k] >= h[min(k + 1, len(h) - 1)]]
    peaks = [k for k in peaks if h[k] >= 0.3 * h.max()]
    p = peaks[0]
    floor = 0.03 * h[p]
    lo = p
    while lo > 0 and h[lo - 1] >= floor and not (h[lo - 1] > h[lo] * 1.05 and h[lo] < 0.5 * h[p]):
        lo -= 1
    hi = p
    while hi < len(h) - 1 and h[hi + 1] >= floor and not (h[hi + 1] > h[hi] * 1.05 and h[hi] < 0.5 * h[p]):
        hi += 1
    return (max(0.1, np.floor(edges[lo] * 10) / 10), np.ceil(edges[hi + 1] * 10) / 10)


def _sample_indices(n: int, k: int) -> list:
    if n <= 0:
        return []
    return sorted(set(np.linspace(0, n - 1, max(1, min(k, n))).round().astype(int).tolist()))


# --------------------------------------------------------------------------------------------- the check


def check_sequence(seq, cfg, frames: int | None = None, alignment: bool = True, raise_read_errors: bool = False,
                   source: str | None = None) -> CheckReport:
    """Check a reader (``dataloaders.open_sequence``) against ``cfg`` (its gate, depth scale, odometry mode):
    frames and timestamps, intrinsics, then on sampled frames valid depth, depth scale, fruit gate and the
    depth-to-colour alignment, and the poses.

    ``raise_read_errors``: let an ``InputError`` of reading a frame propagate (``preflight``); else it becomes an
    error of the report.
    """
    c = cfg.check
    fmt = getattr(seq, "format", "folder")
    src = source or str(seq.root)
    if len(seq) == 0:
        return CheckReport(src, fmt, (Check("frames", "error", "no frames"),))
    checks = [Check("topics", "ok", seq.describe_topics())] if hasattr(seq, "describe_topics") else []
    checks += [_check_frames(seq, c), _check_intrinsics(seq.camera)]
    depths, rgbs, unreadable = _read_samples(seq, c.frames if frames is None else frames, alignment,
                                             raise_read_errors)
    if unreadable is not None:
        return CheckReport(src, fmt, tuple(checks + [unreadable]))
    all_d = np.concatenate([d.reshape(-1) for d in depths])
    valid = all_d[(all_d > 0) & np.isfinite(all_d)]
    share = len(valid) / max(len(all_d), 1)
    sev = "error" if share < c.valid_depth_error_fraction else "warn" if share < c.valid_depth_warn_fraction else "ok"
    checks.append(Check("valid depth", sev, f"{100 * share:.1f} % of the pixels have depth" + (
        "; nothing to map" if sev == "error" else "; ICP and fruit centroids get weak" if sev == "warn" else "")))
    gate = shift = None
    if len(valid):
        checks.append(_check_depth_scale(float(np.median(valid)), seq.camera.depth_scale, c))
        gate = suggest_gate(valid)
        checks.append(_check_gate(valid, gate, cfg.dataset, c))
        if alignment and rgbs:
            shift, check = _check_alignment(rgbs, depths, c)
            checks.append(check)
    checks.append(_check_poses(seq, cfg))
    return CheckReport(src, fmt, tuple(checks), gate, shift)


def _check_frames(seq, c) -> Check:
    """Frame count, rate and timestamp gaps (dropped frames make the odometry jump)."""
    n = len(seq)
    ts = timestamps_of(seq)
    msg = f"{n} frames"
    if ts is None or len(ts) <= 1:
        return Check("frames", "ok", msg + " (no timestamps)")
    dt = np.diff(ts)
    med = float(np.median(dt))
    msg += f", {1 / med:.1f} Hz over {ts[-1] - ts[0]:.1f} s" if med > 0 else ""
    if (dt <= 0).any():
        return Check("frames", "warn", msg + f"; {int((dt <= 0).sum())} timestamp(s) not increasing")
    if med > 0 and (dt > c.gap_factor * med).any():
        gaps = np.flatnonzero(dt > c.gap_factor * med)
        k = int(gaps[np.argmax(dt[gaps])])
        return Check("frames", "warn", msg + f"; {len(gaps)} gap(s) over {c.gap_factor:g}x the frame interval, "
                                             f"longest {dt[k]:.3f} s after frame {k} (dropped frames: odometry may "
                                             "jump)")
    return Check("frames", "ok", msg + ", no timestamp gaps")


def _check_intrinsics(cam) -> Check:
    """The principal point near the image centre and a plausible field of view: intrinsics of this resolution."""
    K, w, h = cam.K, cam.width, cam.height
    fov = np.degrees(2 * np.arctan(w / (2 * K[0, 0])))
    cx, cy = K[0, 2], K[1, 2]
    if not (0.3 * w < cx < 0.7 * w and 0.3 * h < cy < 0.7 * h):
        return Check("intrinsics", "error", f"principal point ({cx:.0f}, {cy:.0f}) is far from the centre of the "
                                            f"{w}x{h} image: the intrinsics are for another resolution (about "
                                            f"{2 * cx:.0f}x{2 * cy:.0f}); scale K to the image size")
    if not 20 <= fov <= 150:
        return Check("intrinsics", "warn", f"fx {K[0, 0]:.1f} gives a {fov:.0f} deg horizontal field of view at "
                                           f"{w}x{h}: intrinsics for another resolution?")
    return Check("intrinsics", "ok", f"{w}x{h}, fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} cx {cx:.1f} cy {cy:.1f} "
                                     f"({fov:.0f} deg horizontal field of view)")


def _read_samples(seq, frames: int, colour: bool, raise_errors: bool) -> tuple[list, list, Check | None]:
    """Depth (and colour) of the sampled frames, and the error check of the first unreadable one (None if all
    were read; ``raise_errors``: its ``InputError`` propagates instead)."""
    depths, rgbs = [], []
    for i in _sample_indices(len(seq), frames):
        for name, read, out in (("depth", seq.read_depth, depths), ("colour", seq.read_rgb, rgbs)):
            if name == "colour" and not colour:
                continue
            try:
                out.append(read(i))
            except InputError as e:
                if raise_errors:
                    raise
                return depths, rgbs, Check(name, "error", str(e))
    return depths, rgbs, None


def _check_depth_scale(median_m: float, scale: float, c) -> Check:
    """A median depth no crop-row camera sees means the depth scale is off by a power of ten."""
    msg = f"median {median_m:.2f} m (depth_scale {scale:g} per metre)"
    if not c.depth_median_min_m <= median_m <= c.depth_median_max_m:
        factor = 10.0 ** np.round(np.log10(median_m / 1.0))
        return Check("depth scale", "error", f"{msg}: no RGB-D camera at a crop row sees that; the depth scale is "
                                             f"off by about x{factor:g}: try --set dataset.depth_scale="
                                             f"{scale * factor:g}")
    if not c.depth_typical_min_m <= median_m <= c.depth_typical_max_m:
        return Check("depth scale", "warn", msg + f": unusual (typical {c.depth_typical_min_m:g}-"
                                                  f"{c.depth_typical_max_m:g} m); is depth_scale right?")
    return Check("depth scale", "ok", msg)


def _check_gate(valid_m: np.ndarray, gate, d, c) -> Check:
    """How much of the valid depth the fruit gate ``dataset.depth_min_m..depth_max_m`` holds, with the gate the
    depth histogram suggests (:func:`suggest_gate`)."""
    inside = float(((valid_m > d.depth_min_m) & (valid_m < d.depth_max_m)).mean())
    hint = (f"; the depth histogram suggests {gate[0]:.1f}-{gate[1]:.1f} m: --set dataset.depth_min_m={gate[0]:.1f} "
            f"--set dataset.depth_max_m={gate[1]:.1f}") if gate else ""
    msg = f"fruit gate {d.depth_min_m:g}-{d.depth_max_m:g} m holds {100 * inside:.1f} % of the valid depth"
    if inside == 0:
        return Check("gate", "error", msg + ": the map would be empty" + hint)
    if inside < c.gate_warn_fraction:
        return Check("gate", "warn", msg + ": few fruit can be mapped" + hint)
    return Check("gate", "ok", msg + (f" (histogram: nearest mode {gate[0]:.1f}-{gate[1]:.1f} m)" if gate else ""))


def _check_alignment(rgbs: list, depths: list, c) -> tuple[tuple[int, int], Check]:
    """The pixel shift at which depth edges line up best with colour edges, summed over the sampled frames."""
    sx = sy = None
    for rgb, dep in zip(rgbs, depths):
        a, b = depth_edge_shift(rgb, dep, c.max_shift_px)
        sx, sy = (a, b) if sx is None else (sx + a, sy + b)
    (dx, cx_), (dy, cy_) = best_shift(sx), best_shift(sy)
    # Without contrast (flat scores) there is no evidence of a shift either way.
    dx, dy = (dx if cx_ > c.shift_min_contrast else 0), (dy if cy_ > c.shift_min_contrast else 0)
    worst = max(abs(dx), abs(dy))
    msg = f"depth edges line up with colour edges best at a shift of ({dx:+d}, {dy:+d}) px"
    if worst >= c.shift_error_px:
        check = Check("alignment", "error", msg + ": depth is not registered to colour; record depth aligned to "
                                                  "colour (RealSense: aligned_depth_to_color) or register it before "
                                                  "mapping")
    elif worst >= c.shift_warn_px:
        check = Check("alignment", "warn", msg + ": depth is slightly misregistered (or the streams are out of sync)")
    else:
        check = Check("alignment", "ok", msg)
    return (dx, dy), check


def _check_poses(seq, cfg) -> Check:
    if cfg.odometry.mode == "given" and seq.poses is None:
        return Check("poses", "error", "odometry.mode 'given' needs one pose per frame, and the recording has none "
                                       "(a folder: poses.txt; a bag: TF to the camera or nav_msgs/Odometry)")
    return Check("poses", "ok", ("given poses: yes" if seq.poses is not None else "given poses: no (ICP odometry)")
                 + (", ground truth: yes" if getattr(seq, "gt_poses", None) is not None else ""))


def check_path(path, cfg, frames: int | None = None) -> CheckReport:
    """Open ``path`` with ``cfg.input`` and check it; an unreadable recording is an error of the report."""
    from . import guess_format, open_from_config

    try:
        seq = open_from_config(path, cfg)
    except FruittrackError as e:
        try:
            fmt = cfg.input.format or guess_format(path)
        except FruittrackError:
            fmt = "unknown"
        return CheckReport(str(path), fmt, (Check("open", "error", str(e)),))
    return check_sequence(seq, cfg, frames)


def preflight(seq, cfg) -> None:
    """The cheap checks (two frames, no edge alignment) before map/associate: log the warnings (a fruit gate that
    holds little depth, with the suggested one), raise on the first error."""
    report = check_sequence(seq, cfg, frames=2, alignment=False, raise_read_errors=True)
    for c in report.checks:
        if c.severity == "warn":
            log.warning("%s: %s: %s", seq.root, c.name, c.message)
    if report.errors:
        raise InputError(seq.root, f"{report.errors[0].message} (fruittrack check {seq.root} shows all the checks; "
                                   "--set input.preflight=false skips them)")
