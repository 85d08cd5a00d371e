"""After the last window (the CoTracker fruit-tracking paper, Sec. 2.8): fruit landmarks that are fragments of one
fruit are joined (step 5 of the loop in loop.py): by their points and boxes (:meth:`FragmentJoining._merge_fragments`),
then a fruit that returns after an occlusion by one sphere holding the boxes of both (re-identification,
:meth:`FragmentJoining._join_returning`)."""

from __future__ import annotations

from typing import Optional

import numpy as np


class FragmentJoining:
    """The joining step of :class:`~fruittrack.monocular.loop.WindowedSfM` (a mixin: the state is the loop's)."""

    def _merge_fragments(self) -> None:
        """Join fruit landmarks of one fruit: B into A when they are never in boxes of the same frame, A came first,
        and each one's 3D point projects, in the median of the other's frames, within half the fruit's extent of
        the other's box centre (a scale-free test: the fruit's centre lies on the fruit). The extent in a frame is
        the box's diagonal or, when larger, the fruit's diameter (:meth:`_fruit_extent`): a fruit seen only in
        part, through a gap in the leaves, has a small box whose centre slides over the fruit, but the centre of
        any visible part of a fruit lies inside its disc (a convex outline), while any part of a neighbour that
        does not overlap it lies outside. B without a point is judged by A's projection alone. The closest such A
        takes B.

        A B that begins in the frame right after A ends is also joined when both have a point, the projection test
        above gives at most the fruit's whole extent (not half of it) and the two boxes continue each other
        (:meth:`_boxes_continue`): a fruit whose visible part grows or shrinks from one frame to the next (an
        occluder uncovers it, its box jumps from 37x20 to 74x83 px: IoU 0.11) keeps its visible part on its disc,
        while a fruit that takes over in the next frame at a touching neighbour's place lies beside it. Loose
        points of such fragments are off by up to a fruit diameter (their box centres wander over the fruit), so
        half the extent split them; two fragments never seen in the same frame, one right after the other, in
        continuing boxes, closer than the fruit's size, are one fruit."""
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
            XA = np.array([a.X for a in cand])
            extent = np.array([self._fruit_extent(a.X, (a, lm_b)) for a in cand])
            score = self._box_distances(XA, lm_b, extent)  # A's point in B's boxes
            if lm_b.X is not None:
                back = np.array([self._box_distances(lm_b.X[None], a,  # B's point in A's boxes
                                                     np.array([self._fruit_extent(lm_b.X, (a, lm_b))]))[0]
                                 for a in cand])
                # Both ways when both points are of one kind; else the strict point's projection decides (a loose
                # point stands for a fruit seen only in part: its boxes' centres wander over the fruit).
                loose_a = np.array([a.loose for a in cand])
                score = np.where(loose_a == lm_b.loose, np.maximum(score, back), np.where(loose_a, back, score))
            # Within half the extent: one fruit (the visible part's centre lies on the disc); within the whole
            # extent: one fruit only when B's first box continues A's last one (consecutive frames).
            ok = score <= 0.5
            for j in np.flatnonzero(~ok & (score <= 1.0)):
                ok[j] = self._boxes_continue(cand[j], lm_b)
            if not ok.any():
                continue
            self._absorb(cand[int(np.argmin(np.where(ok, score, np.inf)))], lm_b)
            joined += 1
        self.stats["fragments_joined"] = joined

    def _absorb(self, a: Landmark, b: Landmark) -> None:
        """``b`` is a fragment of ``a``'s fruit: its boxes (and the frames' box assignments) go to ``a``, its
        observations where ``a`` has none; ``b`` is left without boxes (no fruit)."""
        a.boxes.update(b.boxes)
        a.scores.update(b.scores)
        a.obs.update({f: x for f, x in b.obs.items() if f not in a.obs})
        for assigned in self.assign.values():
            for box, lid in list(assigned.items()):
                if lid == b.id:
                    assigned[box] = a.id
        b.boxes, b.scores = {}, {}

    def _fruit_sphere(self, lm: Landmark) -> Optional[tuple[np.ndarray, float]]:
        """The smallest sphere whose image contains all of ``lm``'s boxes in posed frames
        (:func:`sfm.fit_sphere_to_boxes`, from its point), or None without a point or with fewer than two such
        boxes (one view leaves the depth to the start point)."""
        from . import sfm

        fs = [f for f in lm.boxes if f in self.poses]
        if lm.X is None or len(fs) < 2:
            return None
        Ts = np.array([self.poses[f] for f in fs])
        return sfm.fit_sphere_to_boxes(self.K, Ts, np.array([lm.boxes[f] for f in fs]), lm.X)

    def _join_returning(self) -> None:
        """Re-identification of a returning fruit against the fruits already placed (the CoTracker fruit-tracking
        paper, Sec. 2.6: a landmark keeps its id through an occlusion; Sec. 2.8), after the SfM and
        :meth:`_merge_fragments`. A fruit hidden behind leaves for longer than a window comes back as a new
        landmark whose tracked point, like the old one's, lies anywhere on the fruit (a surface point queried at
        the centre of a cut box, or a loose point from wandering box centres): two points of one fruit can be a
        diameter apart, as far as a touching neighbour's, so the points cannot tell them apart.

        The boxes can: each landmark gets the smallest sphere whose image holds all its boxes
        (:meth:`_fruit_sphere`), the fruit's centre and size whatever part of it each box shows. Two landmarks
        never in boxes of the same frame, near in the images, are one fruit when one sphere holds the boxes of
        both and its radius exceeds the larger one's by at most ``returning_max_growth`` times the smaller one's.
        Why that bound: the boxes of one fruit lie inside its sphere, so the joint sphere is the larger one
        (growth 0, up to the box noise and the fruit's shape), while the smallest sphere around two disjoint balls
        has at least the sum of their radii (growth >= 1): a touching neighbour, or any part of it, lies outside
        the fruit. The pair that grows least is joined first (into the one seen first), its sphere fitted again,
        until no pair is within the bound."""
        from . import sfm

        fruits = [lm for lm in self.landmarks.values() if lm.fruit and lm.boxes]
        spheres = {lm.id: sp for lm in fruits if (sp := self._fruit_sphere(lm)) is not None}
        frames = {lm.id: set(lm.boxes) for lm in fruits}
        growth: dict = {}  # (id, id) -> growth of the joint sphere (cache; cleared for a landmark that changed)

        def pair_growth(a: Landmark, b: Landmark) -> float:
            (Xa, ra), (Xb, rb) = spheres[a.id], spheres[b.id]
            fs = [f for f in (*a.boxes, *b.boxes) if f in self.poses]
            lm_of = {f: (a if f in a.boxes else b) for f in fs}
            joint = sfm.fit_sphere_to_boxes(self.K, np.array([self.poses[f] for f in fs]),
                                            np.array([lm_of[f].boxes[f] for f in fs]), (Xa + Xb) / 2)
            return np.inf if joint is None else (joint[1] - max(ra, rb)) / min(ra, rb)

        joined = 0
        while True:
            live = [lm for lm in fruits if lm.id in spheres]
            if len(live) < 2:
                break
            C = np.array([spheres[lm.id][0] for lm in live]).reshape(-1, 3)
            diameter = 2 * np.array([spheres[lm.id][1] for lm in live])
            # Only saves fits, the joint sphere decides: in each frame of one landmark, the centre of its box (of a
            # part of the fruit) lies within the fruit's radius of the fruit's centre; pairs within a diameter (in
            # the median frame of either: the depth of a sphere is its least certain coordinate, the image
            # position its best) are fitted.
            dist = np.array([self._box_distances(C, lm, diameter) for lm in live])  # [b, a]: a's centre, b's boxes
            near = np.triu(np.minimum(dist, dist.T) <= 1.0, k=1)
            best = (self.p.returning_max_growth, None)
            for i, j in zip(*np.nonzero(near)):
                a, b = live[i], live[j]
                if not frames[a.id] & frames[b.id]:
                    key = (a.id, b.id)
                    if key not in growth:
                        growth[key] = pair_growth(a, b)
                    if growth[key] <= best[0]:
                        best = (growth[key], (a, b))
            if best[1] is None:
                break
            a, b = sorted(best[1], key=lambda lm: (min(lm.boxes), lm.id))
            self._absorb(a, b)
            frames[a.id] |= frames.pop(b.id)
            spheres.pop(b.id)
            sp = self._fruit_sphere(a)
            if sp is None:
                spheres.pop(a.id)
            else:
                spheres[a.id] = sp
            growth = {k: v for k, v in growth.items() if a.id not in k and b.id not in k}
            joined += 1
        self.stats["returning_fruits_joined"] = joined

    def _boxes_continue(self, a: Landmark, b: Landmark) -> bool:
        """True when ``b``'s first box is in the frame right after ``a``'s last box (both posed) and continues it:
        for each 3D point of ``a`` and ``b``, ``a``'s box moved by that point's image motion between the two frames
        and ``b``'s box overlap so that the smaller one's centre lies inside the larger one (the visible part of a
        fruit lies on the fruit, whatever share of it an occluder or the image border hides; the CoTracker
        fruit-tracking paper, Sec. 2.8). Parameter-free; False unless both have a point."""
        from . import sfm

        fa, fb = max(a.boxes), min(b.boxes)
        if fb != fa + 1 or fa not in self.poses or fb not in self.poses:
            return False
        if a.X is None or b.X is None:  # "closer than the fruit's size" needs both positions
            return False
        Ba, Bb = np.asarray(a.boxes[fa], np.float64), np.asarray(b.boxes[fb], np.float64)
        area = lambda q: (q[2] - q[0]) * (q[3] - q[1])  # noqa: E731
        for X in (a.X, b.X):
            uv_a, z_a = sfm.project_points(self.K, self.poses[fa], X[None])
            uv_b, z_b = sfm.project_points(self.K, self.poses[fb], X[None])
            if z_a[0] <= 0 or z_b[0] <= 0:
                return False
            shift = uv_b[0] - uv_a[0]
            moved = Ba + np.r_[shift, shift]
            small, large = (moved, Bb) if area(moved) <= area(Bb) else (Bb, moved)
            cx, cy = (small[0] + small[2]) / 2, (small[1] + small[3]) / 2
            if not (large[0] <= cx <= large[2] and large[1] <= cy <= large[3]):
                return False
        return True

    def _project_into(self, X: np.ndarray, lm: Landmark) -> tuple[list, np.ndarray, np.ndarray]:
        """``X (C,3)`` -> (``lm``'s posed frames with a box, pixels (C,F,2), depths (C,F))."""
        fs = [f for f in lm.boxes if f in self.poses]
        R = np.array([self.poses[f][:3, :3] for f in fs]).reshape(-1, 3, 3)
        t = np.array([self.poses[f][:3, 3] for f in fs]).reshape(-1, 3)
        Xc = np.einsum("fij,cj->cfi", R, X) + t[None]  # (C,F,3)
        z = Xc[..., 2]
        zs = np.where(z > 1e-9, z, 1e-9)
        uv = np.stack([self.K[0, 0] * Xc[..., 0] / zs + self.K[0, 2], self.K[1, 1] * Xc[..., 1] / zs + self.K[1, 2]],
                      axis=-1)
        return fs, uv, z

    def _fruit_extent(self, X: np.ndarray, lms: tuple) -> float:
        """Diameter of a fruit centred at ``X (3,)`` (scene units): the larger side of the largest box of the
        landmarks ``lms`` (fragments of that fruit) times its depth over the focal length. A box of a fruit cut by
        an occluder or the image border is no longer than the fruit: the least occluded view bounds the diameter
        from below. 0 when no box is in front of the camera."""
        extent = 0.0
        for lm in lms:
            fs, _, z = self._project_into(X[None], lm)
            front = z[0] > 0
            if not front.any():
                continue
            B = np.array([lm.boxes[f] for f in fs])[front]
            side = np.maximum(B[:, 2] - B[:, 0], B[:, 3] - B[:, 1])
            extent = max(extent, float((side * z[0][front]).max() / self.K[0, 0]))
        return extent

    def _box_distances(self, X: np.ndarray, lm: Landmark, extent: np.ndarray | None = None) -> np.ndarray:
        """``X (C,3)`` -> ``(C,)``: median over ``lm``'s posed frames of |projection - box centre| / the fruit's
        extent in the frame: the box diagonal, or the fruit's diameter ``extent (C,)`` (scene units) projected at
        the frame's depth when larger (inf behind the camera)."""
        fs, uv, z = self._project_into(X, lm)
        if not fs:
            return np.full(len(X), np.inf)
        B = np.array([lm.boxes[f] for f in fs])
        c = np.stack([(B[:, 0] + B[:, 2]) / 2, (B[:, 1] + B[:, 3]) / 2], axis=1)
        ext = np.maximum(np.hypot(B[:, 2] - B[:, 0], B[:, 3] - B[:, 1]), 1.0)[None]
        if extent is not None:
            ext = np.maximum(ext, self.K[0, 0] * extent[:, None] / np.where(z > 1e-9, z, 1e-9))
        d = np.where(z > 0, np.linalg.norm(uv - c[None], axis=2) / ext, np.inf)
        return np.median(d, axis=1)
