"""The fruit instance database (FI-DB) of Lee et al., Sec. 4.2-4.3, and the duplicate merge after the drive.

Per frame, every 3D observation p_new (world frame) is associated with the nearest instance of the database within
the gate d_th (k-d tree search, Eq. 6); a matched instance's position is the cumulative moving average of its
observations (Eq. 7), an unmatched observation opens a new instance. Two observations of one frame never go to
the same instance (one image shows a fruit once): candidate pairs are taken nearest first, one-to-one; Lee et al.
associate each observation on its own. At the end, instances observed fewer than N_min times are pruned
(confirmation filter, Sec. 4.3).

The duplicate merge (Lee et al. Sec. 6.2.1 name it as future work: 23 of their 53 double counts came from SLAM drift
at turns, beyond d_th): among confirmed instances, a pair closer than ``radius_m`` (gate + the drift expected at a
turn) is one fruit when the two were never observed in the same frame; pairs are merged closest first, and a merged
group never holds two instances seen in one frame. The co-observation rule is what keeps neighbouring fruits apart:
two fruits a few centimetres apart are in view together, so a detector reports both in the same images, while the
two halves of a drift duplicate take turns (each frame's observation goes to one of them).
"""

from __future__ import annotations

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
                if o in taken or m in used_inst:
                    continue
                taken[o] = m
                used_inst.add(m)
        for o in range(len(p)):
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
        return out

    def instances(self) -> Instances:
        m = len(self._pos)
        diam = np.array([np.nanmedian(d) if np.isfinite(d).any() else np.nan for d in self._diam]) if m else \
            np.zeros(0)
        return Instances(np.arange(1, m + 1, dtype=np.int64), np.array(self._pos).reshape(-1, 3),
                         np.array(self._n, np.int64), np.array([f[0] for f in self._frames], np.int64),
                         np.array([f[-1] for f in self._frames], np.int64), diam, np.array(self._scope, np.int64),
                         [np.unique(np.array(f, np.int64)) for f in self._frames])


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

    @property
    def count(self) -> int:
        return int(len(self.fruit_ids))

    def final_id_of(self) -> dict[int, int]:
        """Every instance id -> its id in the fruit table, 0 when it was not counted (unconfirmed)."""
        out = {}
        for i, c in zip(self.instances.ids.tolist(), self.confirmed.tolist()):
            out[i] = self.lut.get(i, i) if c else 0
        return out


def finish(inst: Instances, min_observations: int, merge_radius_m: float | None,
           max_shared_fraction: float = 0.0) -> CountResult:
    """Confirmation (N_min, Lee et al. Sec. 4.3), then the duplicate merge among confirmed instances.

    Confirmation comes first: a false detection seen once or twice could otherwise be joined to its neighbours
    by the wide merge radius and reach N_min.
    """
    confirmed = inst.n_observations >= int(min_observations)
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
                       np.array(f0, np.int64), np.array(f1, np.int64), np.array(dm, np.float64))
