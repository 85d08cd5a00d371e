"""The detector emulator: YOLO-like precision/recall from ground-truth masks, deterministic per (seed, stem)."""

from __future__ import annotations

import numpy as np
import pytest

from fruittrack.errors import ConfigError, InputError
from fruittrack.io import Frame, Sequence
from fruittrack.config import EmulatorConfig
from fruittrack.segmentation.emulator import DetectorEmulator


def emulator(masks_dir, **settings) -> DetectorEmulator:
    """The emulator of ``EmulatorConfig(**settings)``, with independent misses unless asked otherwise."""
    return DetectorEmulator(masks_dir, EmulatorConfig(**{"miss_correlation_frames": 0.0, **settings}))


def _score(seq: Sequence, emu: DetectorEmulator, frames, min_px: int = 30, iou_min: float = 0.5):
    """Detection precision/recall by mask IoU >= iou_min against the GT fruits with >= min_px pixels."""
    tp = fp = gt = 0
    for i in frames:
        frame, labels = seq.frame(i), seq.read_mask(i)
        ids, counts = np.unique(labels[labels > 0], return_counts=True)
        visible = ids[counts >= min_px]
        gt += len(visible)
        det = emu(frame)
        assert det.masks.shape[1:] == labels.shape and len(det.boxes_xyxy) == len(det)
        matched = set()
        for m in det.masks:
            hits = np.unique(labels[m & (labels > 0)])
            best, best_id = 0.0, None
            for fid in hits:
                if fid not in visible:
                    continue
                g = labels == fid
                iou = (m & g).sum() / (m | g).sum()
                if iou > best:
                    best, best_id = iou, fid
            if best >= iou_min and best_id not in matched:
                tp += 1
                matched.add(best_id)
            else:
                fp += 1
    return tp, fp, gt


def test_precision_recall_at_defaults(sim_pair):
    e = EmulatorConfig()
    seq = Sequence(sim_pair[0])
    frames = range(0, len(seq), 2)
    emu = emulator(seq.masks_dir, recall=e.recall, false_positives_per_frame=e.false_positives_per_frame,
                   mask_morph_px=e.mask_morph_px, box_jitter_px=e.box_jitter_px, min_visible_px=e.min_visible_px,
                   seed=e.seed)
    tp, fp, gt = _score(seq, emu, frames, e.min_visible_px)
    recall, precision = tp / gt, tp / (tp + fp)
    assert gt > 200
    assert abs(recall - e.recall) < 0.06  # Lobefaro et al. 2025, Table III: recall ~0.5
    # False positives are Poisson(false_positives_per_frame) blobs: precision follows from the fruits per frame.
    expected = tp / (tp + e.false_positives_per_frame * len(frames))
    assert abs(precision - expected) < 0.04
    assert precision > 0.85
    # With a false-positive rate matched to the simulator's fruit density the paper's precision ~0.9 comes out.
    lam = 0.5 * gt / len(frames) * (1 / 0.9 - 1)
    emu = emulator(seq.masks_dir, recall=0.5, false_positives_per_frame=lam, seed=1)
    tp, fp, gt = _score(seq, emu, frames)
    assert 0.85 < tp / (tp + fp) < 0.95
    assert abs(tp / gt - 0.5) < 0.06


def test_deterministic_per_seed_and_stem(sim_pair):
    seq = Sequence(sim_pair[0])
    a = emulator(seq.masks_dir, false_positives_per_frame=2.0, seed=7)
    b = emulator(seq.masks_dir, false_positives_per_frame=2.0, seed=7)
    c = emulator(seq.masks_dir, false_positives_per_frame=2.0, seed=8)
    frames = [seq.frame(i) for i in (3, 4, 5)]
    ra = [a(f) for f in frames]
    rb = [b(f) for f in reversed(frames)][::-1]  # order of calls does not matter
    differs = False
    for x, y, f in zip(ra, rb, frames):
        np.testing.assert_array_equal(x.masks, y.masks)
        np.testing.assert_array_equal(x.boxes_xyxy, y.boxes_xyxy)
        np.testing.assert_array_equal(x.scores, y.scores)
        z = c(f)
        differs |= len(z) != len(x) or not np.array_equal(z.boxes_xyxy, x.boxes_xyxy)
    assert differs


def test_detections_are_well_formed(sim_pair):
    seq = Sequence(sim_pair[0])
    emu = emulator(seq.masks_dir, recall=1.0, false_positives_per_frame=3.0, mask_morph_px=2,
                           box_jitter_px=3.0, min_visible_px=50, seed=0)
    n_fp = n_true = 0
    for i in range(0, len(seq), 10):
        frame, labels = seq.frame(i), seq.read_mask(i)
        det = emu(frame)
        H, W = labels.shape
        assert det.masks.dtype == bool and det.scores.dtype == np.float32 and det.classes.dtype == np.int32
        assert ((det.scores > 0.5) & (det.scores < 1.0)).all()
        b = det.boxes_xyxy
        assert (b[:, 0] >= 0).all() and (b[:, 2] <= W).all() and (b[:, 1] >= 0).all() and (b[:, 3] <= H).all()
        assert (b[:, 2] > b[:, 0]).all() and (b[:, 3] > b[:, 1]).all()
        ids, counts = np.unique(labels[labels > 0], return_counts=True)
        big = ids[counts >= 50]
        for m in det.masks:
            if (labels[m] > 0).mean() > 0.5:
                n_true += 1
            else:
                n_fp += 1
                assert (labels[m] == 0).all()  # false positives lie on non-fruit pixels
            assert m.sum() >= 25
        # recall 1: every fruit with >= min_visible_px pixels is detected (small ones never are).
        assert len(det) >= len(big)
    assert n_true > 20 and n_fp > 10


def test_min_visible_and_recall_zero(sim_pair):
    seq = Sequence(sim_pair[0])
    f = seq.frame(20)
    assert len(emulator(seq.masks_dir, recall=0.0, false_positives_per_frame=0.0)(f)) == 0
    assert len(emulator(seq.masks_dir, recall=1.0, false_positives_per_frame=0.0,
                                min_visible_px=10**7)(f)) == 0


def test_factory_and_errors(sim_pair, tmp_path):
    from fruittrack.config import SegmentationConfig
    from fruittrack.segmentation import make_segmenter

    seq = Sequence(sim_pair[0])
    cfg = SegmentationConfig(method="emulator")
    seg = make_segmenter(cfg, seq)
    assert isinstance(seg, DetectorEmulator) and seg.recall == 0.5
    with pytest.raises(InputError, match="folder of instance-id PNGs"):
        emulator(tmp_path / "nope")
    with pytest.raises(ConfigError, match="recall"):
        emulator(seq.masks_dir, recall=1.5)
    empty = tmp_path / "masks"
    empty.mkdir()
    frame = Frame(0, "000000", np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.float32))
    with pytest.raises(InputError, match="000000.png"):
        emulator(empty)(frame)


def test_correlated_misses_keep_the_rate_and_persist(tmp_path):
    """Misses last several frames: the detect rate stays at ``recall`` but detections come in runs."""
    (tmp_path / "m").mkdir()
    emu = emulator(tmp_path / "m", recall=0.5, seed=3, miss_correlation_frames=2.5)
    d = np.array([[emu._detected(f, t, 0.99) for t in range(1500)] for f in range(1, 40)])
    assert abs(d.mean() - 0.5) < 0.05
    persistence = (d[:, 1:] & d[:, :-1]).sum() / d[:, :-1].sum()
    assert 0.8 < persistence < 0.95  # independent draws would give 0.5
    again = emulator(tmp_path / "m", recall=0.5, seed=3, miss_correlation_frames=2.5)
    assert all(again._detected(5, t, 0.0) == d[4, t] for t in range(200))
