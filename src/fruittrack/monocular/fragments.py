"""After the last window (the CoTracker fruit-tracking paper, Sec. 2.8): fruit landmarks that are fragments of one
fruit are joined (step 5 of the loop in loop.py)."""

from __future__ import annotations

import numpy as np


class FragmentJoining:
    """The joining step of :class:`~fruittrack.monocular.loop.WindowedSfM` (a mixin: the state is the loop's)."""

    def _merge_fragments(self) -> None:
        """Join fruit landmarks of one fruit: B into A when they are never in boxes of the same frame, A came first,
        and each one's 3D point projects, in the median of the other's frames, within the circle around the other's
        box (half its diagonal from its centre; a scale-free test: the fruit's centre lies on the fruit). B without
        a point is judged by A's projection alone. The closest such A takes B."""
        fruits = sorted((lm for lm in self.landmarks.values() if lm.fruit and lm.boxes), key=lambda l: min(l.boxes))
        joined = 0
        for lm_b in fruits[::-1]:
            if not any(f in self.poses for f in lm_b.boxes):
                continue
            first_b = min(lm_b.boxes)
            frames_b = set(lm_b.boxes)
            cand = [a for a in fruits if a is not lm_b and a.X is not None and a.boxes and min(a.boxes) <= first_b
                    and not (frames_b & set(a.boxes))]
            if not cand:
                continue
            score = self._box_distances(np.array([a.X for a in cand]), lm_b)  # A's point in B's boxes
            if lm_b.X is not None:
                back = np.array([self._box_distances(lm_b.X[None], a)[0] for a in cand])  # B's point in A's boxes
                # Both ways when both points are of one kind; else the strict point's projection decides (a loose
                # point stands for a fruit seen only in part: its boxes' centres wander over the fruit).
                loose_a = np.array([a.loose for a in cand])
                score = np.where(loose_a == lm_b.loose, np.maximum(score, back), np.where(loose_a, back, score))
            k = int(np.argmin(score))
            if score[k] <= 0.5:
                best = cand[k]
                best.boxes.update(lm_b.boxes)
                best.scores.update(lm_b.scores)
                best.obs.update({f: x for f, x in lm_b.obs.items() if f not in best.obs})
                for a in self.assign.values():
                    for b, lid in list(a.items()):
                        if lid == lm_b.id:
                            a[b] = best.id
                lm_b.boxes, lm_b.scores = {}, {}
                joined += 1
        self.stats["fragments_joined"] = joined

    def _box_distances(self, X: np.ndarray, lm: Landmark) -> np.ndarray:
        """``X (C,3)`` -> ``(C,)``: median over ``lm``'s posed frames of |projection - box centre| / box diagonal
        (inf behind the camera)."""
        fs = [f for f in lm.boxes if f in self.poses]
        if not fs:
            return np.full(len(X), np.inf)
        B = np.array([lm.boxes[f] for f in fs])
        R = np.array([self.poses[f][:3, :3] for f in fs])
        t = np.array([self.poses[f][:3, 3] for f in fs])
        Xc = np.einsum("fij,cj->cfi", R, X) + t[None]  # (C,F,3)
        z = Xc[..., 2]
        zs = np.where(z > 1e-9, z, 1e-9)
        uv = np.stack([self.K[0, 0] * Xc[..., 0] / zs + self.K[0, 2], self.K[1, 1] * Xc[..., 1] / zs + self.K[1, 2]],
                      axis=-1)
        c = np.stack([(B[:, 0] + B[:, 2]) / 2, (B[:, 1] + B[:, 3]) / 2], axis=1)
        diag = np.maximum(np.hypot(B[:, 2] - B[:, 0], B[:, 3] - B[:, 1]), 1.0)
        d = np.where(z > 0, np.linalg.norm(uv - c[None], axis=2) / diag[None], np.inf)
        return np.median(d, axis=1)
