"""The evaluation report: a terminal table laid out like the tables of Lobefaro et al. 2025, a markdown version,
and metrics.json.

Ratios are stored as fractions in metrics.json and printed in percent in the tables; undefined ratios are ``null``
in JSON and a dash in the tables.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .counting import CountingResult
from .detection import AssociationResult, DetectionResult, InterAssociationResult
from .map_level import MapAssociationResult
from .mot import MotResult
from .trajectory import TrajectoryResult

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class RuntimeResult:
    frames: Optional[int]
    seconds: Optional[float]
    fps: Optional[float]
    stage_ms: dict = field(default_factory=dict)

    @property
    def ms_per_frame(self) -> Optional[float]:
        return 1000.0 / self.fps if self.fps else None

    def to_dict(self) -> dict:
        return {"frames": self.frames, "seconds": self.seconds, "fps": self.fps, "ms_per_frame": self.ms_per_frame,
                "stage_ms": dict(self.stage_ms)}


def runtime_from_summary(summary: dict) -> Optional[RuntimeResult]:
    if not summary:
        return None

    def num(key):
        v = summary.get(key)
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    frames = num("frames")
    seconds, fps = num("seconds"), num("fps")
    if fps is None and frames and seconds:
        fps = frames / seconds
    stage = summary.get("stage_ms") if isinstance(summary.get("stage_ms"), dict) else {}
    return RuntimeResult(int(frames) if frames is not None else None, seconds, fps,
                         {str(k): float(v) for k, v in stage.items() if isinstance(v, (int, float))})


@dataclass
class EvalReport:
    """Everything ``run_eval`` measured; a group is None when its inputs were missing (reason in ``skipped``)."""

    gt: Path
    pred: Path
    sequence: str
    ref_gt: Optional[Path] = None
    ref_pred: Optional[Path] = None
    reference: Optional[str] = None
    out: Optional[Path] = None
    frames: dict = field(default_factory=dict)
    detection: Optional[DetectionResult] = None
    association: Optional[AssociationResult] = None
    inter_association: Optional[InterAssociationResult] = None
    map: Optional[MapAssociationResult] = None
    counting: Optional[CountingResult] = None
    trajectory: Optional[TrajectoryResult] = None
    mot: Optional[MotResult] = None
    runtime: Optional[RuntimeResult] = None
    skipped: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ json

    def to_dict(self) -> dict:
        from .. import __version__

        def d(x):
            return None if x is None else x.to_dict()

        return _clean({
            "schema_version": SCHEMA_VERSION, "fruittrack_version": __version__,
            "gt": str(self.gt), "pred": str(self.pred), "sequence": self.sequence,
            "ref_gt": None if self.ref_gt is None else str(self.ref_gt),
            "ref_pred": None if self.ref_pred is None else str(self.ref_pred), "reference": self.reference,
            "frames": self.frames, "detection": d(self.detection), "association": d(self.association),
            "inter_association": d(self.inter_association), "map": d(self.map), "counting": d(self.counting),
            "trajectory": d(self.trajectory), "mot": d(self.mot), "runtime": d(self.runtime),
            "skipped": dict(self.skipped), "config": self.config,
        })

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"

    # ------------------------------------------------------------------ tables

    def tables(self) -> list[tuple[str, list[str], list[list[str]]]]:
        """(title, header, rows) of every table, shared by the terminal and markdown renderings."""
        out = []
        if self.detection is not None and self.association is not None:
            d, a = self.detection, self.association
            out.append((
                "Table III - intra-session: detection per frame, association between frames",
                ["Sequence", "Det Acc [%]", "Prec [%]", "Rec [%]", "F1 [%]", "Ass Rec [%]", "Ass F1 [%]", "TP", "FN"],
                [[self.sequence, _pct(d.accuracy), _pct(d.precision), _pct(d.recall), _pct(d.f1), _pct(a.recall),
                  _pct(a.f1), str(a.tp), str(a.fn)]]))
            out.append((
                "Detection counts",
                ["Sequence", "Frames", "TP", "FP", "FN", "FP on background", "Duplicates"],
                [[self.sequence, str(d.frames), str(d.tp), str(d.fp), str(d.fn), str(d.fp_background),
                  f"{d.duplicates} ({'FP' if d.duplicates_rule == 'fp' else 'ignored'})"]]))
        if self.inter_association is not None and self.detection is not None:
            d, i = self.detection, self.inter_association
            out.append((
                "Table IV - inter-session: detection on the current session, association with the reference",
                ["Reference", "Current", "Det Acc [%]", "Det Rec [%]", "Det F1 [%]", "Ass Rec [%]", "Ass F1 [%]",
                 "TP", "FN", "Ignored (new)"],
                [[self.reference or "-", self.sequence, _pct(d.accuracy), _pct(d.recall), _pct(d.f1),
                  _pct(i.recall), _pct(i.f1), str(i.tp), str(i.fn), f"{i.ignored} ({i.new_fruits} fruits)"]]))
        if self.map is not None:
            m = self.map
            out.append((
                "Table I - fruit matching on the 3D maps (sphere IoU > threshold)",
                ["Reference", "Current", "Acc [%] (Eq. 1)", "Acc [%] (of all)", "F1 [%]", "TPM", "WPM", "TN", "FN",
                 "FP"],
                [[self.reference or "-", self.sequence, _pct(m.accuracy), _pct(m.accuracy_total), _pct(m.f1),
                  str(m.tpm), str(m.wpm), str(m.tn), str(m.fn), str(m.fp)]]))
        if self.mot is not None:
            h, c, i = self.mot.hota, self.mot.clear, self.mot.identity
            out.append((
                f"MOT metrics (TrackEval definitions, {self.mot.similarity} IoU, threshold {self.mot.threshold:g})",
                ["Sequence", "HOTA", "DetA", "AssA", "LocA", "MOTA", "MOTP", "IDF1", "IDSW", "Frag", "MT", "PT",
                 "ML"],
                [[self.sequence, _pct(h.hota), _pct(h.deta), _pct(h.assa), _pct(h.loca), _pct(c.MOTA),
                  _pct(c.MOTP), _pct(i.IDF1), str(c.IDSW), str(c.Frag), str(c.MT), str(c.PT), str(c.ML)]]))
        if self.counting is not None:
            k = self.counting
            row = [self.sequence, _int(k.pred_count), _int(k.pred_count_confirmed), _int(k.gt_count),
                   _pct(k.relative_error, signed=True), _pct(k.relative_error_confirmed, signed=True),
                   _int(k.missed_fruits), _int(k.duplicate_tracks), _int(k.spurious_tracks)]
            out.append((
                f"Counting (GT from {k.gt_source}, predicted from {k.pred_source}; confirmed: >= "
                f"{k.min_observations} observations)",
                ["Sequence", "Pred", "Confirmed", "Truth", "Error [%]", "Error conf. [%]", "Missed", "Duplicates",
                 "Spurious"], [row]))
        if self.trajectory is not None:
            t = self.trajectory
            out.append((
                ("Trajectory (ATE after rigid Umeyama alignment; RPE per frame and KITTI-style)" if t.alignment == "se3"
                 else f"Trajectory (ATE after Sim(3) Umeyama alignment, scale {t.scale:.4g}; RPE per frame and "
                      "KITTI-style on the rescaled poses)"),
                ["Sequence", "ATE [m]", "ARE [deg]", "RPE [m/frame]", "RRE [deg/frame]", "RPE [%]", "RRE [deg/m]",
                 "Drift [m]", "Drift [%]"],
                [[self.sequence, _num(t.ate_rmse_m, 4), _num(t.are_rmse_deg, 3), _num(t.rpe_trans_rmse_m, 4),
                  _num(t.rpe_rot_rmse_deg, 3), _num(t.kitti_trans_percent, 2), _num(t.kitti_rot_deg_per_m, 3),
                  _num(t.drift_m, 4), _num(t.drift_percent, 2)]]))
        if self.runtime is not None:
            r = self.runtime
            stages = ", ".join(f"{k} {v:.1f}" for k, v in r.stage_ms.items()) or "-"
            out.append(("Execution time (Table II)", ["Sequence", "Hz", "ms", "Frames", "Stages [ms/frame]"],
                        [[self.sequence, _num(r.fps, 1), _num(r.ms_per_frame, 1), _int(r.frames), stages]]))
        return out

    def to_table(self) -> str:
        n = self.frames.get("evaluated")
        head = f"fruittrack eval: {self.pred} against {self.gt}"
        if n is not None:
            head += f" ({n} frames)"
        parts = [head]
        for title, header, rows in self.tables():
            parts.append(_text_table(title, header, rows))
        if self.skipped:
            parts.append("Not evaluated: " + "; ".join(f"{k} ({v})" for k, v in self.skipped.items()))
        if self.out is not None:
            parts.append(f"wrote {self.out / 'metrics.json'}")
        return "\n\n".join(parts)

    def to_markdown(self) -> str:
        parts = [f"# Evaluation of `{self.pred}`", "",
                 f"Ground truth: `{self.gt}`" + (f"; reference: `{self.ref_pred}` against `{self.ref_gt}`"
                                                if self.ref_gt else "")]
        for title, header, rows in self.tables():
            parts += ["", f"## {title}", "", "| " + " | ".join(header) + " |",
                      "|" + "|".join("---" if k == 0 else "---:" for k in range(len(header))) + "|"]
            parts += ["| " + " | ".join(r) + " |" for r in rows]
        if self.skipped:
            parts += ["", "## Not evaluated", ""] + [f"- {k}: {v}" for k, v in self.skipped.items()]
        return "\n".join(parts) + "\n"


def _text_table(title: str, header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[k]) for r in rows)) for k, h in enumerate(header)]

    def line(cells):
        return "  ".join(c.ljust(w) if k == 0 else c.rjust(w) for k, (c, w) in enumerate(zip(cells, widths)))

    rule = "-" * len(line(header))
    return "\n".join([title, rule, line(header), rule] + [line(r) for r in rows] + [rule])


def _pct(v: Optional[float], signed: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{100 * v:+.2f}" if signed else f"{100 * v:.2f}"


def _num(v: Optional[float], digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _int(v: Optional[int]) -> str:
    return "-" if v is None else str(v)


def _clean(x: Any) -> Any:
    """JSON-safe: numpy scalars to Python, non-finite floats to None, keys to strings."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return [_clean(v) for v in x.tolist()]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, Path):
        return str(x)
    return x


def write_report_files(report: EvalReport, folder: Path) -> None:
    folder = Path(folder)
    (folder / "metrics.json").write_text(report.to_json())
    (folder / "metrics.md").write_text(report.to_markdown())
