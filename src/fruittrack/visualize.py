"""Pictures for people: labelled maps and the two-session association figure (in the spirit of Lobefaro et al.
2025, Fig. 1).

Maps are drawn as seen from the cameras that recorded them: points are projected onto the plane spanned by the
mean camera right and up axes, far points first, so the picture looks like a photo of the row with every fruit
painted in its instance colour and the background grey.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BACKGROUND_GREY = (150, 150, 150)


def instance_colors(ids: np.ndarray) -> np.ndarray:
    """A fixed, well-spread RGB colour for every id (the same id gets the same colour in every picture)."""
    ids = np.asarray(ids, dtype=np.uint64)
    h = (ids * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)
    hue = (h % np.uint64(360)).astype(np.float64)
    sat = 0.65 + 0.35 * ((h >> np.uint64(9)) % np.uint64(100)).astype(np.float64) / 100.0
    val = 0.75 + 0.25 * ((h >> np.uint64(17)) % np.uint64(100)).astype(np.float64) / 100.0
    c = val * sat
    x = c * (1 - np.abs((hue / 60.0) % 2 - 1))
    m = val - c
    k = (hue // 60).astype(int) % 6
    rgb = np.zeros((len(ids), 3))
    table = [(0, 1, 2), (1, 0, 2), (2, 0, 1), (2, 1, 0), (1, 2, 0), (0, 2, 1)]  # positions of c, x, 0
    for s, (ic, ix, iz) in enumerate(table):
        sel = k == s
        rgb[sel, ic] = c[sel]
        rgb[sel, ix] = x[sel]
        rgb[sel, iz] = 0
    return np.round((rgb + m[:, None]) * 255).astype(np.uint8)


@dataclass
class View:
    """An orthographic view: origin, right and up axes (3,), depth axis (into the scene), metres per pixel."""

    right: np.ndarray
    up: np.ndarray
    forward: np.ndarray

    @staticmethod
    def from_poses(T_world_from_cam: np.ndarray) -> "View":
        R = np.asarray(T_world_from_cam)[:, :3, :3]
        fwd = R[:, :, 2].mean(0)
        up = -R[:, :, 1].mean(0)
        fwd /= np.linalg.norm(fwd)
        up -= fwd * (up @ fwd)
        up /= np.linalg.norm(up)
        right = np.cross(up, fwd)  # x right, y up, looking along fwd
        right = -right if right @ R[:, :, 0].mean(0) < 0 else right
        return View(right, up, fwd)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return points @ self.right, points @ self.up, points @ self.forward


def _raster(u: np.ndarray, v: np.ndarray, depth: np.ndarray, colors: np.ndarray, bounds, px_per_m: float,
            point_px: int, canvas: np.ndarray, offset_px: tuple[int, int] = (0, 0)) -> None:
    u0, v1 = bounds
    cols = ((u - u0) * px_per_m).astype(int) + offset_px[0]
    rows = ((v1 - v) * px_per_m).astype(int) + offset_px[1]
    order = np.argsort(-depth, kind="stable")  # far first, near points overwrite
    h, w = canvas.shape[:2]
    for dy in range(point_px):
        for dx in range(point_px):
            r, c = rows[order] + dy, cols[order] + dx
            ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            canvas[r[ok], c[ok]] = colors[order][ok]


def label_colors(labels: np.ndarray, colors_rgb: np.ndarray | None = None) -> np.ndarray:
    out = np.empty((len(labels), 3), np.uint8)
    out[:] = BACKGROUND_GREY
    if colors_rgb is not None:  # background shaded by its own brightness, so the scene stays readable
        g = colors_rgb.astype(np.float64).mean(1, keepdims=True)
        out[:] = np.clip(90 + 0.5 * g, 0, 255).astype(np.uint8)
    fg = labels > 0
    out[fg] = instance_colors(labels[fg])
    return out


def render_map(points: np.ndarray, labels: np.ndarray, view: View, colors_rgb: np.ndarray | None = None,
               width_px: int = 1600, point_px: int = 3) -> np.ndarray:
    """A labelled map (N,3) as an RGB image: fruits in their instance colours, background grey."""
    if len(points) == 0:
        return np.full((200, width_px, 3), 255, np.uint8)
    u, v, d = view.project(points)
    lo_u, hi_u = np.percentile(u, [0.5, 99.5])
    lo_v, hi_v = np.percentile(v, [0.5, 99.5])
    px_per_m = (width_px - 2 * point_px) / max(hi_u - lo_u, 1e-3)
    height_px = int(np.clip((hi_v - lo_v) * px_per_m + 2 * point_px, 100, 4 * width_px))
    canvas = np.full((height_px, width_px, 3), 255, np.uint8)
    _raster(u, v, d, label_colors(labels, colors_rgb), (lo_u, hi_v), px_per_m, point_px, canvas)
    return canvas


def render_association(ref_points, ref_labels, cur_points, cur_labels, view: View, matches: list,
                       ref_colors=None, cur_colors=None, width_px: int = 1600, point_px: int = 3) -> np.ndarray:
    """Reference map above, current map below, the same fruit in the same colour, lines between matched fruits.

    ``matches``: (id, ref_centroid (3,), cur_centroid (3,)) for every fruit found in both sessions.
    """
    import cv2

    allp = np.concatenate([ref_points, cur_points]) if len(cur_points) else ref_points
    u, v, _ = view.project(allp)
    lo_u, hi_u = np.percentile(u, [0.5, 99.5])
    lo_v, hi_v = np.percentile(v, [0.5, 99.5])
    px_per_m = (width_px - 2 * point_px) / max(hi_u - lo_u, 1e-3)
    panel_h = int(np.clip((hi_v - lo_v) * px_per_m + 2 * point_px, 100, 2 * width_px))
    gap = 40
    canvas = np.full((2 * panel_h + gap, width_px, 3), 255, np.uint8)
    for pts, lab, col, off in ((ref_points, ref_labels, ref_colors, 0), (cur_points, cur_labels, cur_colors,
                                                                         panel_h + gap)):
        if len(pts):
            pu, pv, pd = view.project(pts)
            _raster(pu, pv, pd, label_colors(lab, col), (lo_u, hi_v), px_per_m, point_px, canvas, (0, off))

    def pix(p, off):
        pu, pv, _ = view.project(np.asarray(p)[None])
        return int((pu[0] - lo_u) * px_per_m), int((hi_v - pv[0]) * px_per_m) + off

    for fid, c_ref, c_cur in matches:
        color = tuple(int(x) for x in instance_colors(np.array([fid]))[0])
        cv2.line(canvas, pix(c_ref, 0), pix(c_cur, panel_h + gap), color, 1, cv2.LINE_AA)
    cv2.putText(canvas, "reference", (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2)
    cv2.putText(canvas, "current", (10, panel_h + gap + 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2)
    return canvas
