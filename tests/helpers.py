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


def observations(frame: int, cents, boxes=None):
    """FrameObservations of detections at ``cents (K,3)`` (boxes ``(K,4)``, default zeros), 8 cm across."""
    from fruittrack.instances import FrameObservations

    cents = np.asarray(cents, float).reshape(-1, 3)
    k = len(cents)
    boxes = np.zeros((k, 4)) if boxes is None else np.asarray(boxes, float)
    return FrameObservations(frame, cents, boxes, np.zeros((k, 2, 2), bool), np.full(k, 0.08), np.zeros(k, bool))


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


# ------------------------------------------------------------------------------------------ odometry

# The odometry of the unit tests: the authors' code's settings at a 1 m depth range (voxel 1 cm, ICP source 1.5 cm,
# every frame integrated), no depth-noise weights, plain Gauss-Newton; test_odometry's expectations were measured
# with these.
ODOMETRY_1M = dict(voxel_size_m=0.01, frame_voxel_size_m=0.015, max_points_per_voxel=5, local_map_radius_m=3.0,
                   keyframe_distance_m=0.0, keyframe_angle_deg=0.0,
                   initial_threshold_m=0.05, min_motion_m=0.001, max_range_m=1.0, residual="point_to_plane",
                   max_iterations=500, convergence_eps=1e-4, min_eigen_ratio=0.0, depth_noise_base_m=0.0,
                   depth_noise_quadratic_per_m=0.0, min_points=50, min_fitness=0.1, max_correction_m=0.25,
                   max_correction_deg=15.0)


def make_test_odometry(seed: int = 0, T_world_from_base_init=None, view=None, **overrides):
    """An :class:`~fruittrack.odometry.Odometry` with :data:`ODOMETRY_1M`, any setting (of the settings objects or of
    ``Tuning``) overridden by name."""
    from dataclasses import fields

    from fruittrack.odometry import FrameChecks, IcpSettings, MapSettings, Odometry, ThresholdSettings, Tuning

    values = {**ODOMETRY_1M, **overrides}

    def take(cls):
        return cls(**{f.name: values.pop(f.name) for f in fields(cls) if f.name in values})

    parts = [take(cls) for cls in (MapSettings, ThresholdSettings, IcpSettings, FrameChecks, Tuning)]
    if values:
        raise TypeError(f"make_test_odometry: unknown settings {sorted(values)}")
    return Odometry(*parts, seed=seed, T_world_from_base_init=T_world_from_base_init, view=view)


def _live_map_points(search) -> np.ndarray:
    """Every map point a query of a :class:`~fruittrack.odometry.correspondences.MapSearch` can return now."""
    pts = []
    for tr in search.trees:
        x = tr.pts[: tr.n]
        if tr.serials is None:  # static points within the radius of the current position
            keep = np.einsum("ij,ij->i", x - search.center, x - search.center) < search.radius_m ** 2
        else:  # session points of voxels still in the local map
            keep = search.local_map.alive[tr.serials[: tr.n]]
        pts.append(x[keep])
    return np.vstack(pts)


def check_neighbours_by_brute_force(monkeypatch) -> None:
    """Make every ICP iteration compare its cached correspondences with a brute-force nearest-neighbour search of the
    live map: equal with ``nn_tolerance_m = 0``, at most the tolerance farther otherwise (AssertionError if not)."""
    from scipy.spatial import cKDTree

    from fruittrack.odometry.correspondences import NearestNeighbours

    update = NearestNeighbours.update

    def checked(self, P):
        Q, normals = update(self, P)
        r = P - Q
        best = np.sqrt(np.einsum("ij,ij->i", r, r))
        d, _ = cKDTree(_live_map_points(self.search)).query(P + self.c, k=1)
        inside = (d < self.tau) | (best < self.tau)
        if (best[inside] < d[inside] - 1e-9).any() or (best[inside] > d[inside] + self.tolerance_m + 1e-9).any():
            raise AssertionError("cached nearest neighbours differ from a brute-force search by more than "
                                 f"nn_tolerance_m = {self.tolerance_m} m")
        return Q, normals

    monkeypatch.setattr(NearestNeighbours, "update", checked)
