"""Ground-truth bookkeeping shared by the end-to-end tests."""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from fruittrack.geometry import invert
from fruittrack.io import Sequence, read_label_png
from fruittrack.outputs import read_map_output

from conftest import DATA, SHARED  # noqa: F401 - the one definition of the shared data folder

NO_MOT = "simulation.mot_files=false"  # simulated rows for tests that do not read the MOTChallenge files


def id_votes(seq_dir: Path, pred_dir: Path, depth_min_m: float = 0.4, depth_max_m: float = 1.0):
    """Per GT fruit inside the depth gate: Counter of the predicted id that covers most of it, frame by frame.

    Returns (gt -> Counter(pred -> frames), pred -> Counter(gt -> frames)).
    """
    seq = Sequence(seq_dir)
    gt2pred, pred2gt = defaultdict(Counter), defaultdict(Counter)
    for i, stem in enumerate(seq.stems):
        g = seq.read_mask(i)
        p = read_label_png(Path(pred_dir) / "masks" / f"{stem}.png")
        d = seq.read_depth(i)
        for gid in np.unique(g[g > 0]):
            m = g == gid
            dd = d[m]
            dd = dd[dd > 0]
            if len(dd) == 0 or not (depth_min_m < dd.mean() < depth_max_m):
                continue
            pv = p[m]
            pv = pv[pv > 0]
            if len(pv) * 2 < m.sum():  # not detected in this frame
                continue
            pid = Counter(pv.tolist()).most_common(1)[0][0]
            gt2pred[int(gid)][pid] += 1
            pred2gt[pid][int(gid)] += 1
    return gt2pred, pred2gt


def majority(votes) -> dict:
    return {g: c.most_common(1)[0][0] for g, c in votes.items()}


def association_scores(ref_seq, ref_pred, cur_seq, cur_pred, min_frames: int = 1) -> dict:
    """Per-fruit inter-session precision and recall (a fruit is right when the current map gives it the id the
    reference map gave it)."""
    ref_votes, _ = id_votes(ref_seq, ref_pred)
    cur_votes, _ = id_votes(cur_seq, cur_pred)
    ref_id = {g: p for g, p in majority(ref_votes).items() if sum(ref_votes[g].values()) >= min_frames}
    cur_id = {g: p for g, p in majority(cur_votes).items() if sum(cur_votes[g].values()) >= min_frames}
    ref_pred_ids = set(ref_id.values())
    both = [g for g in cur_id if g in ref_id]
    correct = sum(cur_id[g] == ref_id[g] for g in both)
    claimed = [g for g in cur_id if cur_id[g] in ref_pred_ids]
    claimed_ok = sum(g in ref_id and cur_id[g] == ref_id[g] for g in claimed)
    new_gt = [g for g in cur_id if g not in ref_id]
    return {"both": len(both), "correct": correct, "recall": correct / max(len(both), 1),
            "precision": claimed_ok / max(len(claimed), 1), "new_gt": len(new_gt),
            "new_gt_given_new_ids": sum(cur_id[g] not in ref_pred_ids for g in new_gt)}


def gt_T(seq_dir):
    return np.loadtxt(seq_dir / "gt_T_scene_from_world.txt").reshape(4, 4)


def ate_in_reference_frame(ref_dir, cur_dir, out) -> float:
    """RMSE of the current trajectory against its ground truth mapped into the reference world frame."""
    T = invert(gt_T(ref_dir)) @ gt_T(cur_dir)  # ref world <- cur world
    gt = T @ Sequence(cur_dir).gt_poses
    est = read_map_output(out).poses
    return float(np.sqrt((np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1) ** 2).mean()))
