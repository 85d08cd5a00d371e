"""Metrics of plant-organ segmentation and tracking against per-point ground truth (pure functions).

- instance precision / recall at IoU >= 0.5 (each ground-truth leaf and each predicted organ is a point set; at
  IoU > 0.5 a match is necessarily one-to-one); ground-truth leaves with fewer than ``min_points`` points are
  not counted, and a prediction matching one of them is not a false positive;
- adjusted Rand index (Hubert & Arabie 1985) over all points (error class and ground-truth 0 included);
- temporal link accuracy: of the leaves matched (IoU >= 0.5) in two epochs, the share whose two organs carry the
  same id;
- organ-table errors: relative length and area errors of the matched, fully visible leaves;
- referencing errors: how far the survey positions' points land from their true place (Sec. 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class InstanceScores:
    precision: float
    recall: float
    true_positives: int
    predictions: int
    ground_truth: int
    matches: tuple  # ((gt_id, pred_id, iou), ...)

    def match_of(self) -> dict:
        return {g: p for g, p, _ in self.matches}


def _contingency(pred: np.ndarray, gt: np.ndarray):
    up, ip = np.unique(pred, return_inverse=True)
    ug, ig = np.unique(gt, return_inverse=True)
    m = np.zeros((len(ug), len(up)), np.int64)
    np.add.at(m, (ig.reshape(-1), ip.reshape(-1)), 1)
    return ug, up, m


def instance_scores(pred: np.ndarray, gt: np.ndarray, iou_threshold: float = 0.5,
                    min_points: int = 30) -> InstanceScores:
    """Instance precision and recall of ``pred`` (N,) organ ids (0 = none) against ``gt`` (N,) leaf ids (0 = none)."""
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must label the same points")
    ug, up, m = _contingency(pred, gt)
    size_g, size_p = m.sum(axis=1), m.sum(axis=0)
    inter = m.astype(np.float64)
    iou = inter / (size_g[:, None] + size_p[None, :] - inter)
    gi = np.flatnonzero(ug > 0)
    pj = np.flatnonzero(up > 0)
    counted_g = [i for i in gi if size_g[i] >= min_points]
    matches, ignored_pred = [], set()
    for i in gi:
        j_best = [j for j in pj if iou[i, j] >= iou_threshold]
        for j in j_best:  # at most one above 0.5
            if size_g[i] >= min_points:
                matches.append((int(ug[i]), int(up[j]), float(iou[i, j])))
            else:
                ignored_pred.add(j)
    n_pred = len([j for j in pj if j not in ignored_pred])
    tp = len(matches)
    return InstanceScores(tp / n_pred if n_pred else 1.0, tp / len(counted_g) if counted_g else 1.0, tp, n_pred,
                          len(counted_g), tuple(sorted(matches)))


def adjusted_rand_index(pred: np.ndarray, gt: np.ndarray) -> float:
    _, _, m = _contingency(np.asarray(pred), np.asarray(gt))

    def comb2(x):
        x = x.astype(np.float64)
        return x * (x - 1) / 2

    n = m.sum()
    sum_ij = comb2(m).sum()
    a, b = comb2(m.sum(axis=1)).sum(), comb2(m.sum(axis=0)).sum()
    expected = a * b / comb2(np.array(n))
    max_index = 0.5 * (a + b)
    if max_index == expected:
        return 1.0
    return float((sum_ij - expected) / (max_index - expected))


@dataclass(frozen=True)
class LinkScores:
    accuracy: float
    correct: int
    present: int  # leaves matched in both epochs


def link_accuracy(scores_a: InstanceScores, scores_b: InstanceScores) -> LinkScores:
    """Share of the leaves matched in both epochs whose organs carry the same id."""
    ma, mb = scores_a.match_of(), scores_b.match_of()
    common = sorted(set(ma) & set(mb))
    correct = sum(1 for g in common if ma[g] == mb[g])
    return LinkScores(correct / len(common) if common else 1.0, correct, len(common))


@dataclass(frozen=True)
class TableErrors:
    leaves: int
    length_rel_errors: tuple
    area_rel_errors: tuple
    width_rel_errors: tuple

    @property
    def max_length_error(self) -> float:
        return max(map(abs, self.length_rel_errors), default=0.0)

    @property
    def max_area_error(self) -> float:
        return max(map(abs, self.area_rel_errors), default=0.0)


def table_errors(scores: InstanceScores, organ_rows: dict, truth_rows: dict,
                 min_visible_fraction: float = 0.99) -> TableErrors:
    """Relative errors (measured / true - 1) of the matched leaves with visible_fraction >= the threshold.

    "Fully visible" (issue 18): every part of the blade hit, up to the 2000-sample estimate of visible_fraction.
    A hidden tip of 4 % of the blade already shortens a leaf by 16 % (simulated plant 2), so 0.9 is not "fully".

    ``organ_rows``: organ id -> {length_m, area_m2, width_m}; ``truth_rows``: leaf id -> the same plus
    visible_fraction.
    """
    le, ae, we = [], [], []
    for g, p, _ in scores.matches:
        t = truth_rows.get(g)
        o = organ_rows.get(p)
        if t is None or o is None or float(t["visible_fraction"]) < min_visible_fraction:
            continue
        le.append(float(o["length_m"]) / float(t["length_m"]) - 1)
        ae.append(float(o["area_m2"]) / float(t["area_m2"]) - 1)
        we.append(float(o["width_m"]) / float(t["width_m"]) - 1)
    return TableErrors(len(le), tuple(le), tuple(ae), tuple(we))


def evaluate_simulated(sim_root, organs_out, min_points: int = 30) -> dict:
    """All the above for ``simulate-plants`` ground truth against an ``organs`` output of its epochs."""
    import csv
    from pathlib import Path

    from ..outputs import read_labelled_ply

    sim_root, organs_out = Path(sim_root), Path(organs_out)
    rows = list(csv.DictReader((organs_out / "organs.csv").open()))
    per_epoch, scores = [], []
    k = 0
    while (organs_out / f"epoch_{k}.ply").is_file() and (sim_root / f"epoch_{k}").is_dir():
        _, _, pred = read_labelled_ply(organs_out / f"epoch_{k}.ply")
        gt = np.loadtxt(sim_root / f"epoch_{k}" / "gt_labels.txt", dtype=np.int64, ndmin=1)
        s = instance_scores(pred, gt, 0.5, min_points)
        truth = {int(r["id"]): r for r in csv.DictReader((sim_root / f"epoch_{k}" / "gt_leaves.csv").open())}
        organ_rows = {int(r["organ_id"]): r for r in rows if int(r["epoch"]) == k}
        te = table_errors(s, organ_rows, truth)
        per_epoch.append({"precision": s.precision, "recall": s.recall, "ari": adjusted_rand_index(pred, gt),
                          "leaves": s.ground_truth, "organs": s.predictions, "table_leaves": te.leaves,
                          "max_length_error": te.max_length_error, "max_area_error": te.max_area_error,
                          "length_errors": list(te.length_rel_errors), "area_errors": list(te.area_rel_errors)})
        scores.append(s)
        k += 1
    links = [link_accuracy(a, b) for a, b in zip(scores[:-1], scores[1:])]
    return {"epochs": per_epoch,
            "links": [{"accuracy": x.accuracy, "correct": x.correct, "present": x.present} for x in links],
            "referencing_mm": referencing_errors(sim_root, organs_out)}


def referencing_errors(sim_root, organs_out) -> list:
    """Per epoch and survey position, the mean distance (mm) between where the estimated poses put its leaf
    points and where they truly are (the plant frame of ``simulate-plants`` is epoch 0's frame: its position 0
    has the true a-priori pose). Empty for epochs given as single clouds."""
    import json
    from pathlib import Path

    from ..io import read_kitti_poses
    from ..organs.io import CLOUD_SUFFIXES, read_cloud

    sim_root, organs_out = Path(sim_root), Path(organs_out)
    report = json.loads((organs_out / "referencing.json").read_text())
    out = []
    for k, e in enumerate(report["epochs"]):
        if "T_epoch_from_scanner" not in e:
            out.append([])
            continue
        T_ref = np.array(e["temporal_icp"]["T_ref_from_epoch"]) if e.get("temporal_icp") else np.eye(4)
        scans = sorted(p for p in (sim_root / f"epoch_{k}" / "scans").iterdir() if p.suffix in CLOUD_SUFFIXES)
        gt = read_kitti_poses(sim_root / f"epoch_{k}" / "gt_poses.txt")
        labels = np.loadtxt(sim_root / f"epoch_{k}" / "gt_labels.txt", dtype=np.int64, ndmin=1)
        errs, start = [], 0
        for f, T_est, T_gt in zip(scans, e["T_epoch_from_scanner"], gt):
            p = read_cloud(f)
            leaf = labels[start:start + len(p)] > 0  # gt_labels follows the scans' order
            start += len(p)
            p = p[leaf]
            T = T_ref @ np.array(T_est)
            d = (p @ T[:3, :3].T + T[:3, 3]) - (p @ np.array(T_gt)[:3, :3].T + np.array(T_gt)[:3, 3])
            errs.append(1000.0 * float(np.linalg.norm(d, axis=1).mean()))
        out.append(errs)
    return out
