"""The labelled voxel map (Lobefaro et al. 2025, Sec. III-C): every voxel keeps the majority instance label of the
points it received, their mean position and mean colour.

Points are buffered per frame and folded into per-voxel sums whenever the buffer outgrows the folded map, so the
cost per frame stays constant (amortised) however long the row is. Ids are int64 throughout (the reference wraps
labels at 256).
"""

from __future__ import annotations

import numpy as np

from .geometry import voxel_keys  # floor(p / voxel): the map's outputs were made with the division


class VoxelLabelMap:
    def __init__(self, voxel_size_m: float):
        if voxel_size_m <= 0:
            raise ValueError("voxel_size_m must be positive")
        self.voxel_size_m = voxel_size_m
        # folded state: one row per voxel, and one row per (voxel, label) pair
        self._keys = np.zeros(0, np.int64)
        self._sum_xyz = np.zeros((0, 3))
        self._sum_rgb = np.zeros((0, 3))
        self._count = np.zeros(0, np.int64)
        self._pair_keys = np.zeros(0, np.int64)
        self._pair_labels = np.zeros(0, np.int64)
        self._pair_counts = np.zeros(0, np.int64)
        self._buffer: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._buffered = 0

    def integrate(self, points_world: np.ndarray, colors: np.ndarray, labels: np.ndarray) -> None:
        """Add points (N,3) with colours (N,3) uint8 and instance labels (N,) (0 = background)."""
        if len(points_world) == 0:
            return
        self._buffer.append((np.asarray(points_world, np.float64), np.asarray(colors, np.float64),
                             np.asarray(labels, np.int64)))
        self._buffered += len(points_world)
        if self._buffered > max(len(self._keys), 200_000):
            self._fold()

    def relabel(self, lut: dict[int, int]) -> None:
        """Rename instance labels (e.g. after the end-of-session assignment); unknown labels are kept."""
        self._fold()
        if not lut or len(self._pair_labels) == 0:
            return
        self._pair_labels = apply_lut(self._pair_labels, lut)
        # two old labels may now be one: merge their counts
        self._pair_keys, self._pair_labels, self._pair_counts = _sum_pairs(
            self._pair_keys, self._pair_labels, self._pair_counts)

    def _fold(self) -> None:
        if not self._buffer:
            return
        pts = np.concatenate([b[0] for b in self._buffer])
        rgb = np.concatenate([b[1] for b in self._buffer])
        lab = np.concatenate([b[2] for b in self._buffer])
        self._buffer, self._buffered = [], 0
        keys = voxel_keys(pts, self.voxel_size_m)
        all_keys = np.concatenate([self._keys, keys])
        uniq, inv = np.unique(all_keys, return_inverse=True)
        n_old = len(self._keys)
        sum_xyz = np.zeros((len(uniq), 3))
        sum_rgb = np.zeros((len(uniq), 3))
        count = np.zeros(len(uniq), np.int64)
        for arr, old, new in ((sum_xyz, self._sum_xyz, pts), (sum_rgb, self._sum_rgb, rgb)):
            for d in range(3):
                arr[:, d] = np.bincount(inv, weights=np.concatenate([old[:, d], new[:, d]]), minlength=len(uniq))
        count = np.bincount(inv, weights=np.concatenate([self._count, np.ones(len(keys))]),
                            minlength=len(uniq)).astype(np.int64)
        del n_old
        self._keys, self._sum_xyz, self._sum_rgb, self._count = uniq, sum_xyz, sum_rgb, count
        self._pair_keys, self._pair_labels, self._pair_counts = _sum_pairs(
            np.concatenate([self._pair_keys, keys]), np.concatenate([self._pair_labels, lab]),
            np.concatenate([self._pair_counts, np.ones(len(keys), np.int64)]))

    def __len__(self) -> int:
        self._fold()
        return len(self._keys)

    def extract(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One point per voxel: mean position (N,3), mean colour (N,3) uint8, majority label (N,).

        Ties between labels go to the smaller label, so the result does not depend on integration order.
        """
        self._fold()
        n = self._count.astype(np.float64)[:, None]
        points = self._sum_xyz / np.maximum(n, 1)
        colors = np.clip(np.round(self._sum_rgb / np.maximum(n, 1)), 0, 255).astype(np.uint8)
        labels = np.zeros(len(self._keys), np.int64)
        if len(self._pair_keys):
            # pairs are sorted by (key, label); pick per key the largest count, smallest label on ties
            order = np.lexsort((self._pair_labels, -self._pair_counts, self._pair_keys))
            k, lab = self._pair_keys[order], self._pair_labels[order]
            first = np.ones(len(k), bool)
            first[1:] = k[1:] != k[:-1]
            labels[np.searchsorted(self._keys, k[first])] = lab[first]
        return points, colors, labels


def apply_lut(values: np.ndarray, lut: dict[int, int]) -> np.ndarray:
    """Replace every value that is a key of ``lut`` by its entry (vectorised); other values stay."""
    if not lut:
        return values
    src = np.fromiter(lut.keys(), np.int64)
    dst = np.fromiter(lut.values(), np.int64)
    order = np.argsort(src)
    src, dst = src[order], dst[order]
    pos = np.clip(np.searchsorted(src, values), 0, len(src) - 1)
    return np.where(src[pos] == values, dst[pos], values)


def _sum_pairs(keys: np.ndarray, labels: np.ndarray, counts: np.ndarray):
    if len(keys) == 0:
        return keys, labels, counts
    order = np.lexsort((labels, keys))
    k, lab, c = keys[order], labels[order], counts[order]
    start = np.ones(len(k), bool)
    start[1:] = (k[1:] != k[:-1]) | (lab[1:] != lab[:-1])
    idx = np.flatnonzero(start)
    return k[idx], lab[idx], np.add.reduceat(c, idx)
