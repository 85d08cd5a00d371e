"""The feature-based initial guess (``odometry.initial_guess: features``): ORB matches, depth and PnP-RANSAC
between consecutive colour frames, for motions the constant-velocity model does not predict."""

from __future__ import annotations

import numpy as np

from ..geometry import invert, orthonormalize


class FeatureMotion:
    """Relative motion of consecutive RGB-D frames from ORB features and PnP-RANSAC (``initial_guess: features``):
    an initial guess for the ICP where the constant-velocity model breaks down (hand-held cameras, large or
    irregular motion between frames).

    The previous frame's keypoints are back-projected with its depth; the current frame's matched keypoints
    (Lowe ratio test) give 2D-3D correspondences, solved by ``cv2.solvePnPRansac`` (EPnP) and refined with
    Levenberg-Marquardt on the inliers. PnP needs depth in one frame only and measures the error in pixels, so far,
    noisy depth (5-8 m on a Kinect) still constrains the rotation. :meth:`estimate` is called once per frame, in
    order, with the RGB image and depth (metres) and returns ``T_prevbase_from_base`` (this frame's pose in the
    previous frame's base frame) or None (first frame, too few inliers). Deterministic: ORB, brute-force matching
    and OpenCV's RANSAC (fixed internal seed) are.
    """

    def __init__(self, K: np.ndarray, T_base_from_cam: np.ndarray, depth_min_m: float, depth_max_m: float,
                 n_features: int = 2000, ratio: float = 0.8, min_inliers: int = 20, reprojection_px: float = 3.0,
                 ransac_iterations: int = 1000):
        self.K = np.asarray(K, dtype=np.float64)
        self.T_base_from_cam = np.asarray(T_base_from_cam, dtype=np.float64)
        self.depth_min_m, self.depth_max_m = float(depth_min_m), float(depth_max_m)
        self.n_features = int(n_features)
        self.ratio = float(ratio)
        self.min_inliers = int(min_inliers)
        self.reprojection_px = float(reprojection_px)
        self.ransac_iterations = int(ransac_iterations)
        self._prev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.last_inliers = 0
        self.last_matches = 0

    def estimate(self, rgb: np.ndarray, depth_m: np.ndarray) -> np.ndarray | None:
        import cv2

        from ..geometry import backproject

        gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
        kps, desc = cv2.ORB_create(nfeatures=self.n_features).detectAndCompute(gray, None)
        if desc is None or len(kps) < 6:
            self._prev = None
            return None
        uv = np.array([kp.pt for kp in kps], dtype=np.float64)
        u = np.clip(np.round(uv[:, 0]).astype(int), 0, depth_m.shape[1] - 1)
        v = np.clip(np.round(uv[:, 1]).astype(int), 0, depth_m.shape[0] - 1)
        z = depth_m[v, u].astype(np.float64)
        has_depth = np.isfinite(z) & (z > self.depth_min_m) & (z < self.depth_max_m)
        xyz = np.full((len(kps), 3), np.nan)
        xyz[has_depth] = backproject(uv[has_depth, 0], uv[has_depth, 1], z[has_depth], self.K)
        prev, self._prev = self._prev, (uv, desc, xyz)
        self.last_inliers = self.last_matches = 0
        if prev is None:
            return None
        p_uv, p_desc, p_xyz = prev
        pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc, p_desc, k=2)
        good = [(m.queryIdx, m.trainIdx) for m, *rest in (p for p in pairs if len(p) >= 1)
                if not rest or m.distance < self.ratio * rest[0].distance]
        if not good:
            return None
        qi, ti = np.array(good).T
        keep = np.isfinite(p_xyz[ti, 0])
        qi, ti = qi[keep], ti[keep]
        order = np.lexsort((ti, qi))
        qi, ti = qi[order], ti[order]
        self.last_matches = len(qi)
        if len(qi) < max(self.min_inliers, 6):
            return None
        obj = np.ascontiguousarray(p_xyz[ti])
        img = np.ascontiguousarray(uv[qi])
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, self.K, None, iterationsCount=self.ransac_iterations,
                                                 reprojectionError=self.reprojection_px, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < self.min_inliers:
            return None
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], self.K, None, rvec, tvec)
        self.last_inliers = len(inl)
        T_cur_from_prev = np.eye(4)
        T_cur_from_prev[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_cur_from_prev[:3, 3] = tvec.ravel()
        Tbc = self.T_base_from_cam
        return orthonormalize(Tbc @ invert(T_cur_from_prev) @ invert(Tbc))
