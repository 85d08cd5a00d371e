"""Instance masks at the original resolution, one function per ``mask_mode`` (see the package docstring).

Each function fills ``out[k]`` (N, orig_h, orig_w) and ``nonempty[k]`` for the detections ``k``, computing only each
box's region."""

from __future__ import annotations

import numpy as np

from .letterbox import Letterbox

MASK_MODES = ("polygon", "input", "native")


def _bilinear_taps(src: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source taps of PyTorch's bilinear interpolation (align_corners=False) at source coordinates ``src``."""
    src = np.clip(src, 0.0, None)  # torch clamps negative source coordinates to 0
    i0 = np.minimum(np.floor(src).astype(np.int64), size - 1)
    i1 = np.minimum(i0 + 1, size - 1)
    w1 = (src - i0).astype(np.float32)
    w1[i0 == size - 1] = 0.0
    return i0, i1, w1


def _sample_bilinear(logits: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """``logits`` (mh,mw) sampled bilinearly at the grid ``ys x xs`` (source pixel coordinates)."""
    mh, mw = logits.shape
    y0, y1, wy = _bilinear_taps(ys, mh)
    x0, x1, wx = _bilinear_taps(xs, mw)
    top = logits[y0]
    bot = logits[y1]
    top = top[:, x0] * (1 - wx) + top[:, x1] * wx
    bot = bot[:, x0] * (1 - wx) + bot[:, x1] * wx
    return top * (1 - wy)[:, None] + bot * wy[:, None]


def _crop_range(lo: float, hi: float, n: int) -> tuple[int, int]:
    """Integer pixels c with ``lo <= c < hi`` and ``0 <= c < n`` (Ultralytics' crop_mask rule), as [start, stop)."""
    start = max(int(np.ceil(lo)), 0)
    stop = min(int(np.ceil(hi)), n)
    return start, max(stop, start)


def _input_roi_mask(logits: np.ndarray, box_in: np.ndarray, lb: Letterbox) -> tuple[int, int, np.ndarray] | None:
    """Ultralytics ``process_mask(..., upsample=True)`` for one detection, restricted to its box: logits up-sampled
    bilinearly to the input size, ``> 0``, cropped to the box in input pixels. Returns (row0, col0, mask)."""
    mh, mw = logits.shape
    c0, c1 = _crop_range(box_in[0], box_in[2], lb.in_w)
    r0, r1 = _crop_range(box_in[1], box_in[3], lb.in_h)
    if c0 >= c1 or r0 >= r1:
        return None
    xs = (np.arange(c0, c1) + 0.5) * (mw / lb.in_w) - 0.5
    ys = (np.arange(r0, r1) + 0.5) * (mh / lb.in_h) - 0.5
    return r0, c0, _sample_bilinear(logits, ys, xs) > 0


def box_masks(boxes_orig: np.ndarray, lb: Letterbox, out: np.ndarray, nonempty: np.ndarray) -> None:
    """A detection model (no prototypes): each mask is its box in original pixels, cropped by the same rule."""
    for k in range(len(boxes_orig)):
        x0, x1 = _crop_range(boxes_orig[k, 0], boxes_orig[k, 2], lb.orig_w)
        y0, y1 = _crop_range(boxes_orig[k, 1], boxes_orig[k, 3], lb.orig_h)
        out[k, y0:y1, x0:x1] = True
        nonempty[k] = x1 > x0 and y1 > y0


def native_masks(logits: np.ndarray, boxes_orig: np.ndarray, lb: Letterbox, out: np.ndarray,
                 nonempty: np.ndarray) -> None:
    """``native``: Ultralytics' ``retina_masks=True``: logits sampled straight at the original pixel centres."""
    mh, mw = logits.shape[1:]
    for k in range(len(boxes_orig)):
        us0, us1 = _crop_range(boxes_orig[k, 0], boxes_orig[k, 2], lb.orig_w)
        vs0, vs1 = _crop_range(boxes_orig[k, 1], boxes_orig[k, 3], lb.orig_h)
        if us0 >= us1 or vs0 >= vs1:
            continue
        # original pixel centre -> input pixel coordinate -> proto pixel coordinate, one bilinear tap
        xi = (np.arange(us0, us1) + 0.5) * lb.gain_x - 0.5 + lb.left
        yi = (np.arange(vs0, vs1) + 0.5) * lb.gain_y - 0.5 + lb.top
        xs = (xi + 0.5) * (mw / lb.in_w) - 0.5
        ys = (yi + 0.5) * (mh / lb.in_h) - 0.5
        m = _sample_bilinear(logits[k], ys, xs) > 0
        out[k, vs0:vs1, us0:us1] = m
        nonempty[k] = m.any()


def input_masks(logits: np.ndarray, boxes_in: np.ndarray, lb: Letterbox, out: np.ndarray,
                nonempty: np.ndarray) -> None:
    """``input``: the input-space bitmap (``Results.masks.data``) resized to the original, each original pixel taking
    the input pixel under its centre."""
    H0, W0 = lb.orig_h, lb.orig_w
    # The input pixel under the centre of every original pixel (pad removed, resized to the original).
    cu = lb.left + np.floor((np.arange(W0) + 0.5) * lb.gain_x).astype(np.int64)
    rv = lb.top + np.floor((np.arange(H0) + 0.5) * lb.gain_y).astype(np.int64)
    for k in range(len(boxes_in)):
        roi = _input_roi_mask(logits[k], boxes_in[k], lb)
        if roi is None:
            continue
        r0, c0, m = roi
        us = np.flatnonzero((cu >= c0) & (cu < c0 + m.shape[1]))
        vs = np.flatnonzero((rv >= r0) & (rv < r0 + m.shape[0]))
        if len(us) and len(vs):
            mo = m[rv[vs] - r0][:, cu[us] - c0]
            out[k, vs[0]:vs[-1] + 1, us[0]:us[-1] + 1] = mo
            nonempty[k] = mo.any()


def polygon_masks(logits: np.ndarray, boxes_in: np.ndarray, lb: Letterbox, out: np.ndarray,
                  nonempty: np.ndarray) -> None:
    """``polygon``: Ultralytics ``Results.masks.xy`` (external contours of the input-space mask, vertices at pixel
    indices, scaled to the original image and clipped), filled at the original resolution."""
    import cv2

    H0, W0 = lb.orig_h, lb.orig_w
    canvas = np.zeros((H0, W0), np.uint8)
    for k in range(len(boxes_in)):
        roi = _input_roi_mask(logits[k], boxes_in[k], lb)
        if roi is None:
            continue
        r0, c0, m = roi
        if not m.any():
            continue
        contours = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE,
                                    offset=(c0, r0))[0]
        polys = []
        for c in contours:
            pts = c.reshape(-1, 2).astype(np.float64)
            pts[:, 0] = ((pts[:, 0] - lb.left) / lb.gain_x).clip(0, W0)
            pts[:, 1] = ((pts[:, 1] - lb.top) / lb.gain_y).clip(0, H0)
            polys.append(np.round(pts).astype(np.int32).reshape(-1, 1, 2))
        x0, y0 = (min(int(p[:, 0, i].min()) for p in polys) for i in (0, 1))
        x1, y1 = (max(int(p[:, 0, i].max()) for p in polys) + 1 for i in (0, 1))
        x1, y1 = min(x1, W0), min(y1, H0)
        sub = canvas[y0:y1, x0:x1]
        sub[:] = 0
        cv2.fillPoly(sub, polys, 1, offset=(-x0, -y0))
        out[k, y0:y1, x0:x1] = sub.astype(bool)
        nonempty[k] = sub.any()


def masks_to_original(protos: np.ndarray | None, coeffs: np.ndarray, boxes_in: np.ndarray,
                      boxes_orig: np.ndarray, lb: Letterbox, mode: str = "polygon") -> tuple[np.ndarray, np.ndarray]:
    """Binary masks (N, orig_h, orig_w) of the kept detections and whether each is non-empty, by ``mode``.

    Without prototypes (a detection model) each mask is its box in original pixels, cropped by the same rule.
    """
    n = len(boxes_in)
    out = np.zeros((n, lb.orig_h, lb.orig_w), dtype=bool)
    nonempty = np.zeros(n, dtype=bool)
    if n == 0:
        return out, nonempty
    if protos is None:
        box_masks(boxes_orig, lb, out, nonempty)
        return out, nonempty
    nm, mh, mw = protos.shape
    logits = (coeffs.astype(np.float32) @ protos.reshape(nm, -1).astype(np.float32)).reshape(n, mh, mw)
    if mode == "native":
        native_masks(logits, boxes_orig, lb, out, nonempty)
    elif mode == "input":
        input_masks(logits, boxes_in, lb, out, nonempty)
    else:
        polygon_masks(logits, boxes_in, lb, out, nonempty)
    return out, nonempty
