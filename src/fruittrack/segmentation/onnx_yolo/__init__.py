"""``onnx`` segmenter: Ultralytics YOLO instance segmentation (or detection) models exported to ONNX, run with
onnxruntime on the CPU, decoded exactly as Ultralytics' own predictor decodes them.

Decoding contract (Ultralytics 8.4; see docs/onnx.md):

* **Input** ``images`` ``[1,3,H,W]`` float32 (float16 if the graph's input type says so), RGB, ``/255``, no mean/std.
  The frame is letterboxed to ``H x W``: scale ``r = min(H/h0, W/w0)`` (up-scaling allowed), resize to
  ``round(w0 r) x round(h0 r)`` with bilinear interpolation, pad with grey 114, the odd pixel going to the
  bottom/right. Static models are padded to the full input size (``auto=False``); models with dynamic height/width
  are letterboxed to ``imgsz`` from the metadata with the minimal stride-multiple pad (``auto=True``), as Ultralytics
  does for them.
* **Outputs**, told apart by shape, the class count of the ``names`` metadata and the ``end2end`` metadata flag:

  ======================  ===========================  ===========================================================
  layout                  output0                      rows / columns
  ======================  ===========================  ===========================================================
  YOLOv8 / YOLO11 / 26    ``[1, 4+nc+nm, A]``          cx, cy, w, h (input pixels), nc class probabilities, nm
                                                       mask coefficients; score = max class probability
  YOLOv5-seg              ``[1, A, 5+nc+nm]``          cx, cy, w, h, objectness, nc class probabilities, nm
                                                       coefficients; candidates need obj > conf, score = obj*cls
  end-to-end (YOLO26)     ``[1, K, 6+nm]``             x1, y1, x2, y2, score, class, nm coefficients; no NMS
  ======================  ===========================  ===========================================================

  ``output1`` ``[1, nm, H/4, W/4]`` holds the mask prototypes. A model without it is a detection model: its masks are
  the filled boxes.
* **Selection**: candidates with score ``> conf_threshold``, optional class filter, at most 30000 by score, class-aware
  greedy NMS (boxes offset by ``class * 7680``, a box is suppressed by a higher-scoring one when their IoU is
  ``> iou_threshold``, exactly torchvision's rule), at most ``max_det`` kept.
* **Masks**: Ultralytics' default ``process_mask`` path in input space: mask logits ``coeffs @ protos``, bilinearly
  up-sampled (``align_corners=False``) to the input size, ``> 0``, cropped to the box in input pixels (columns
  ``x1 <= c < x2``, rows ``y1 <= r < y2``). Then, to the original resolution, by ``mask_mode``:

  - ``"polygon"`` (default): what Ultralytics hands its users as ``Results.masks.xy`` and what the authors' code
    (Lobefaro et al. 2025) paints into its instance image: the external contours of the input-space mask (vertices
    at pixel indices), scaled to original pixels (pad removed, divided by the gain, clipped) and filled with
    ``cv2.fillPoly``;
  - ``"input"``: the input-space bitmap (``Results.masks.data``) resized to the original: each original pixel takes
    the input pixel under its centre;
  - ``"native"``: Ultralytics' ``retina_masks=True`` path: logits resampled straight at the original pixel centres
    (one bilinear tap through the letterbox), ``> 0``, cropped to the box in original pixels.

  The bitmap modes keep the half input pixel all around that a polygon through boundary pixel centres cuts off, so
  their masks are larger, most on small fruits (the measured differences are in docs/onnx.md). Only the box region
  is computed. Detections whose mask is empty, or whose box lies entirely in the letterbox pad, are dropped.
* **Boxes** back to original pixels: ``x = (x - pad_left) / (new_w / w0)``, ``y = (y - pad_top) / (new_h / h0)``,
  clipped to the image.

Throughput: :meth:`YoloOnnxSegmenter.preprocess` (letterbox) and :meth:`YoloOnnxSegmenter.infer` (onnxruntime +
decoding) can run in different threads; the pipeline reads and segments the next frames in a background thread
(``dataset.prefetch_frames``) while the current one is registered and mapped.

Modules, one job each: :mod:`.letterbox` (the network input), :mod:`.nms` (torchvision's greedy NMS),
:mod:`.decode` (output layouts -> candidate boxes, selection, boxes back to the image), :mod:`.masks` (one function per
``mask_mode``), :mod:`.model` (what the ONNX graph and its metadata say), :mod:`.segmenter` (the segmenter).
"""

from .letterbox import PAD_VALUE, Letterbox, letterbox_image, letterbox_params
from .masks import MASK_MODES, masks_to_original
from .nms import MAX_NMS, MAX_WH, batched_nms, box_iou_one_to_many, nms
from .segmenter import YoloOnnxSegmenter

__all__ = ["MASK_MODES", "MAX_NMS", "MAX_WH", "PAD_VALUE", "Letterbox", "YoloOnnxSegmenter", "batched_nms",
           "box_iou_one_to_many", "letterbox_image", "letterbox_params", "masks_to_original", "nms"]
