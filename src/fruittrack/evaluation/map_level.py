"""Lobefaro et al. 2025, Table I: fruit matching between two sessions judged on the 3D maps.

Each instance of a map (label != 0) becomes a sphere: centre = mean of its points, radius = largest distance of a
point from the centre. For every GT sphere the predicted sphere of highest analytic sphere-sphere IoU (lens volume)
is taken; IoU > threshold (0.25, Sec. IV-B) makes ``pred2gt[pred] = gt``. When two GT spheres pick the same
prediction the one of higher IoU keeps it (the authors' code overwrites with whichever GT comes last). This is done for
the current and for the reference map, then each current (pred, gt) pair is classified:

=====================================  ============================
pred not in ref, gt not in ref          TN (a correctly new fruit)
pred not in ref, gt in ref              FN
pred in ref, same gt                    TPM
pred in ref, other gt, gt in ref        WPM (wrong match)
pred in ref, gt not in ref              FP
=====================================  ============================

("in ref" = a key, respectively a value, of the reference's ``pred2gt``.)

Accuracy follows the paper's Eq. (1), ``(TP + TN) / (TP + FP + FN)`` with TP = TPM and FP = FP + WPM (a wrong match
is a false association). The authors' code divides by the number of pairs instead; that figure is reported as
``accuracy_total``. Eq. (1) is not bounded by 1 (many TN, few errors). Precision = TPM/(TPM+FP+WPM),
recall = TPM/(TPM+FN), F1 their harmonic mean.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class Spheres:
    ids: np.ndarray  # (K,)
    centers: np.ndarray  # (K,3)
    radii: np.ndarray  # (K,)
    n_points: np.ndarray  # (K,)

    def __len__(self) -> int:
        return len(self.ids)


def instance_spheres(points: np.ndarray, labels: np.ndarray) -> Spheres:
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    labels = np.asarray(labels).reshape(-1)
    if len(points) != len(labels):
        raise ValueError(f"{len(points)} points but {len(labels)} labels")
    sel = labels != 0
    pts, lab = points[sel], labels[sel].astype(np.int64)
    if len(lab) == 0:
        return Spheres(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64))
    ids, inv, counts = np.unique(lab, return_inverse=True, return_counts=True)
    centers = np.stack([np.bincount(inv, weights=pts[:, k], minlength=len(ids)) for k in range(3)], 1) / counts[:, None]
    dist = np.linalg.norm(pts - centers[inv], axis=1)
    radii = np.zeros(len(ids))
    np.maximum.at(radii, inv, dist)
    return Spheres(ids, centers, radii, counts)


def sphere_iou(c1: np.ndarray, r1: np.ndarray, c2: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """(N,M) volume IoU of spheres (c1 (N,3), r1 (N,)) and (c2 (M,3), r2 (M,)); 0 where the union is empty."""
    c1, c2 = np.asarray(c1, float).reshape(-1, 3), np.asarray(c2, float).reshape(-1, 3)
    r1, r2 = np.asarray(r1, float).reshape(-1, 1), np.asarray(r2, float).reshape(1, -1)
    d = np.linalg.norm(c1[:, None, :] - c2[None, :, :], axis=2)
    v1, v2 = 4.0 / 3.0 * np.pi * r1**3, 4.0 / 3.0 * np.pi * r2**3
    rs, rd = r1 + r2, np.abs(r1 - r2)
    inter = np.zeros_like(d)
    inside = d <= rd
    inter = np.where(inside, np.minimum(v1, v2), inter)
    lens = (d < rs) & ~inside
    with np.errstate(divide="ignore", invalid="ignore"):
        lens_v = np.pi * (rs - d) ** 2 * (d**2 + 2 * d * rs - 3 * rd**2) / (12 * d)
    inter = np.where(lens, lens_v, inter)
    union = v1 + v2 - inter
    out = np.zeros_like(d)
    ok = union > 0
    out[ok] = inter[ok] / union[ok]
    return out


def associate_spheres(pred: Spheres, gt: Spheres, threshold: float = 0.25) -> dict[int, int]:
    """``pred2gt``: for each GT sphere its best predicted sphere when their IoU exceeds ``threshold``."""
    if len(pred) == 0 or len(gt) == 0:
        return {}
    iou = sphere_iou(pred.centers, pred.radii, gt.centers, gt.radii)  # (P,G)
    best: dict[int, tuple[float, int]] = {}
    for j in range(len(gt)):
        i = int(np.argmax(iou[:, j]))
        v = float(iou[i, j])
        if v > threshold and (i not in best or v > best[i][0]):
            best[i] = (v, j)
    return {int(pred.ids[i]): int(gt.ids[j]) for i, (_, j) in sorted(best.items())}


@dataclass(frozen=True)
class MapAssociationResult:
    tpm: int
    wpm: int
    tn: int
    fn: int
    fp: int
    pred_instances: int
    gt_instances: int
    ref_pred_instances: int
    ref_gt_instances: int
    matched: int  # current (pred, gt) pairs
    ref_matched: int
    alignment: str  # how the predicted maps were put in the GT frame

    @property
    def total(self) -> int:
        return self.tpm + self.wpm + self.tn + self.fn + self.fp

    @property
    def accuracy(self) -> Optional[float]:
        """Paper Eq. (1): (TP+TN)/(TP+FP+FN), TP = TPM, FP = FP+WPM."""
        den = self.tpm + self.fp + self.wpm + self.fn
        return (self.tpm + self.tn) / den if den else None

    @property
    def accuracy_total(self) -> Optional[float]:
        """The authors' code's accuracy: (TPM+TN)/all pairs."""
        return (self.tpm + self.tn) / self.total if self.total else None

    @property
    def precision(self) -> Optional[float]:
        den = self.tpm + self.fp + self.wpm
        return self.tpm / den if den else None

    @property
    def recall(self) -> Optional[float]:
        den = self.tpm + self.fn
        return self.tpm / den if den else None

    @property
    def f1(self) -> Optional[float]:
        p, r = self.precision, self.recall
        if p is None or r is None:
            return None
        return 2 * p * r / (p + r) if p + r > 0 else 0.0

    def to_dict(self) -> dict:
        return {"tpm": self.tpm, "wpm": self.wpm, "tn": self.tn, "fn": self.fn, "fp": self.fp, "total": self.total,
                "accuracy": self.accuracy, "accuracy_total": self.accuracy_total, "precision": self.precision,
                "recall": self.recall, "f1": self.f1, "pred_instances": self.pred_instances,
                "gt_instances": self.gt_instances, "ref_pred_instances": self.ref_pred_instances,
                "ref_gt_instances": self.ref_gt_instances, "matched": self.matched, "ref_matched": self.ref_matched,
                "alignment": self.alignment}


def classify_map_associations(pred2gt: dict[int, int], ref_pred2gt: dict[int, int]) -> dict[str, int]:
    ref_gts = set(ref_pred2gt.values())
    out = {"tpm": 0, "wpm": 0, "tn": 0, "fn": 0, "fp": 0}
    for p, g in pred2gt.items():
        if p not in ref_pred2gt:
            out["fn" if g in ref_gts else "tn"] += 1
        elif ref_pred2gt[p] == g:
            out["tpm"] += 1
        elif g in ref_gts:
            out["wpm"] += 1
        else:
            out["fp"] += 1
    return out


def evaluate_map_association(pred: Spheres, gt: Spheres, ref_pred: Spheres, ref_gt: Spheres,
                             threshold: float = 0.25, alignment: str = "none") -> MapAssociationResult:
    cur = associate_spheres(pred, gt, threshold)
    ref = associate_spheres(ref_pred, ref_gt, threshold)
    c = classify_map_associations(cur, ref)
    return MapAssociationResult(c["tpm"], c["wpm"], c["tn"], c["fn"], c["fp"], len(pred), len(gt), len(ref_pred),
                                len(ref_gt), len(cur), len(ref), alignment)


# --------------------------------------------------------------------------------------------- reading


def read_gt_map(folder: Path) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """``gt_map.ply`` points and their ids (``gt_labels.txt``, one integer per point, or the PLY's own
    ``instance_id``); None when the folder has no GT map."""
    from ..io import import_open3d

    o3d = import_open3d()
    folder = Path(folder)
    ply, txt = folder / "gt_map.ply", folder / "gt_labels.txt"
    if not ply.is_file():
        return None
    pcd = o3d.t.io.read_point_cloud(str(ply))
    if "positions" not in pcd.point or len(pcd.point.positions) == 0:
        raise InputError(ply, "expected a non-empty PLY point cloud with x, y, z")
    pts = pcd.point.positions.numpy().astype(np.float64)
    if txt.is_file():
        try:
            raw = np.loadtxt(txt, dtype=np.float64, ndmin=1).reshape(-1)
        except ValueError:
            raise InputError(txt, "expected one integer instance id per line (0 = background)") from None
        if not np.all(np.isfinite(raw)) or np.any(raw != np.round(raw)):
            raise InputError(txt, "expected integer instance ids (0 = background)")
        labels = raw.astype(np.int64)
    elif "instance_id" in pcd.point:
        labels = pcd.point["instance_id"].numpy().reshape(-1).astype(np.int64)
    else:
        raise InputError(txt, "missing; expected one instance id per point of gt_map.ply")
    if len(labels) != len(pts):
        raise InputError(txt, f"expected one id per point of {ply.name} ({len(pts)}), got {len(labels)}")
    return pts, labels
