"""``run_eval``: read a GT sequence and a run's output folder (optionally a reference pair), compose the metric
functions, write metrics.json, metrics.md and the MOTChallenge files.

Which frames: the GT frames (``instances_masks/``) up to the last frame the run processed (``map.npz`` stems, else
the predicted PNGs); see :func:`frames.load_frame_set`. Every group of metrics runs when its inputs exist and is
otherwise listed in ``skipped`` with the reason; malformed inputs raise :class:`InputError`.

GT fruits of rows other than ``evaluation.gt_rows`` (``gt_visibility.csv``, when present) are ignore regions in
every metric. Table I needs both maps in the GT world: see :func:`map_alignment` (the reference run's first pose,
plus ``gt_T_scene_from_world.txt`` of both sessions when each GT session has its own world frame, as the simulator
writes them).

One function per group of metrics (tables of Lobefaro et al. 2025), each returning its result or a :class:`Skipped`
reason: :func:`evaluate_frames` (Table III and MOT), :func:`evaluate_inter_session` (Table IV), :func:`evaluate_map`
(Table I), :func:`evaluate_count`, :func:`evaluate_poses` and :func:`evaluate_runtime` (Table II).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import ConfigError, FruittrackError, InputError
from ..geometry import invert, transform
from . import counting as counting_mod
from . import detection as det
from . import map_level
from . import mot as mot_mod
from .frames import FrameSet, load_frame_set, mask_stems
from .report import EvalReport, runtime_from_summary, write_report_files
from .trajectory import evaluate_trajectory

log = logging.getLogger(__name__)


@dataclass
class Session:
    """The inputs of one session, read and checked."""

    gt: Path
    pred: Path
    output: object = None  # outputs.MapOutput or None
    frames: Optional[FrameSet] = None
    gt_poses: Optional[np.ndarray] = None  # (F,4,4) for the run's frames
    pred_poses: Optional[np.ndarray] = None
    gt_map: Optional[tuple] = None
    gt_fruits: object = None
    summary: dict = field(default_factory=dict)
    is_associate: bool = False
    ignored_gt_ids: frozenset = frozenset()  # GT fruits of rows not evaluated (gt_visibility.csv)
    T_scene_from_world: Optional[np.ndarray] = None  # gt_T_scene_from_world.txt (the GT world in a common frame)
    skipped: dict = field(default_factory=dict)

    @property
    def T_gt_from_pred(self) -> Optional[np.ndarray]:
        if self.gt_poses is None or self.pred_poses is None or len(self.pred_poses) == 0:
            return None
        return self.gt_poses[0] @ invert(self.pred_poses[0])


def _check_config(ecfg) -> None:
    if not 0.0 <= ecfg.sphere_iou_threshold < 1.0:
        raise ConfigError(f"evaluation.sphere_iou_threshold: expected a value in [0, 1), got {ecfg.sphere_iou_threshold}")
    if not 0.0 < ecfg.mot_threshold <= 1.0:
        raise ConfigError(f"evaluation.mot_threshold: expected a value in (0, 1], got {ecfg.mot_threshold}")
    if ecfg.min_observations < 0:
        raise ConfigError(f"evaluation.min_observations: expected >= 0, got {ecfg.min_observations}")
    if ecfg.rpe_step_frames < 1:
        raise ConfigError(f"evaluation.rpe_step_frames: expected >= 1, got {ecfg.rpe_step_frames}")
    try:
        lengths = [float(v) for v in ecfg.rpe_segment_lengths_m]
    except (TypeError, ValueError):
        raise ConfigError("evaluation.rpe_segment_lengths_m: expected a list of lengths in metres") from None
    if any(not np.isfinite(v) or v <= 0 for v in lengths):
        raise ConfigError(f"evaluation.rpe_segment_lengths_m: expected positive lengths, got {lengths}")


def _check_locations(gt: Path, pred: Path, ref_gt, ref_pred, out: Path, overwrite: bool) -> None:
    """Before reading anything: PRED is a run output, apart from the GT folders, and the output folder touches no
    input except as ``PRED/eval`` (see :mod:`fruittrack.safety`)."""
    from ..safety import check_output_location, check_replaceable

    pairs = [("the ground truth GT", gt), ("the reference ground truth --ref-gt", ref_gt)]
    why = "expected the output folder of 'fruittrack map' or 'associate', apart from the ground truth"
    check_output_location(pred, pairs, why=why)  # --pred GT would read the sequence's poses.txt as a prediction
    if ref_pred is not None:
        check_output_location(ref_pred, pairs, why=why)
    if (pred / "params.yaml").is_file() and (pred / "rgb").is_dir() and not (pred / "map.npz").is_file():
        raise InputError(pred, "is a sequence folder (params.yaml, rgb/); expected the output folder of "
                               "'fruittrack map' or 'associate' as --pred")
    check_output_location(out, [*pairs, ("the prediction --pred", pred), ("the reference run --ref-pred", ref_pred)],
                          allow_inside=[pred / "eval"])
    check_replaceable(out, overwrite)


def _read_poses_for(gt: Path, pred: Path, output, pred_stems: Optional[list]) -> tuple:
    """GT and predicted poses of the run's frames, or (None, None, reason).

    Predicted pose k belongs to the run's k-th frame (``map.npz`` stems; without map.npz, the predicted PNGs when
    their number matches ``poses.txt``, else GT frame k). GT frames are the stems of ``rgb/`` (the Sequence order),
    else of ``instances_masks/``; without either, GT pose k goes with predicted pose k.
    """
    from ..io import read_kitti_poses

    gt_file = gt / "gt_poses.txt"
    if not gt_file.is_file():
        return None, None, "no gt_poses.txt in the GT folder"
    if output is not None:
        pred_poses, pred_file = np.asarray(output.poses, float).reshape(-1, 4, 4), pred / "map.npz"
    elif (pred / "poses.txt").is_file():
        pred_file = pred / "poses.txt"
        pred_poses = read_kitti_poses(pred_file)
    else:
        return None, None, "no poses.txt / map.npz in the prediction folder"
    gt_poses = read_kitti_poses(gt_file)
    gt_stems = None
    for sub in ("rgb", "instances_masks"):
        if (gt / sub).is_dir():
            gt_stems = sorted({p.stem for p in (gt / sub).iterdir()
                               if p.suffix.lower() in (".png", ".jpg", ".jpeg")})
            break
    if output is None and pred_stems and len(pred_stems) != len(pred_poses):
        pred_stems = None  # poses.txt without map.npz: pose k belongs to GT frame k
    if pred_stems and gt_stems:
        if len(gt_poses) < len(gt_stems):
            raise InputError(gt_file, f"expected one pose per frame ({len(gt_stems)}), got {len(gt_poses)}")
        if len(pred_poses) != len(pred_stems):
            raise InputError(pred_file, f"expected one pose per processed frame ({len(pred_stems)}), "
                                        f"got {len(pred_poses)}")
        index = {s: i for i, s in enumerate(gt_stems)}
        missing = [s for s in pred_stems if s not in index]
        if missing:
            raise InputError(gt, f"frame {missing[0]} of the run is not a frame of the GT sequence")
        gt_sel = gt_poses[[index[s] for s in pred_stems]]
    else:
        if len(gt_poses) < len(pred_poses):
            raise InputError(gt_file, f"expected at least one pose per predicted pose ({len(pred_poses)}), "
                                      f"got {len(gt_poses)}")
        gt_sel = gt_poses[: len(pred_poses)]
    if len(pred_poses) < 2:
        return None, None, "fewer than 2 predicted poses"
    return gt_sel, pred_poses, None


def read_gt_rows(path: Path) -> dict[int, int]:
    """``gt_visibility.csv`` (``id,row,...``) -> {GT id: row}."""
    import csv

    try:
        with open(path, newline="") as f:
            return {int(r["id"]): int(r["row"]) for r in csv.DictReader(f)}
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror}); expected gt_visibility.csv") from None
    except (KeyError, ValueError, TypeError):
        raise InputError(path, "expected a CSV with columns id,row (integers)") from None


def _read_matrix(path: Path) -> np.ndarray:
    try:
        M = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError):
        M = None
    if M is None or M.shape not in ((3, 4), (4, 4)) or not np.isfinite(M).all():
        raise InputError(path, "expected a 3x4 or 4x4 rigid transform (whitespace-separated numbers)")
    out = np.eye(4)
    out[:3] = M[:3]
    return out


def load_session(gt: Path, pred: Path, rows: Optional[list] = None) -> Session:
    """Read one session. ``rows``: GT rows to evaluate when ``gt_visibility.csv`` exists (others are ignored)."""
    from ..outputs import read_map_output

    gt, pred = Path(gt), Path(pred)
    if not gt.is_dir():
        raise InputError(gt, "not a folder; expected a ground-truth sequence folder (instances_masks/, "
                             "gt_poses.txt, gt_map.ply + gt_labels.txt, gt_fruits.csv)")
    if not pred.is_dir():
        raise InputError(pred, "not a folder; expected the output folder of 'fruittrack map' or 'associate'")
    s = Session(gt, pred)
    if (pred / "map.npz").is_file():
        s.output = read_map_output(pred)
    else:
        s.skipped["map_output"] = "no map.npz in the prediction folder"
    s.is_associate = (pred / "associations.csv").is_file()
    summary_path = pred / "summary.json"
    if summary_path.is_file():
        try:
            s.summary = json.loads(summary_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(summary_path, f"expected a JSON object ({e})") from None
        if not isinstance(s.summary, dict):
            raise InputError(summary_path, "expected a JSON object with frames, fruits, seconds, fps, stage_ms")
    pred_stems = None
    if s.output is not None and len(s.output.stems):
        pred_stems = list(s.output.stems)
    elif (pred / "masks").is_dir():
        pred_stems = mask_stems(pred / "masks") or None
    if rows and (gt / "gt_visibility.csv").is_file():
        wanted = {int(r) for r in rows}
        s.ignored_gt_ids = frozenset(i for i, r in read_gt_rows(gt / "gt_visibility.csv").items() if r not in wanted)
    if (gt / "gt_T_scene_from_world.txt").is_file():
        s.T_scene_from_world = _read_matrix(gt / "gt_T_scene_from_world.txt")
    if (gt / "instances_masks").is_dir() and (pred / "masks").is_dir():
        s.frames = load_frame_set(gt / "instances_masks", pred / "masks", pred_stems, s.ignored_gt_ids)
    elif not (gt / "instances_masks").is_dir():
        s.skipped["2d"] = "no instances_masks/ in the GT folder"
    else:
        s.skipped["2d"] = "no masks/ in the prediction folder"
    s.gt_poses, s.pred_poses, why = _read_poses_for(gt, pred, s.output, pred_stems)
    if why:
        s.skipped["trajectory"] = why
    s.gt_map = map_level.read_gt_map(gt)
    if s.gt_map is not None and s.ignored_gt_ids:
        pts, labels = s.gt_map
        s.gt_map = (pts, np.where(np.isin(labels, list(s.ignored_gt_ids)), 0, labels))
    if (gt / "gt_fruits.csv").is_file():
        s.gt_fruits = counting_mod.read_gt_fruits(gt / "gt_fruits.csv")
        if s.ignored_gt_ids:
            keep = ~np.isin(s.gt_fruits.ids, list(s.ignored_gt_ids))
            g = s.gt_fruits
            s.gt_fruits = counting_mod.GtFruits(g.ids[keep], g.centers[keep], g.diameter_m[keep],
                                                [st for st, k in zip(g.status, keep) if k])
    return s


def _spheres(points: np.ndarray, labels: np.ndarray, T: Optional[np.ndarray]) -> map_level.Spheres:
    pts = transform(T, points) if T is not None else points
    return map_level.instance_spheres(pts, labels)


@dataclass(frozen=True)
class Skipped:
    """Why a group of metrics was not computed (listed in the report's ``skipped``)."""

    reason: str


@dataclass
class FrameMetrics:
    """Table III (detection, intra-session association) and the MOT metrics, from the 2D masks."""

    frames: dict
    matches: list
    detection: object
    association: object
    mot: object


def evaluate_frames(cur: Session, ecfg) -> FrameMetrics | Skipped:
    """Table III and the MOT metrics of the current session's frames."""
    if cur.frames is None:
        return Skipped(cur.skipped["2d"])
    fs = cur.frames
    frames = {"evaluated": len(fs), "first": fs.stems[0], "last": fs.stems[-1],
              "missing_pred_masks": len(fs.missing_pred), "not_evaluated": fs.not_evaluated,
              "image_size": [int(fs.shape[1]), int(fs.shape[0])],
              "ignored_gt_fruits": len(cur.ignored_gt_ids),
              "ignored_gt_instances": int(sum(f.ignored_gt for f in fs.frames)),
              "ignored_predictions": int(sum(f.ignored_pred for f in fs.frames))}
    matches = det.match_frames(fs.frames, ecfg.duplicate_predictions)
    return FrameMetrics(frames, matches, det.evaluate_detection(matches), det.evaluate_intra_association(matches),
                        mot_mod.evaluate_mot(fs.frames, ecfg.mot_similarity, ecfg.mot_threshold))


def evaluate_inter_session(cur: Session, ref: Optional[Session], matches, ecfg):
    """Table IV: the current session's predicted ids against the ids the reference run gave the same GT fruits."""
    if ref is None:
        return Skipped("no reference pair (--ref-gt/--ref-pred)")
    if cur.frames is None or ref.frames is None:
        return Skipped("no 2D masks for the reference session: " + ref.skipped.get("2d", "")
                       if ref.frames is None else "no 2D masks for the current session")
    ref_matches = det.match_frames(ref.frames.frames, ecfg.duplicate_predictions)
    mapping = det.gt_to_pred_mapping(ref_matches)
    return det.evaluate_inter_association(matches, mapping)


def map_alignment(cur: Session, ref: Session, ecfg) -> tuple[Optional[np.ndarray], Optional[np.ndarray], str]:
    """The transforms of the current and the reference map into the GT world, and how they were found."""
    if not ecfg.align_maps_first_pose:
        return None, None, "none"
    # An associate run lives in its reference run's frame: the reference's transform for both maps (then from the
    # reference's GT world to the current one when both give gt_T_scene_from_world), so the error of the run's
    # initial alignment is not absorbed.
    if cur.is_associate and (ref.T_gt_from_pred is not None or cur.T_gt_from_pred is not None):
        use_ref = ref.T_gt_from_pred is not None
        T_cur = T_ref = ref.T_gt_from_pred if use_ref else cur.T_gt_from_pred
        how = "first_pose_of_reference" if use_ref else "first_pose_of_current"
        if use_ref and ref.T_scene_from_world is not None and cur.T_scene_from_world is not None:
            T_cur = invert(cur.T_scene_from_world) @ ref.T_scene_from_world @ T_ref
            how += "+gt_T_scene_from_world"
        return T_cur, T_ref, how
    if ref.T_gt_from_pred is not None and cur.T_gt_from_pred is not None:
        return cur.T_gt_from_pred, ref.T_gt_from_pred, "first_pose_of_each_session"
    return None, None, "none (no gt_poses.txt)"


def evaluate_map(cur: Session, ref: Optional[Session], paths: tuple, ecfg):
    """Table I: fruit matching between the two sessions judged on the 3D maps. ``paths``: (gt, pred, ref_gt,
    ref_pred) as given, for the skip reason."""
    if ref is None:
        return Skipped("no reference pair (--ref-gt/--ref-pred)")
    gt, pred, ref_gt, ref_pred = paths
    missing = [f"{name}" for name, ok in (
        (f"{gt}/gt_map.ply", cur.gt_map is not None), (f"{pred}/map.npz", cur.output is not None),
        (f"{ref_gt}/gt_map.ply", ref.gt_map is not None), (f"{ref_pred}/map.npz", ref.output is not None)) if not ok]
    if missing:
        return Skipped("missing " + ", ".join(missing))
    T_cur, T_ref, how = map_alignment(cur, ref, ecfg)
    return map_level.evaluate_map_association(
        _spheres(cur.output.points, cur.output.labels, T_cur), map_level.instance_spheres(*cur.gt_map),
        _spheres(ref.output.points, ref.output.labels, T_ref), map_level.instance_spheres(*ref.gt_map),
        ecfg.sphere_iou_threshold, how)


def evaluate_count(cur: Session, matches, ecfg):
    """Predicted against GT number of fruits (from the masks or from fruits.csv and gt_fruits.csv)."""
    n_obs = cur.output.fruits.n_observations if cur.output is not None else None
    frames_list = cur.frames.frames if cur.frames is not None else None
    if (frames_list is None and cur.gt_fruits is None) or (frames_list is None and n_obs is None):
        return Skipped("needs GT masks or gt_fruits.csv, and predicted masks or fruits.csv")
    return counting_mod.evaluate_counting(frames_list, matches, n_obs, cur.gt_fruits, ecfg.min_observations)


def evaluate_poses(cur: Session, ecfg):
    """ATE and RPE of the run's poses against gt_poses.txt."""
    if cur.gt_poses is None:
        return Skipped(cur.skipped["trajectory"])
    return evaluate_trajectory(cur.gt_poses, cur.pred_poses, ecfg.rpe_segment_lengths_m, ecfg.rpe_step_frames)


def evaluate_runtime(cur: Session):
    """Table II's runtime, from the run's summary.json."""
    runtime = runtime_from_summary(cur.summary)
    return Skipped("no summary.json in the prediction folder") if runtime is None else runtime


def _record(report: EvalReport, key: str, outcome) -> None:
    if isinstance(outcome, Skipped):
        report.skipped[key] = outcome.reason
    else:
        setattr(report, key, outcome)


def _write(report: EvalReport, cur: Session, ecfg, out: Path, overwrite: bool) -> None:
    """metrics.json, metrics.md and the MOTChallenge files (with TrackEval's cross-check) into ``out``, atomically."""
    from ..io import atomic_output_dir

    with atomic_output_dir(out, overwrite=overwrite) as stage:
        if cur.frames is not None:
            fs = cur.frames
            fps = float(report.runtime.fps) if report.runtime and report.runtime.fps else 0.0
            files = mot_mod.write_motchallenge(fs.frames, stage / "mot", report.sequence,
                                               (fs.shape[1], fs.shape[0]), fps)
            if ecfg.trackeval_crosscheck:
                report.mot = dataclasses.replace(report.mot, trackeval=_crosscheck(files, report.mot))
        report.out = out
        write_report_files(report, stage)


def run_eval(gt: Path, pred: Path, cfg, ref_gt: Optional[Path] = None, ref_pred: Optional[Path] = None,
             out: Optional[Path] = None, overwrite: bool = False) -> EvalReport:
    """Evaluate the run ``pred`` against the GT sequence ``gt`` (and the pair ``ref_gt``/``ref_pred``).

    Writes ``metrics.json``, ``metrics.md`` and ``mot/`` into ``out`` atomically. The default ``out`` is
    ``PRED/eval``, derived data that is replaced on every run; an explicit ``out`` that exists needs ``overwrite``.
    """
    ecfg = cfg.evaluation
    _check_config(ecfg)
    if (ref_gt is None) != (ref_pred is None):
        given = ref_gt if ref_gt is not None else ref_pred
        raise InputError(given, "the reference needs both --ref-gt (GT sequence) and --ref-pred (its run output)")
    gt, pred = Path(gt), Path(pred)
    from .video import is_track_video_output, run_track_video_eval

    given_out = out
    default_out = out is None
    out = pred / "eval" if default_out else Path(out)
    _check_locations(gt, pred, ref_gt, ref_pred, out, overwrite or default_out)
    if ref_gt is None and is_track_video_output(pred):  # colour-only run: boxes, count, Sim(3) ATE
        return run_track_video_eval(gt, pred, cfg, out=given_out, overwrite=overwrite)
    rows = list(ecfg.gt_rows)
    cur = load_session(gt, pred, rows)
    ref = load_session(Path(ref_gt), Path(ref_pred), rows) if ref_gt is not None else None

    report = EvalReport(gt=gt, pred=pred, sequence=gt.resolve().name, config=dataclasses.asdict(ecfg))
    report.skipped.update({k: v for k, v in cur.skipped.items() if k != "map_output"})
    if ref is not None:
        report.ref_gt, report.ref_pred, report.reference = Path(ref_gt), Path(ref_pred), Path(ref_gt).resolve().name

    frame_metrics = evaluate_frames(cur, ecfg)
    matches = None
    if isinstance(frame_metrics, Skipped):
        report.skipped["2d"] = frame_metrics.reason
    else:
        matches = frame_metrics.matches
        report.frames, report.detection = frame_metrics.frames, frame_metrics.detection
        report.association, report.mot = frame_metrics.association, frame_metrics.mot
    _record(report, "inter_association", evaluate_inter_session(cur, ref, matches, ecfg))
    _record(report, "map", evaluate_map(cur, ref, (gt, pred, ref_gt, ref_pred), ecfg))
    _record(report, "counting", evaluate_count(cur, matches, ecfg))
    _record(report, "trajectory", evaluate_poses(cur, ecfg))
    _record(report, "runtime", evaluate_runtime(cur))
    if all(getattr(report, k) is None for k in ("detection", "map", "counting", "trajectory")):
        raise InputError(gt, "nothing to evaluate: expected instances_masks/ (with PRED/masks/), gt_poses.txt, "
                             "gt_fruits.csv or gt_map.ply + gt_labels.txt (with a reference pair)")
    _write(report, cur, ecfg, out, overwrite or default_out)
    log.info("wrote %s", out)
    return report


def _crosscheck(files, ours) -> Optional[dict]:
    """TrackEval's figures on the exported files, with a warning when they disagree with ours (box IoU only)."""
    if ours.similarity != "box":
        log.warning("TrackEval cross-check skipped: it evaluates box IoU, this run uses %s IoU", ours.similarity)
        return None
    try:
        te = mot_mod.run_trackeval(files, ours.threshold)
    except ImportError:
        log.warning("TrackEval cross-check skipped: trackeval is not importable")
        return None
    except FruittrackError as e:
        log.warning("TrackEval cross-check failed: %s", e)
        return {"error": str(e)}
    pairs = {"HOTA": (float(np.mean(te["HOTA"]["HOTA"])), ours.hota.hota),
             "DetA": (float(np.mean(te["HOTA"]["DetA"])), ours.hota.deta),
             "AssA": (float(np.mean(te["HOTA"]["AssA"])), ours.hota.assa),
             "MOTA": (te["CLEAR"]["MOTA"], ours.clear.MOTA), "IDF1": (te["Identity"]["IDF1"], ours.identity.IDF1)}
    diff = {k: abs(a - b) for k, (a, b) in pairs.items()}
    bad = {k: v for k, v in diff.items() if v > 1e-6}
    if bad:
        log.warning("TrackEval disagrees with fruittrack's MOT metrics: %s", bad)
    return {"HOTA": pairs["HOTA"][0], "DetA": pairs["DetA"][0], "AssA": pairs["AssA"][0],
            "MOTA": pairs["MOTA"][0], "IDF1": pairs["IDF1"][0], "IDSW": te["CLEAR"]["IDSW"],
            "max_abs_difference": max(diff.values())}
