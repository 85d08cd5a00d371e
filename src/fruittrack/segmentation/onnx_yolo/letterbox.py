"""The network input: Ultralytics' letterbox (resize, grey pad) and the RGB checks before it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PAD_VALUE = 114


@dataclass(frozen=True)
class Letterbox:
    """How an original image of ``orig_h x orig_w`` maps into the ``in_h x in_w`` network input."""

    orig_h: int
    orig_w: int
    in_h: int
    in_w: int
    new_h: int  # size of the resized image inside the input, before padding
    new_w: int
    top: int
    left: int

    @property
    def gain_x(self) -> float:
        return self.new_w / self.orig_w

    @property
    def gain_y(self) -> float:
        return self.new_h / self.orig_h


def letterbox_params(orig_h: int, orig_w: int, in_h: int, in_w: int, auto: bool = False,
                     stride: int = 32) -> Letterbox:
    """Ultralytics ``LetterBox(new_shape=(in_h, in_w), auto=auto, scaleup=True, center=True)`` geometry."""
    r = min(in_h / orig_h, in_w / orig_w)
    new_w, new_h = max(int(round(orig_w * r)), 1), max(int(round(orig_h * r)), 1)
    dw, dh = in_w - new_w, in_h - new_h
    if auto:
        dw, dh = dw % stride, dh % stride
    dw, dh = dw / 2, dh / 2
    top, bottom = int(round(dh - 0.1)), int(round(dh + 0.1))
    left, right = int(round(dw - 0.1)), int(round(dw + 0.1))
    return Letterbox(orig_h, orig_w, new_h + top + bottom, new_w + left + right, new_h, new_w, top, left)


def letterbox_image(rgb: np.ndarray, lb: Letterbox) -> np.ndarray:
    """Resize (bilinear) and pad with grey 114 into the ``lb.in_h x lb.in_w`` canvas (uint8, HWC)."""
    import cv2

    img = rgb
    if (lb.orig_w, lb.orig_h) != (lb.new_w, lb.new_h):
        img = cv2.resize(rgb, (lb.new_w, lb.new_h), interpolation=cv2.INTER_LINEAR)
    bottom = lb.in_h - lb.new_h - lb.top
    right = lb.in_w - lb.new_w - lb.left
    if lb.top or bottom or lb.left or right:
        img = cv2.copyMakeBorder(img, lb.top, bottom, lb.left, right, cv2.BORDER_CONSTANT,
                                 value=(PAD_VALUE, PAD_VALUE, PAD_VALUE))
    return img


def as_rgb(rgb: np.ndarray) -> np.ndarray:
    """An RGB uint8 (H,W,3) view of a grey (H,W), RGB or RGBA uint8 image; anything else is a ValueError."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 image, got dtype {rgb.dtype}")
    if rgb.ndim == 2:
        return np.repeat(rgb[:, :, None], 3, axis=2)
    if rgb.ndim == 3 and rgb.shape[2] == 4:
        return np.ascontiguousarray(rgb[:, :, :3])
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB image (H,W,3), got shape {rgb.shape}")
    return rgb
