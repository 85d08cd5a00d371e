"""The fruit instance database (FI-DB) of Lee et al., Sec. 4.2-4.3, and the duplicate merge after the drive.

Per frame, every 3D observation p_new (world frame) is associated with the nearest instance of the database within
the gate d_th (k-d tree search, Eq. 6); a matched instance's position is the cumulative moving average of its
observations (Eq. 7), an unmatched observation opens a new instance. Two observations of one frame never go to
the same instance (one image shows a fruit once): candidate pairs are taken nearest first, one-to-one; Lee et al.
associate each observation on its own. At the end, instances observed fewer than N_min times are pruned
(confirmation filter, Sec. 4.3); here the N_min observations must also come in one run of frames with gaps of at
most ``max_gap_frames`` (the n_init consecutive hits that confirm a track in SORT/DeepSORT, relaxed for a missed
detection or two). A fruit stays in view for many consecutive frames; a false detection lands on the same spot only by
chance, and such chance repeats are frames apart (three of them in frames 16, 30 and 589 of an out-and-back drive
would be a confirmed fruit under the count alone).

The duplicate merge (Lee et al. Sec. 6.2.1 name it as future work: 23 of their 53 double counts came from SLAM drift
at turns, beyond d_th): among confirmed instances, a pair closer than ``radius_m`` (gate + the drift expected at a
turn) is one fruit when the two were never observed in the same frame; pairs are merged closest first, and a merged
group never holds two instances seen in one frame. The co-observation rule is what keeps neighbouring fruits apart:
two fruits a few centimetres apart are in view together, so a detector reports both in the same images, while the
two halves of a drift duplicate take turns (each frame's observation goes to one of them).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass
class Instances:
    """All instances of a drive (confirmed or not), in creation order."""

    ids: np.ndarray  # (M,) int64, 1..M
    positions: np.ndarray  # (M,3) world, cumulative moving average of the observations
    n_observations: np.ndarray  # (M,)
    first_frame: np.ndarray  # (M,)
    last_frame: np.ndarray  # (M,)
    diameter_m: np.ndarray  # (M,) median of the observations' size estimates (nan if unknown)
    scope: np.ndarray  # (M,) database generation (pass) the instance was created in
    frames: list  # M sorted int arrays: the frames that observed each instance

    def __len__(self) -> int:
        return len(self.ids)


class FruitDatabase:
    """Lee et al.'s FI-DB: nearest neighbour within ``gate_m``, CMA update (Eq. 7).

    ``new_scope()`` closes the database for association (its instances stay in the result): the per-pass
    counting baseline, where a tracker re-identifies every fruit after a turn.
    """

    def __init__(self, gate_m: float, candidates: int = 4):
        if not gate_m > 0:
            raise ValueError(f"gate_m must be positive, got {gate_m}")
        self.gate_m = float(gate_m)
        self.candidates = int(candidates)
        self._pos: list[np.ndarray] = []
        self._n: list[int] = []
        self._frames: list[list[int]] = []
        self._diam: list[list[float]] = []
        self._scope: list[int] = []
        self._active_from = 0  # instances before this index belong to closed scopes
        self._generation = 0

    def __len__(self) -> int:
        return len(self._pos)

    def new_scope(self) -> None:
        self._active_from = len(self._pos)
        self._generation += 1

    def associate(self, frame: int, positions_world: np.ndarray, diameters_m: np.ndarray | None = None) -> np.ndarray:
        """Ids (K,) of the K observations of ``frame`` (``positions_world (K,3)``); new ids for unmatched ones."""
        from scipy.spatial import cKDTree

        p = np.asarray(positions_world, np.float64).reshape(-1, 3)
        diam = np.full(len(p), np.nan) if diameters_m is None else np.asarray(diameters_m, np.float64).reshape(-1)
        out = np.zeros(len(p), np.int64)
        same = same_fruit_in_frame(p, diam, self.gate_m)
        lo = self._active_from
        taken: dict[int, int] = {}
        if len(p) and len(self._pos) > lo:
            db = np.array(self._pos[lo:])
            k = min(self.candidates, len(db))
            dist, idx = cKDTree(db).query(p, k=k, distance_upper_bound=self.gate_m)
            dist, idx = dist.reshape(len(p), k), idx.reshape(len(p), k)
            obs_i, cand = np.nonzero(np.isfinite(dist))
            d = dist[obs_i, cand]
            inst = idx[obs_i, cand] + lo
            used_inst: set[int] = set()
            for j in np.lexsort((inst, obs_i, d)):  # nearest first, ties by (observation, instance)
                o, m = int(obs_i[j]), int(inst[j])
                if o in same or o in taken or m in used_inst:
                    continue
                taken[o] = m
                used_inst.add(m)
        for o in range(len(p)):
            if o in same:
                continue
            m = taken.get(o)
            if m is None:
                m = len(self._pos)
                self._pos.append(p[o].copy())
                self._n.append(1)
                self._frames.append([frame])
                self._diam.append([float(diam[o])])
                self._scope.append(self._generation)
            else:
                n = self._n[m] + 1
                self._pos[m] = ((n - 1) * self._pos[m] + p[o]) / n  # Eq. (7)
                self._n[m] = n
                self._frames[m].append(frame)
                self._diam[m].append(float(diam[o]))
            out[o] = m + 1
        for o, keep in same.items():
            out[o] = out[keep]
        return out

    def instances(self) -> Instances:
        m = len(self._pos)
        diam = np.array([np.nanmedian(d) if np.isfinite(d).any() else np.nan for d in self._diam]) if m else \
            np.zeros(0)
        return Instances(np.arange(1, m + 1, dtype=np.int64), np.array(self._pos).reshape(-1, 3),
                         np.array(self._n, np.int64), np.array([f[0] for f in self._frames], np.int64),
                         np.array([f[-1] for f in self._frames], np.int64), diam, np.array(self._scope, np.int64),
                         [np.unique(np.array(f, np.int64)) for f in self._frames])


def same_fruit_in_frame(positions: np.ndarray, diameters_m: np.ndarray, gate_m: float) -> dict[int, int]:
    """``{observation: observation it duplicates}`` for the observations of one frame lying within ``gate_m`` of
    a larger one (larger size estimate first, then lower index): the gate is below the smallest fruit's
    diameter, so two centres that close are one fruit detected twice (two boxes, or a false detection on its
    leaves), not two fruits. Left in, the duplicate opens a second instance beside the fruit, the two then share
    the fruit's later observations, and the merge refuses them for having been seen together."""
    n = len(positions)
    if n < 2:
        return {}
    from scipy.spatial import cKDTree

    size = np.where(np.isfinite(diameters_m), diameters_m, -1.0)
    order = np.lexsort((np.arange(n), -size))
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    dup: dict[int, int] = {}
    for a, b in sorted(cKDTree(positions).query_pairs(gate_m)):
        keep, drop = (a, b) if rank[a] < rank[b] else (b, a)
        dup.setdefault(drop, keep)
    for o in list(dup):  # point every duplicate at a kept observation
        k = dup[o]
        while k in dup:
            k = dup[k]
        dup[o] = k
    return dup


def merge_duplicates(inst: Instances, candidates: np.ndarray, radius_m: float,
                     max_shared_fraction: float = 0.0) -> dict[int, int]:
    """Lookup ``{id: surviving id}`` joining duplicates among the instances flagged in ``candidates (M,)`` bool.

    Rule (module docstring): positions within ``radius_m`` and no frame in which both were observed (or, with
    ``max_shared_fraction`` > 0, shared frames at most that fraction of the smaller group's frames: a false
    detection next to a fruit can take the fruit's instance for a frame); closest pairs first. The survivor is the group's instance
    with the most observations (lowest id on ties).
    """
    from scipy.spatial import cKDTree

    if radius_m <= 0:
        return {}
    idx = np.flatnonzero(candidates)
    if len(idx) < 2:
        return {}
    pos = inst.positions[idx]
    pairs = np.array(sorted(cKDTree(pos).query_pairs(radius_m)), np.int64).reshape(-1, 2)
    if not len(pairs):
        return {}
    d = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
    parent = list(range(len(idx)))
    frames = [set(inst.frames[i].tolist()) for i in idx]

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for k in np.lexsort((pairs[:, 1], pairs[:, 0], d)):
        a, b = find(int(pairs[k, 0])), find(int(pairs[k, 1]))
        if a == b:
            continue
        shared = len(frames[a] & frames[b])
        if shared and shared > max_shared_fraction * min(len(frames[a]), len(frames[b])):
            continue
        parent[b] = a
        frames[a] |= frames[b]
    groups: dict[int, list[int]] = {}
    for i in range(len(idx)):
        groups.setdefault(find(i), []).append(int(idx[i]))
    lut: dict[int, int] = {}
    for members in groups.values():
        if len(members) < 2:
            continue
        keep = min(members, key=lambda m: (-int(inst.n_observations[m]), int(inst.ids[m])))
        for m in members:
            if m != keep:
                lut[int(inst.ids[m])] = int(inst.ids[keep])
    return lut


@dataclass
class CountResult:
    """The confirmed fruit table of a drive and how it came about."""

    instances: Instances
    confirmed: np.ndarray  # (M,) bool: n_observations >= N_min (before the merge)
    lut: dict  # merged id -> surviving id
    fruit_ids: np.ndarray  # (C,) the counted fruits (confirmed, survivors of the merge)
    positions: np.ndarray  # (C,3) observation-weighted mean position of each group
    n_observations: np.ndarray  # (C,)
    first_frame: np.ndarray
    last_frame: np.ndarray
    diameter_m: np.ndarray
    # per pass after the first: its offset, whether shifted, and the votes (:func:`pass_offsets`)
    pass_alignment: list = dataclasses.field(default_factory=list)

    @property
    def count(self) -> int:
        return int(len(self.fruit_ids))

    def final_id_of(self) -> dict[int, int]:
        """Every instance id -> its id in the fruit table, 0 when it was not counted (unconfirmed)."""
        out = {}
        for i, c in zip(self.instances.ids.tolist(), self.confirmed.tolist()):
            out[i] = self.lut.get(i, i) if c else 0
        return out


def confirmed_runs(frames: list, min_observations: int, max_gap_frames: int) -> np.ndarray:
    """(M,) bool: instance ``k`` has ``min_observations`` observations whose consecutive frames are at most
    ``max_gap_frames`` apart (``frames[k]`` sorted, unique). ``max_gap_frames = 0``: the count alone (Lee et al.)."""
    n = int(min_observations)
    out = np.zeros(len(frames), bool)
    for k, f in enumerate(frames):
        f = np.asarray(f, np.int64)
        if len(f) < n:
            continue
        if max_gap_frames <= 0 or n <= 1:
            out[k] = True
            continue
        # a run of n observations = n-1 consecutive gaps all within max_gap_frames
        ok = (np.diff(f) <= max_gap_frames).astype(np.int64)
        win = np.convolve(ok, np.ones(n - 1, np.int64), mode="valid")
        out[k] = bool((win == n - 1).any())
    return out


def passes_from_positions(positions: np.ndarray, min_travel_m: float) -> np.ndarray:
    """(F,) pass index per frame from the camera's positions ``(F,3)``: a new pass starts where the travel along
    the drive's main ground direction turns back by more than ``min_travel_m`` (out and back, U-turns, stacked
    passes). For drives without a passes file."""
    p = np.array(positions, np.float64).reshape(-1, 3)
    out = np.zeros(len(p), np.int64)
    good = np.isfinite(p).all(axis=1)
    if good.sum() < 2:
        return out
    p[~good] = p[np.maximum.accumulate(np.where(good, np.arange(len(p)), 0))][~good]  # frames without a pose
    if not good[0]:
        p[: np.argmax(good)] = p[np.argmax(good)]
    q = p[:, :2] - p[:, :2].mean(0)
    axis = np.linalg.svd(q, full_matrices=False)[2][0]
    s = q @ axis
    k, ext_f, direction = 0, 0, 0  # pass, frame of the running extremum, +1/-1 once moving
    for f in range(1, len(s)):
        if direction == 0:
            if abs(s[f] - s[0]) > min_travel_m:
                direction = 1 if s[f] > s[0] else -1
                ext_f = f
            continue
        if direction * (s[f] - s[ext_f]) > 0:
            ext_f = f
        elif direction * (s[ext_f] - s[f]) > min_travel_m:  # turned back: the pass ended at the extremum
            k += 1
            out[ext_f + 1:] = k
            direction, ext_f = -direction, f
    return out


def pass_of_instances(inst: Instances, pass_of_frame: np.ndarray) -> np.ndarray:
    """(M,) the pass in which each instance was observed most often."""
    passes = np.asarray(pass_of_frame, np.int64)
    n_pass = int(passes.max()) + 1 if len(passes) else 1
    return np.array([np.bincount(passes[f], minlength=n_pass).argmax() if len(f) else 0 for f in inst.frames],
                    np.int64)


def pass_offsets(positions: np.ndarray, candidates: np.ndarray, owner: np.ndarray, radius_m: float,
                 tolerance_m: float, min_support: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Translation per pass that brings its fruits onto those of the earlier passes: ``(offsets (P,3), support
    (P,), votes (P,2))``, pass 0 fixed; ``owner (M,)`` is each instance's pass; ``votes[p]`` = (instances
    agreeing on the best shift, instances voting), whether the shift was applied or not.

    Drift at a turn shifts a whole pass (Lee et al. Sec. 6.2.1), so the fruits seen again in pass p sit at one
    common displacement from their first instances, while chance neighbours scatter. Pass p starts from pass
    p-1's offset (the drift since then is one turn's, within ``radius_m``); every confirmed instance of p votes
    with its displacements to the corrected earlier instances within ``radius_m``, and the displacement most
    instances agree with (within ``tolerance_m``) is averaged over its inliers. Unless at least half of the
    voting instances (and ``min_support``) agree, or when the shift is within ``tolerance_m`` (the gate: such
    drift does not split fruits, and the few instances left to vote are chance neighbours), the pass keeps p-1's
    offset (support 0): chance neighbours and the scatter of a poor localisation also make clusters of votes,
    but never of most of the pass.
    """
    from scipy.spatial import cKDTree

    n_pass = int(owner.max()) + 1 if len(owner) else 1
    offsets, support = np.zeros((n_pass, 3)), np.zeros(n_pass, np.int64)
    votes = np.zeros((n_pass, 2), np.int64)
    corrected = np.array(positions, np.float64)
    for p in range(1, n_pass):
        offsets[p] = offsets[p - 1]
        src = np.flatnonzero(candidates & (owner == p))
        dst = np.flatnonzero(candidates & (owner < p))
        if len(src) and len(dst):
            q = positions[src] + offsets[p]
            near = cKDTree(corrected[dst]).query_ball_point(q, radius_m)
            who = np.array([i for i, js in enumerate(near) for _ in js], np.int64)
            if len(who):
                d = np.concatenate([corrected[dst[js]] - q[i] for i, js in enumerate(near) if js])
                close = cKDTree(d).query_ball_point(d, tolerance_m)
                agree = np.array([len(np.unique(who[c])) for c in close])
                best = int(np.lexsort((np.linalg.norm(d, axis=1), -agree))[0])
                step = d[close[best]].mean(0)
                # a drift moves the whole pass: most of its fruits near earlier ones must agree (0.94-0.98 of
                # them on drifted simulated drives, 0.2-0.4 for chance or localisation scatter); a shift within
                # the gate is left to the association, which absorbs it anyway
                voters = len(np.unique(who))
                votes[p] = agree[best], voters
                if agree[best] >= max(min_support, 0.5 * voters) and np.linalg.norm(step) > tolerance_m:
                    offsets[p] = offsets[p] + step
                    support[p] = agree[best]
        corrected[owner == p] = positions[owner == p] + offsets[p]
    return offsets, support, votes


def finish(inst: Instances, min_observations: int, merge_radius_m: float | None,
           max_shared_fraction: float = 0.0, max_gap_frames: int = 0, pass_of_frame: np.ndarray | None = None,
           gate_m: float = 0.0) -> CountResult:
    """Confirmation (N_min in one run of frames, Lee et al. Sec. 4.3 and :func:`confirmed_runs`), then the
    duplicate merge among confirmed instances, after each pass is shifted onto the earlier ones
    (:func:`pass_offsets`, with ``pass_of_frame`` and the association gate ``gate_m``).

    Confirmation comes first: a false detection seen once or twice could otherwise be joined to its neighbours
    by the wide merge radius and reach N_min.
    """
    confirmed = confirmed_runs(inst.frames, min_observations, max_gap_frames)
    alignment: list[dict] = []
    if merge_radius_m and pass_of_frame is not None and len(pass_of_frame) and gate_m > 0:
        owner = pass_of_instances(inst, pass_of_frame)
        offsets, support, votes = pass_offsets(inst.positions, confirmed, owner, merge_radius_m, gate_m)
        for p in range(1, len(offsets)):
            log.info("pass %d: shifted by (%.3f, %.3f, %.3f) m onto the earlier passes (%d of %d voting fruits "
                     "agree on the best shift)", p, *offsets[p], *votes[p])
            alignment.append({"pass": p, "offset_m": [round(float(v), 4) for v in offsets[p]],
                              "applied": bool(support[p] > 0), "agree": int(votes[p, 0]),
                              "voters": int(votes[p, 1])})
        inst = dataclasses.replace(inst, positions=inst.positions + offsets[owner])
    lut = merge_duplicates(inst, confirmed, merge_radius_m, max_shared_fraction) if merge_radius_m else {}
    groups: dict[int, list[int]] = {}
    for k in np.flatnonzero(confirmed):
        fid = int(inst.ids[k])
        groups.setdefault(lut.get(fid, fid), []).append(int(k))
    ids = np.array(sorted(groups), np.int64)
    pos, n, f0, f1, dm = [], [], [], [], []
    for fid in ids.tolist():
        ks = np.array(groups[fid])
        w = inst.n_observations[ks].astype(np.float64)
        pos.append((inst.positions[ks] * w[:, None]).sum(0) / w.sum())
        n.append(int(w.sum()))
        f0.append(int(inst.first_frame[ks].min()))
        f1.append(int(inst.last_frame[ks].max()))
        d = inst.diameter_m[ks]
        dm.append(float(np.nanmedian(d)) if np.isfinite(d).any() else float("nan"))
    return CountResult(inst, confirmed, lut, ids, np.array(pos).reshape(-1, 3), np.array(n, np.int64),
                       np.array(f0, np.int64), np.array(f1, np.int64), np.array(dm, np.float64), alignment)
