"""A contact sheet of simulated sessions: colour | depth (colormapped) | instance overlay, a few frames each (cv2)."""

from __future__ import annotations

import numpy as np

TILE_W = 320


def instance_colors(ids: np.ndarray) -> np.ndarray:
    """A stable RGB colour per instance id (same id, same colour in every frame and session)."""
    ids = np.asarray(ids, np.uint32)
    h = (ids * np.uint32(2654435761)) & np.uint32(0xFFFFFF)
    rgb = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], axis=-1).astype(np.uint8)
    return np.maximum(rgb, 60)


def depth_colormap(depth_m: np.ndarray, near_m: float = 0.3, far_m: float = 2.5) -> np.ndarray:
    """RGB uint8; no measurement is black."""
    import cv2

    d = np.clip((depth_m - near_m) / (far_m - near_m), 0, 1)
    img = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_JET)[:, :, ::-1]
    img = img.copy()
    img[depth_m <= 0] = 0
    return img


def overlay(rgb: np.ndarray, ids: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    import cv2

    out = rgb.astype(np.float32)
    m = ids > 0
    out[m] = (1 - alpha) * out[m] + alpha * instance_colors(ids[m]).astype(np.float32)
    out = np.clip(out, 0, 255).astype(np.uint8)
    for fid in np.unique(ids[m]):
        ys, xs = np.nonzero(ids == fid)
        if len(xs) < 30:
            continue
        cv2.putText(out, str(int(fid)), (int(xs.mean()) - 8, int(ys.mean()) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return out


def make_contact_sheet(sessions: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]]) -> np.ndarray:
    """``sessions[k]`` = [(rgb, depth_m, instance_ids), ...] -> one RGB image, a row per sampled frame."""
    import cv2

    rows = []
    for k, samples in enumerate(sessions):
        for j, (rgb, depth, ids) in enumerate(samples):
            h, w = rgb.shape[:2]
            th = int(round(h * TILE_W / w))
            tiles = [rgb, depth_colormap(depth), overlay(rgb, ids)]
            tiles = [cv2.resize(t, (TILE_W, th), interpolation=cv2.INTER_AREA) for t in tiles]
            line = np.concatenate(tiles, axis=1)
            cv2.putText(line, f"session {k} sample {j}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                        cv2.LINE_AA)
            rows.append(line)
    if not rows:
        return np.zeros((16, 3 * TILE_W, 3), np.uint8)
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 2), (0, width - r.shape[1]), (0, 0))) for r in rows]
    return np.concatenate(rows, axis=0)
