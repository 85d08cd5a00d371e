"""HOTA, CLEAR-MOT and Identity metrics on per-frame instances, computed as TrackEval 1.3.0 computes them
(``trackeval/metrics/{hota,clear,identity}.py``), plus the MOTChallenge export and a
runner of TrackEval itself on the exported files.

The implementation is our own numpy/scipy code but follows TrackEval step by step, including its order of
operations, its eps guards and its Hungarian score matrices, so that the figures agree to rounding. Per frame the GT
and predicted instances are ordered by ascending id, which is also the row order of the exported files, so ties of
the assignment resolve as they do in TrackEval. Ids are relabelled to ``0..n-1`` in ascending order, as TrackEval's
preprocessing does. For one sequence the final fields are computed from the summed counts, as TrackEval's
``COMBINED_SEQ`` does (for an empty GT or tracker, the early-return values of ``eval_sequence`` differ from
``COMBINED_SEQ`` in a few ratio fields, e.g. ``MLR``; we follow ``COMBINED_SEQ``).

TrackEval behaviours kept on purpose: a frame with GT but no prediction at all is skipped by CLEAR's matching, so
it neither breaks a track (no Frag) nor clears the continuity bonus of the previous frame; MT needs a tracked ratio
> 0.8 (py-motmetrics uses >= 0.8).

Similarity: ``"box"`` = IoU of the masks' bounding boxes (TrackEval's ``MotChallenge2DBox``), ``"mask"`` = mask IoU.

Why one long module: the three metric families share TrackEval's matching step and are kept side by side so that
each stays comparable, line by line, with TrackEval's own code.
"""

from __future__ import annotations

import contextlib
import io
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..errors import FruittrackError
from .frames import FrameInstances

log = logging.getLogger(__name__)

ALPHAS = np.arange(0.05, 0.99, 0.05)  # TrackEval's 19 HOTA thresholds 0.05 .. 0.95
_EPS = np.finfo("float").eps
Similarity = Literal["box", "mask"]


@dataclass(frozen=True)
class MotData:
    """A sequence in TrackEval's preprocessed form: contiguous ids and a similarity matrix per frame."""

    gt_ids: list  # per frame (G_t,) int, in 0..num_gt_ids-1
    tracker_ids: list  # per frame (P_t,)
    similarity: list  # per frame (G_t, P_t)
    num_gt_ids: int
    num_tracker_ids: int
    gt_id_values: np.ndarray  # original GT id of each contiguous id
    tracker_id_values: np.ndarray

    @property
    def num_timesteps(self) -> int:
        return len(self.gt_ids)

    @property
    def num_gt_dets(self) -> int:
        return int(sum(len(g) for g in self.gt_ids))

    @property
    def num_tracker_dets(self) -> int:
        return int(sum(len(t) for t in self.tracker_ids))

    def to_trackeval(self) -> dict:
        """The ``data`` dict of TrackEval's ``metric.eval_sequence``."""
        return {"num_timesteps": self.num_timesteps, "num_gt_ids": self.num_gt_ids,
                "num_tracker_ids": self.num_tracker_ids, "num_gt_dets": self.num_gt_dets,
                "num_tracker_dets": self.num_tracker_dets, "gt_ids": list(self.gt_ids),
                "tracker_ids": list(self.tracker_ids), "similarity_scores": list(self.similarity)}


def mot_data(frames: Sequence[FrameInstances], similarity: Similarity = "box") -> MotData:
    if similarity not in ("box", "mask"):
        raise ValueError(f"similarity must be 'box' or 'mask', got {similarity!r}")
    return mot_data_from_arrays([f.gt_ids for f in frames], [f.pred_ids for f in frames],
                                [f.box_iou() if similarity == "box" else f.mask_iou() for f in frames])


def mot_data_from_arrays(gt_ids: Sequence[np.ndarray], tracker_ids: Sequence[np.ndarray],
                         similarity: Sequence[np.ndarray]) -> MotData:
    """Relabel arbitrary per-frame ids (unique within a frame) to contiguous ones, in ascending order."""
    gt_ids = [np.asarray(g, np.int64).reshape(-1) for g in gt_ids]
    tracker_ids = [np.asarray(t, np.int64).reshape(-1) for t in tracker_ids]
    for name, seq in (("GT", gt_ids), ("tracker", tracker_ids)):
        for t, ids in enumerate(seq):
            if len(np.unique(ids)) != len(ids):
                raise ValueError(f"{name} ids repeat within frame {t}")
    gvals = np.unique(np.concatenate(gt_ids)) if gt_ids else np.zeros(0, np.int64)
    tvals = np.unique(np.concatenate(tracker_ids)) if tracker_ids else np.zeros(0, np.int64)
    sims = []
    for g, t, s in zip(gt_ids, tracker_ids, similarity):
        s = np.asarray(s, np.float64).reshape(len(g), len(t))
        sims.append(s)
    return MotData([np.searchsorted(gvals, g) for g in gt_ids], [np.searchsorted(tvals, t) for t in tracker_ids],
                   sims, len(gvals), len(tvals), gvals, tvals)


# --------------------------------------------------------------------------------------------- HOTA


@dataclass(frozen=True)
class HotaResult:
    """Arrays over the 19 alphas; the scalar properties are their means (TrackEval's reported numbers)."""

    alphas: np.ndarray
    HOTA: np.ndarray
    DetA: np.ndarray
    AssA: np.ndarray
    DetRe: np.ndarray
    DetPr: np.ndarray
    AssRe: np.ndarray
    AssPr: np.ndarray
    LocA: np.ndarray
    OWTA: np.ndarray
    TP: np.ndarray
    FN: np.ndarray
    FP: np.ndarray

    @property
    def hota(self) -> float:
        return float(np.mean(self.HOTA))

    @property
    def deta(self) -> float:
        return float(np.mean(self.DetA))

    @property
    def assa(self) -> float:
        return float(np.mean(self.AssA))

    @property
    def loca(self) -> float:
        return float(np.mean(self.LocA))

    def to_dict(self) -> dict:
        means = {k: float(np.mean(getattr(self, k))) for k in
                 ("HOTA", "DetA", "AssA", "DetRe", "DetPr", "AssRe", "AssPr", "LocA", "OWTA")}
        extra = {"HOTA(0)": float(self.HOTA[0]), "LocA(0)": float(self.LocA[0]),
                 "HOTALocA(0)": float(self.HOTA[0] * self.LocA[0])}
        per_alpha = {k: [float(v) for v in getattr(self, k)] for k in
                     ("HOTA", "DetA", "AssA", "DetRe", "DetPr", "AssRe", "AssPr", "LocA", "OWTA", "TP", "FN", "FP")}
        return {**means, **extra, "alphas": [round(float(a), 2) for a in self.alphas], "per_alpha": per_alpha}


def hota(data: MotData) -> HotaResult:
    na = len(ALPHAS)
    tp, fn, fp, loc = np.zeros(na), np.zeros(na), np.zeros(na), np.zeros(na)
    ass_a, ass_re, ass_pr = np.zeros(na), np.zeros(na), np.zeros(na)
    if data.num_tracker_dets == 0 or data.num_gt_dets == 0:
        fn[:] = data.num_gt_dets if data.num_tracker_dets == 0 else 0
        fp[:] = data.num_tracker_dets if data.num_tracker_dets and data.num_gt_dets == 0 else 0
        return _hota_final(tp, fn, fp, ass_a, ass_re, ass_pr, np.ones(na))

    G, K = data.num_gt_ids, data.num_tracker_ids
    # Global alignment: per frame a soft Jaccard of each pair, accumulated over the sequence.
    potential = np.zeros((G, K))
    gt_count = np.zeros((G, 1))
    trk_count = np.zeros((1, K))
    for g, t, s in zip(data.gt_ids, data.tracker_ids, data.similarity):
        denom = s.sum(0)[np.newaxis, :] + s.sum(1)[:, np.newaxis] - s
        soft = np.zeros_like(s)
        ok = denom > 0 + _EPS
        soft[ok] = s[ok] / denom[ok]
        potential[g[:, np.newaxis], t[np.newaxis, :]] += soft
        gt_count[g] += 1
        trk_count[0, t] += 1
    alignment = potential / (gt_count + trk_count - potential)

    matches = [np.zeros((G, K)) for _ in range(na)]
    for g, t, s in zip(data.gt_ids, data.tracker_ids, data.similarity):
        if len(g) == 0:
            fp += len(t)
            continue
        if len(t) == 0:
            fn += len(g)
            continue
        score = alignment[g[:, np.newaxis], t[np.newaxis, :]] * s
        rows, cols = linear_sum_assignment(-score)
        for a, alpha in enumerate(ALPHAS):
            keep = s[rows, cols] >= alpha - _EPS
            r, c = rows[keep], cols[keep]
            n = len(r)
            tp[a] += n
            fn[a] += len(g) - n
            fp[a] += len(t) - n
            if n > 0:
                loc[a] += sum(s[r, c])
                matches[a][g[r], t[c]] += 1

    for a in range(na):
        m = matches[a]
        ass_a[a] = np.sum(m * (m / np.maximum(1, gt_count + trk_count - m))) / np.maximum(1, tp[a])
        ass_re[a] = np.sum(m * (m / np.maximum(1, gt_count))) / np.maximum(1, tp[a])
        ass_pr[a] = np.sum(m * (m / np.maximum(1, trk_count))) / np.maximum(1, tp[a])
    loca = np.maximum(1e-10, loc) / np.maximum(1e-10, tp)
    return _hota_final(tp, fn, fp, ass_a, ass_re, ass_pr, loca)


def _hota_final(tp, fn, fp, ass_a, ass_re, ass_pr, loca) -> HotaResult:
    det_re = tp / np.maximum(1, tp + fn)
    det_pr = tp / np.maximum(1, tp + fp)
    det_a = tp / np.maximum(1, tp + fn + fp)
    return HotaResult(ALPHAS.copy(), np.sqrt(det_a * ass_a), det_a, ass_a, det_re, det_pr, ass_re, ass_pr, loca,
                      np.sqrt(det_re * ass_a), tp, fn, fp)


# --------------------------------------------------------------------------------------------- CLEAR


@dataclass(frozen=True)
class ClearResult:
    TP: int
    FN: int
    FP: int
    IDSW: int
    MT: int
    PT: int
    ML: int
    Frag: int
    frames: int
    MOTP_sum: float

    @property
    def gt_dets(self) -> int:
        return self.TP + self.FN

    @property
    def MOTA(self) -> float:
        return (self.TP - self.FP - self.IDSW) / max(1.0, self.TP + self.FN)

    @property
    def MOTP(self) -> float:
        return self.MOTP_sum / max(1.0, self.TP)

    @property
    def MODA(self) -> float:
        return (self.TP - self.FP) / max(1.0, self.TP + self.FN)

    @property
    def sMOTA(self) -> float:
        return (self.MOTP_sum - self.FP - self.IDSW) / max(1.0, self.TP + self.FN)

    @property
    def recall(self) -> float:
        return self.TP / max(1.0, self.TP + self.FN)

    @property
    def precision(self) -> float:
        return self.TP / max(1.0, self.TP + self.FP)

    @property
    def F1(self) -> float:
        return self.TP / max(1.0, self.TP + 0.5 * self.FN + 0.5 * self.FP)

    @property
    def MOTAL(self) -> float:
        log_idsw = np.log10(self.IDSW) if self.IDSW > 0 else self.IDSW
        return float((self.TP - self.FP - log_idsw) / max(1.0, self.TP + self.FN))

    def to_dict(self) -> dict:
        n_ids = max(1.0, self.MT + self.PT + self.ML)
        return {"MOTA": self.MOTA, "MOTP": self.MOTP, "MODA": self.MODA, "sMOTA": self.sMOTA, "MOTAL": self.MOTAL,
                "CLR_Re": self.recall, "CLR_Pr": self.precision, "CLR_F1": self.F1, "CLR_TP": self.TP,
                "CLR_FN": self.FN, "CLR_FP": self.FP, "IDSW": self.IDSW, "MT": self.MT, "PT": self.PT,
                "ML": self.ML, "MTR": self.MT / n_ids, "PTR": self.PT / n_ids, "MLR": self.ML / n_ids,
                "Frag": self.Frag, "CLR_Frames": self.frames, "FP_per_frame": self.FP / max(1.0, self.frames)}


def clear(data: MotData, threshold: float = 0.5) -> ClearResult:
    G = data.num_gt_ids
    if data.num_tracker_dets == 0:
        return ClearResult(0, data.num_gt_dets, 0, 0, 0, 0, G, 0, data.num_timesteps, 0.0)
    if data.num_gt_dets == 0:
        return ClearResult(0, 0, data.num_tracker_dets, 0, 0, 0, 0, 0, data.num_timesteps, 0.0)
    tp = fn = fp = idsw = 0
    motp_sum = 0.0
    gt_count, gt_matched, gt_frag = np.zeros(G), np.zeros(G), np.zeros(G)
    last_trk = np.full(G, np.nan)  # last tracker id matched to each GT, any number of frames ago (IDSW)
    prev_trk = np.full(G, np.nan)  # tracker id matched in the previous frame only (continuity bonus)
    for g, t, s in zip(data.gt_ids, data.tracker_ids, data.similarity):
        if len(g) == 0:
            fp += len(t)
            continue
        if len(t) == 0:
            fn += len(g)
            gt_count[g] += 1
            continue
        score = 1000 * (t[np.newaxis, :] == prev_trk[g[:, np.newaxis]]) + s
        score[s < threshold - _EPS] = 0
        rows, cols = linear_sum_assignment(-score)
        keep = score[rows, cols] > 0 + _EPS
        rows, cols = rows[keep], cols[keep]
        mg, mt = g[rows], t[cols]
        before = last_trk[mg]
        idsw += int(np.sum(~np.isnan(before) & (mt != before)))
        gt_count[g] += 1
        gt_matched[mg] += 1
        was_untracked = np.isnan(prev_trk)
        last_trk[mg] = mt
        prev_trk[:] = np.nan
        prev_trk[mg] = mt
        gt_frag += was_untracked & ~np.isnan(prev_trk)
        tp += len(mg)
        fn += len(g) - len(mg)
        fp += len(t) - len(mg)
        if len(mg):
            motp_sum += sum(s[rows, cols])
    ratio = gt_matched[gt_count > 0] / gt_count[gt_count > 0]
    mt_ = int(np.sum(ratio > 0.8))
    pt_ = int(np.sum(ratio >= 0.2)) - mt_
    ml_ = G - mt_ - pt_
    frag = int(np.sum(gt_frag[gt_frag > 0] - 1))
    return ClearResult(tp, fn, fp, idsw, mt_, pt_, ml_, frag, data.num_timesteps, float(motp_sum))


# --------------------------------------------------------------------------------------------- Identity


@dataclass(frozen=True)
class IdentityResult:
    IDTP: int
    IDFN: int
    IDFP: int

    @property
    def IDR(self) -> float:
        return self.IDTP / max(1.0, self.IDTP + self.IDFN)

    @property
    def IDP(self) -> float:
        return self.IDTP / max(1.0, self.IDTP + self.IDFP)

    @property
    def IDF1(self) -> float:
        return self.IDTP / max(1.0, self.IDTP + 0.5 * self.IDFP + 0.5 * self.IDFN)

    def to_dict(self) -> dict:
        return {"IDF1": self.IDF1, "IDR": self.IDR, "IDP": self.IDP, "IDTP": self.IDTP, "IDFN": self.IDFN,
                "IDFP": self.IDFP}


def identity(data: MotData, threshold: float = 0.5) -> IdentityResult:
    if data.num_tracker_dets == 0:
        return IdentityResult(0, data.num_gt_dets, 0)
    if data.num_gt_dets == 0:
        return IdentityResult(0, 0, data.num_tracker_dets)
    G, K = data.num_gt_ids, data.num_tracker_ids
    potential = np.zeros((G, K))
    gt_count, trk_count = np.zeros(G), np.zeros(K)
    for g, t, s in zip(data.gt_ids, data.tracker_ids, data.similarity):
        ig, it = np.nonzero(s >= threshold)
        potential[g[ig], t[it]] += 1
        gt_count[g] += 1
        trk_count[t] += 1
    # Square (G+K) problem: GT rows may stay unmatched (cost: all their dets are IDFN), tracker columns likewise.
    fp_mat = np.zeros((G + K, G + K))
    fn_mat = np.zeros((G + K, G + K))
    fp_mat[G:, :K] = 1e10
    fn_mat[:G, K:] = 1e10
    for i in range(G):
        fn_mat[i, :K] = gt_count[i]
        fn_mat[i, K + i] = gt_count[i]
    for j in range(K):
        fp_mat[:G, j] = trk_count[j]
        fp_mat[j + G, j] = trk_count[j]
    fn_mat[:G, :K] -= potential
    fp_mat[:G, :K] -= potential
    rows, cols = linear_sum_assignment(fn_mat + fp_mat)
    idfn = int(fn_mat[rows, cols].sum().astype(int))
    idfp = int(fp_mat[rows, cols].sum().astype(int))
    return IdentityResult(int((gt_count.sum() - idfn).astype(int)), idfn, idfp)


@dataclass(frozen=True)
class MotResult:
    similarity: str
    threshold: float
    hota: HotaResult
    clear: ClearResult
    identity: IdentityResult
    gt_ids: int
    tracker_ids: int
    gt_dets: int
    tracker_dets: int
    trackeval: Optional[dict] = None  # TrackEval's own figures on the exported files (cross-check), if run

    def to_dict(self) -> dict:
        return {"similarity": self.similarity, "threshold": self.threshold, "gt_ids": self.gt_ids,
                "tracker_ids": self.tracker_ids, "gt_dets": self.gt_dets, "tracker_dets": self.tracker_dets,
                "hota": self.hota.to_dict(), "clear": self.clear.to_dict(), "identity": self.identity.to_dict(),
                "trackeval": self.trackeval}


def evaluate_mot(frames: Sequence[FrameInstances], similarity: Similarity = "box", threshold: float = 0.5) -> MotResult:
    data = mot_data(frames, similarity)
    return MotResult(similarity, float(threshold), hota(data), clear(data, threshold), identity(data, threshold),
                     data.num_gt_ids, data.num_tracker_ids, data.num_gt_dets, data.num_tracker_dets)


# --------------------------------------------------------------------------------------------- MOTChallenge files


BENCHMARK, SPLIT, TRACKER = "FRUIT", "train", "fruittrack"


@dataclass(frozen=True)
class MotChallengeFiles:
    """The TrackEval default layout (``SKIP_SPLIT_FOL=False``) under ``root``."""

    root: Path
    seq: str
    gt_folder: Path  # <root>/gt          (GT_FOLDER)
    trackers_folder: Path  # <root>/trackers   (TRACKERS_FOLDER)
    gt_file: Path  # <root>/gt/FRUIT-train/<seq>/gt/gt.txt
    tracker_file: Path  # <root>/trackers/FRUIT-train/fruittrack/data/<seq>.txt
    num_frames: int


def sequence_name(name: str) -> str:
    clean = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._")
    return clean or "seq"


def motchallenge_rows(frames: Sequence[FrameInstances], gt: bool) -> str:
    """MOTChallenge text, 1-based frames (index in the evaluated sequence) and 1-based pixel boxes
    ``bb_left = x_min + 1``. GT rows: ``frame,id,left,top,w,h,1,1,1`` (flag, class, visibility); tracker rows:
    ``frame,id,left,top,w,h,1,-1,-1,-1`` (conf, x, y, z). Rows ascend by frame, then id."""
    lines = []
    for t, f in enumerate(frames, start=1):
        ids, boxes = (f.gt_ids, f.gt_boxes) if gt else (f.pred_ids, f.pred_boxes)
        for i, b in zip(ids.tolist(), boxes):
            x, y, w, h = (int(round(v)) for v in b)
            tail = "1,1,1" if gt else "1,-1,-1,-1"
            lines.append(f"{t},{i},{x + 1},{y + 1},{w},{h},{tail}\n")
    return "".join(lines)


def write_motchallenge(frames: Sequence[FrameInstances], root: Path, seq: str, image_size: tuple = (0, 0),
                       frame_rate: float = 0.0) -> MotChallengeFiles:
    """Write GT and tracker files, ``seqinfo.ini`` and the seqmap so that stock TrackEval runs on ``root``::

        python scripts/run_mot_challenge.py --GT_FOLDER <root>/gt --TRACKERS_FOLDER <root>/trackers \\
            --BENCHMARK FRUIT --SPLIT_TO_EVAL train --DO_PREPROC False
    """
    root = Path(root)
    seq = sequence_name(seq)
    split = f"{BENCHMARK}-{SPLIT}"
    seq_dir = root / "gt" / split / seq
    (seq_dir / "gt").mkdir(parents=True, exist_ok=True)
    gt_file = seq_dir / "gt" / "gt.txt"
    gt_file.write_text(motchallenge_rows(frames, gt=True))
    width, height = image_size
    (seq_dir / "seqinfo.ini").write_text(
        f"[Sequence]\nname={seq}\nimDir=img1\nframeRate={frame_rate:g}\nseqLength={len(frames)}\n"
        f"imWidth={int(width)}\nimHeight={int(height)}\nimExt=.png\n")
    (root / "gt" / "seqmaps").mkdir(parents=True, exist_ok=True)
    (root / "gt" / "seqmaps" / f"{split}.txt").write_text(f"name\n{seq}\n")
    trk_dir = root / "trackers" / split / TRACKER / "data"
    trk_dir.mkdir(parents=True, exist_ok=True)
    trk_file = trk_dir / f"{seq}.txt"
    trk_file.write_text(motchallenge_rows(frames, gt=False))
    (root / "README.txt").write_text(
        "MOTChallenge files written by 'fruittrack eval' (frames are 1-based indices of the evaluated frames,\n"
        "boxes are the bounding boxes of the instance masks in 1-based pixels). To evaluate with TrackEval:\n\n"
        "  python scripts/run_mot_challenge.py --GT_FOLDER gt --TRACKERS_FOLDER trackers \\\n"
        "      --BENCHMARK FRUIT --SPLIT_TO_EVAL train --DO_PREPROC False\n")
    return MotChallengeFiles(root, seq, root / "gt", root / "trackers", gt_file, trk_file, len(frames))


def trackeval_available() -> bool:
    try:
        _import_trackeval()
    except ImportError:
        return False
    return True


def _import_trackeval():
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):  # trackeval prints about optional datasets on import
        import trackeval
    if buf.getvalue().strip():
        log.debug("trackeval import: %s", buf.getvalue().strip())
    return trackeval


def run_trackeval(files: MotChallengeFiles, threshold: float = 0.5) -> dict:
    """Run TrackEval's HOTA, CLEAR and Identity on files of :func:`write_motchallenge` through its Python API.

    Returns ``{"HOTA": {field: value or per-alpha list}, "CLEAR": {...}, "Identity": {...}}`` of ``COMBINED_SEQ``.
    Raises ImportError when trackeval is missing, FruittrackError when it fails.
    """
    te = _import_trackeval()
    ev_cfg = {**te.Evaluator.get_default_eval_config(), "USE_PARALLEL": False, "PRINT_CONFIG": False,
              "PRINT_RESULTS": False, "TIME_PROGRESS": False, "PLOT_CURVES": False, "LOG_ON_ERROR": None,
              "OUTPUT_SUMMARY": False, "OUTPUT_DETAILED": False, "BREAK_ON_ERROR": True}
    ds_cfg = {**te.datasets.MotChallenge2DBox.get_default_dataset_config(),
              "GT_FOLDER": str(files.gt_folder), "TRACKERS_FOLDER": str(files.trackers_folder),
              "BENCHMARK": BENCHMARK, "SPLIT_TO_EVAL": SPLIT, "TRACKERS_TO_EVAL": [TRACKER],
              "DO_PREPROC": False, "PRINT_CONFIG": False}
    met_cfg = {"THRESHOLD": float(threshold), "PRINT_CONFIG": False}
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            res, _ = te.Evaluator(ev_cfg).evaluate(
                [te.datasets.MotChallenge2DBox(ds_cfg)],
                [te.metrics.HOTA(met_cfg), te.metrics.CLEAR(met_cfg), te.metrics.Identity(met_cfg)])
        r = res["MotChallenge2DBox"][TRACKER]["COMBINED_SEQ"]["pedestrian"]
    except Exception as e:  # noqa: BLE001 - third-party code: report whatever it raised
        raise FruittrackError(f"{files.root}: TrackEval failed: {type(e).__name__}: {e}") from None
    finally:
        if buf.getvalue().strip():
            log.debug("trackeval: %s", buf.getvalue().strip())

    def plain(v):
        if isinstance(v, np.ndarray):
            return [float(x) for x in v]
        if isinstance(v, (np.floating, np.integer)):
            return float(v)
        return v

    return {m: {k: plain(v) for k, v in r[m].items()} for m in ("HOTA", "CLEAR", "Identity")}
