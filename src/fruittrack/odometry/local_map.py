"""The local map: a voxel hash of points (and normals) kept as numpy arrays, and voxel downsampling."""

from __future__ import annotations

import numpy as np

from ..geometry import VOXEL_KEY_OFFSET, voxel_keys

KEY_LIMIT = VOXEL_KEY_OFFSET - 2  # voxel index magnitude that still packs into a key


def _keys(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    # floor(p * (1 / v)): the odometry's poses were made with the reciprocal (see geometry.voxel_keys)
    return voxel_keys(points, voxel_size_m, by_reciprocal=True)


def voxel_downsample_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Indices (ascending) of the first point of every occupied voxel, in input order.

    The points must lie within +-2**20 voxels of the origin (see :func:`fruittrack.geometry.voxel_keys`).
    """
    n = len(points)
    if n == 0:
        return np.empty(0, dtype=np.int64)
    keys = _keys(points, voxel_size)
    order = np.argsort(keys)  # introsort: deterministic for a given input; the first index is taken below
    ks = keys[order]
    starts = np.flatnonzero(np.concatenate(([True], ks[1:] != ks[:-1])))
    first = np.minimum.reduceat(order, starts)
    first.sort()
    return first


class VoxelStore:
    """A voxel hash of points (and normals) as numpy arrays: at most ``max_points_per_voxel`` points per voxel, first
    come first kept. Voxels carry a serial number; a voxel dropped by :meth:`crop` is marked dead at once
    (O(voxels)) and its points leave the point buffer at the next :meth:`compact`."""

    def __init__(self, voxel_size_m: float, max_points_per_voxel: int):
        self.voxel_size = float(voxel_size_m)
        self.max_per_voxel = int(max_points_per_voxel)
        self._pts = np.empty((4096, 3))
        self._nrm = np.empty((4096, 3))
        self._pserial = np.empty(4096, dtype=np.int64)
        self.n = 0
        self.vkeys = np.empty(0, dtype=np.int64)  # sorted
        self.vcount = np.empty(0, dtype=np.int64)
        self.vfirst = np.empty((0, 3))
        self.vserial = np.empty(0, dtype=np.int64)
        self.alive = np.zeros(1024, dtype=bool)  # by serial
        self.next_serial = 0
        self.n_dead_points = 0

    @property
    def points(self) -> np.ndarray:
        return self._pts[: self.n]

    @property
    def normals(self) -> np.ndarray:
        return self._nrm[: self.n]

    @property
    def serials(self) -> np.ndarray:
        return self._pserial[: self.n]

    def alive_mask(self) -> np.ndarray:
        return self.alive[self.serials]

    @property
    def n_voxels(self) -> int:
        return len(self.vkeys)

    def _reserve(self, extra: int) -> None:
        need = self.n + extra
        if need > len(self._pts):
            cap = max(need, 2 * len(self._pts))
            for name in ("_pts", "_nrm", "_pserial"):
                old = getattr(self, name)
                new = np.empty((cap,) + old.shape[1:], dtype=old.dtype)
                new[: self.n] = old[: self.n]
                setattr(self, name, new)

    def add(self, pts: np.ndarray) -> np.ndarray:
        """Insert points; returns the (ascending) indices of the accepted ones. Their normals are set to zero (see
        :meth:`set_normals`)."""
        m = len(pts)
        if m == 0:
            return np.empty(0, dtype=np.int64)
        keys = _keys(pts, self.voxel_size)
        order = np.argsort(keys, kind="stable")  # stable: earlier points of a voxel win, as sequential insertion
        ks = keys[order]
        is_start = np.concatenate(([True], ks[1:] != ks[:-1]))
        starts = np.flatnonzero(is_start)
        group = np.cumsum(is_start) - 1
        rank = np.arange(m) - starts[group]
        uk = ks[starts]
        V = len(self.vkeys)
        pos = np.searchsorted(self.vkeys, uk)
        found = np.zeros(len(uk), dtype=bool)
        inside = pos < V
        found[inside] = self.vkeys[pos[inside]] == uk[inside]
        c0 = np.zeros(len(uk), dtype=np.int64)
        c0[found] = self.vcount[pos[found]]
        room = np.maximum(self.max_per_voxel - c0, 0)
        accept_sorted = rank < room[group]
        sizes = np.diff(np.append(starts, m))
        n_acc = np.minimum(sizes, room)
        self.vcount[pos[found]] += n_acc[found]
        new = ~found & (n_acc > 0)
        n_new = int(new.sum())
        serial_of_group = np.zeros(len(uk), dtype=np.int64)
        serial_of_group[found] = self.vserial[pos[found]]
        if n_new:
            new_serials = np.arange(self.next_serial, self.next_serial + n_new, dtype=np.int64)
            self.next_serial += n_new
            if self.next_serial > len(self.alive):
                alive = np.zeros(max(self.next_serial, 2 * len(self.alive)), dtype=bool)
                alive[: len(self.alive)] = self.alive
                self.alive = alive
            self.alive[new_serials] = True
            serial_of_group[new] = new_serials
            ins = pos[new]
            self.vkeys = np.insert(self.vkeys, ins, uk[new])
            self.vcount = np.insert(self.vcount, ins, n_acc[new])
            self.vfirst = np.insert(self.vfirst, ins, pts[order[starts[new]]], axis=0)
            self.vserial = np.insert(self.vserial, ins, new_serials)
        acc = order[accept_sorted]
        acc_serial = serial_of_group[group[accept_sorted]]
        srt = np.argsort(acc, kind="stable")
        acc, acc_serial = acc[srt], acc_serial[srt]
        k = len(acc)
        self._reserve(k)
        self._pts[self.n: self.n + k] = pts[acc]
        self._nrm[self.n: self.n + k] = 0.0
        self._pserial[self.n: self.n + k] = acc_serial
        self.n += k
        return acc

    def set_normals(self, start: int, normals: np.ndarray) -> None:
        self._nrm[start: start + len(normals)] = normals

    def crop(self, center: np.ndarray, radius: float) -> int:
        """Drop the voxels whose first point lies ``radius`` or more from ``center``; returns how many."""
        if not len(self.vkeys):
            return 0
        d = self.vfirst - center
        keep = np.einsum("ij,ij->i", d, d) < radius * radius
        n_drop = int(len(keep) - keep.sum())
        if n_drop:
            drop = ~keep
            self.alive[self.vserial[drop]] = False
            self.n_dead_points += int(self.vcount[drop].sum())
            self.vkeys, self.vcount = self.vkeys[keep], self.vcount[keep]
            self.vfirst, self.vserial = self.vfirst[keep], self.vserial[keep]
        return n_drop

    def compact(self) -> None:
        """Remove the points of dead voxels from the point buffer (changes point indices)."""
        if self.n_dead_points == 0:
            return
        keep = self.alive_mask()
        k = int(keep.sum())
        self._pts[:k] = self.points[keep]
        self._nrm[:k] = self.normals[keep]
        self._pserial[:k] = self.serials[keep]
        self.n = k
        self.n_dead_points = 0
