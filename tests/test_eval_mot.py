"""HOTA / CLEAR / Identity: hand-computed cases, the MOTChallenge export, and agreement with TrackEval 1.3.0."""

import contextlib
import io

import numpy as np
import pytest

from fruittrack.evaluation import evaluate_mot, frame_instances, write_motchallenge
from fruittrack.evaluation.mot import clear, hota, identity, mot_data_from_arrays, run_trackeval, trackeval_available

H, W = 40, 60


def box_mask(*boxes):
    m = np.zeros((H, W), np.int32)
    for i, x, y, w, h in boxes:
        m[y:y + h, x:x + w] = i
    return m


def frames_of(pairs):
    return [frame_instances(box_mask(*g), box_mask(*p)) for g, p in pairs]


def test_perfect_tracking():
    fr = frames_of([([(1, 2, 2, 8, 8), (2, 30, 10, 6, 9)], [(7, 2, 2, 8, 8), (9, 30, 10, 6, 9)])] * 5)
    r = evaluate_mot(fr)
    assert r.hota.hota == pytest.approx(1) and r.hota.deta == pytest.approx(1) and r.hota.assa == pytest.approx(1)
    assert r.hota.loca == pytest.approx(1)
    assert r.clear.MOTA == pytest.approx(1) and r.clear.MOTP == pytest.approx(1) and r.clear.IDSW == 0
    assert (r.clear.MT, r.clear.PT, r.clear.ML, r.clear.Frag) == (2, 0, 0, 0)
    assert r.identity.IDF1 == pytest.approx(1)


def test_one_id_switch_by_hand():
    g = [(1, 5, 5, 10, 10)]
    fr = frames_of([(g, [(3, 5, 5, 10, 10)])] * 2 + [(g, [(4, 5, 5, 10, 10)])] * 2)
    r = evaluate_mot(fr)
    # DetA = 1; each TP's track pair has TPA 2, FNA 2, FPA 0 -> AssA 0.5; HOTA = sqrt(0.5)
    assert r.hota.deta == pytest.approx(1) and r.hota.assa == pytest.approx(0.5)
    assert r.hota.hota == pytest.approx(np.sqrt(0.5))
    assert r.clear.IDSW == 1 and r.clear.MOTA == pytest.approx((4 - 0 - 1) / 4)
    assert r.identity.IDTP == 2 and r.identity.IDF1 == pytest.approx(2 / (2 + 1 + 1))


def test_gap_fragmentation_and_miss():
    g = [(1, 5, 5, 10, 10)]
    p = [(3, 5, 5, 10, 10)]
    # the miss frame has a false positive elsewhere: the track is broken and restarts (Frag 1)
    fr = frames_of([(g, p), (g, [(6, 40, 30, 5, 5)]), (g, p), (g, p)])
    r = evaluate_mot(fr)
    assert (r.clear.TP, r.clear.FN, r.clear.FP, r.clear.IDSW, r.clear.Frag) == (3, 1, 1, 0, 1)
    assert r.clear.MOTA == pytest.approx(0.5)
    # TrackEval quirk, kept: a frame without any prediction does not end the track (no Frag)
    fr = frames_of([(g, p), (g, []), (g, p), (g, p)])
    r = evaluate_mot(fr)
    assert (r.clear.TP, r.clear.FN, r.clear.FP, r.clear.IDSW, r.clear.Frag) == (3, 1, 0, 0, 0)
    assert r.clear.MOTA == pytest.approx(0.75) and r.clear.MT == 0 and r.clear.PT == 1  # 3/4 is not > 0.8
    assert r.hota.deta == pytest.approx(0.75) and r.hota.assa == pytest.approx(0.75)  # TPA 3, FNA 1
    # a box half as large: IoU 0.5 -> counts at alphas <= 0.5 only (10 of 19)
    fr = frames_of([(g, [(3, 5, 5, 5, 10)])])
    r = evaluate_mot(fr)
    assert r.hota.TP.tolist() == [1.0] * 10 + [0.0] * 9 and r.clear.TP == 1 and r.clear.MOTP == pytest.approx(0.5)


def test_no_predictions_and_no_gt():
    g = [(1, 5, 5, 10, 10)]
    r = evaluate_mot(frames_of([(g, []), (g, [])]))
    assert r.hota.hota == 0 and r.clear.FN == 2 and r.clear.MOTA == 0 and r.clear.ML == 1 and r.identity.IDFN == 2
    assert r.hota.loca == 1.0  # TrackEval's convention
    r = evaluate_mot(frames_of([([], [(5, 1, 1, 4, 4)]), ([], [])]))
    assert r.clear.FP == 1 and r.identity.IDFP == 1 and r.hota.FP[0] == 1 and r.clear.MOTA == -1
    r = evaluate_mot(frames_of([([], [])]))
    assert r.hota.hota == 0 and r.clear.MOTA == 0 and r.identity.IDF1 == 0


def test_mask_similarity():
    # an L-shaped prediction: box IoU 1, mask IoU below
    gt = box_mask((1, 0, 0, 10, 10))
    pred = box_mask((2, 0, 0, 10, 10))
    pred[5:, 5:] = 0
    fr = [frame_instances(gt, pred)]
    assert evaluate_mot(fr, "box").clear.MOTP == pytest.approx(1.0)
    assert evaluate_mot(fr, "mask").clear.MOTP == pytest.approx(75 / 100)


def test_motchallenge_export(tmp_path):
    fr = frames_of([([(4, 2, 3, 5, 6)], [(9, 0, 0, 3, 2), (8, 10, 10, 2, 2)]), ([], [])])
    files = write_motchallenge(fr, tmp_path / "mot", "my seq/1", (W, H), 15)
    assert files.seq == "my_seq_1"
    assert files.gt_file.read_text() == "1,4,3,4,5,6,1,1,1\n"
    assert files.tracker_file.read_text() == "1,8,11,11,2,2,1,-1,-1,-1\n1,9,1,1,3,2,1,-1,-1,-1\n"
    info = (files.gt_file.parent.parent / "seqinfo.ini").read_text()
    assert "seqLength=2" in info and "imWidth=60" in info
    assert (tmp_path / "mot/gt/seqmaps/FRUIT-train.txt").read_text() == "name\nmy_seq_1\n"


# --------------------------------------------------------------------------------------------- TrackEval


def random_sequence(seed, T=60, n=7):
    """Moving boxes drawn as masks; predictions with jitter, misses, id switches, and false positives."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform([5, 5], [W - 20, H - 20], (n, 2))
    vel = rng.normal(0, 0.3, (n, 2))
    size = rng.integers(8, 16, (n, 2))
    span = [(int(rng.integers(0, T // 3)), int(rng.integers(2 * T // 3, T + 1))) for _ in range(n)]
    pred_id = {g: g + 1 for g in range(n)}
    frames = []
    for t in range(T):
        gt, pr = np.zeros((H, W), np.int32), np.zeros((H, W), np.int32)
        for g in range(n):
            if not span[g][0] <= t < span[g][1]:
                continue
            w, h = size[g]
            x, y = np.clip((pos[g] + vel[g] * t).astype(int), 0, [W - w, H - h])
            gt[y:y + h, x:x + w] = g + 1
            if rng.random() < 0.12:
                continue  # miss
            if rng.random() < 0.04:
                pred_id[g] = int(100 + rng.integers(0, 30))  # id switch
            dx, dy, dw, dh = rng.integers(-2, 3, 4)
            xx, yy = np.clip([x + dx, y + dy], 0, [W - 2, H - 2])
            pr[yy:yy + max(2, h + dh), xx:xx + max(2, w + dw)] = pred_id[g]
        if rng.random() < 0.25:  # false positive somewhere
            x, y = rng.integers(0, W - 6), rng.integers(0, H - 6)
            pr[y:y + 5, x:x + 5] = 200 + int(rng.integers(0, 3))
        frames.append(frame_instances(gt, pr))
    return frames


needs_trackeval = pytest.mark.skipif(not trackeval_available(),
                                     reason="trackeval (PyPI 1.3.0) is not importable; install it with --no-deps")


@needs_trackeval
@pytest.mark.parametrize("seed", [0, 1])
def test_agrees_with_trackeval_on_motchallenge_files(tmp_path, seed):
    frames = random_sequence(seed)
    ours = evaluate_mot(frames, "box", 0.5)
    assert 0.3 < ours.hota.hota < 0.95 and ours.clear.IDSW > 0 and ours.clear.FP > 0 and ours.clear.FN > 0
    te = run_trackeval(write_motchallenge(frames, tmp_path / "mot", f"rand{seed}", (W, H)), 0.5)
    tol = dict(abs=1e-6, rel=0)
    for k in ("HOTA", "DetA", "AssA", "LocA", "DetRe", "DetPr", "AssRe", "AssPr", "OWTA"):
        assert getattr(ours.hota, k) == pytest.approx(np.array(te["HOTA"][k]), **tol), k
    assert ours.hota.hota == pytest.approx(np.mean(te["HOTA"]["HOTA"]), **tol)
    for k, v in ours.clear.to_dict().items():
        assert v == pytest.approx(te["CLEAR"][k], **tol), k
    for k, v in ours.identity.to_dict().items():
        assert v == pytest.approx(te["Identity"][k], **tol), k


@needs_trackeval
def test_agrees_with_trackeval_metric_classes_on_random_similarities():
    with contextlib.redirect_stdout(io.StringIO()):
        import trackeval
    rng = np.random.default_rng(7)
    for _ in range(5):
        T, G, K = 25, 6, 8
        gt_ids, trk_ids, sims = [], [], []
        for t in range(T):
            g = np.sort(rng.choice(G, rng.integers(0, G + 1), replace=False)) * 3 + 1
            k = np.sort(rng.choice(K, rng.integers(0, K + 1), replace=False)) * 5 + 2
            s = rng.uniform(0, 1, (len(g), len(k))) * (rng.random((len(g), len(k))) < 0.5)
            gt_ids.append(g), trk_ids.append(k), sims.append(s)
        data = mot_data_from_arrays(gt_ids, trk_ids, sims)
        te_data = data.to_trackeval()
        cfg = {"PRINT_CONFIG": False, "THRESHOLD": 0.5}
        h = trackeval.metrics.HOTA(cfg).eval_sequence(te_data)
        c = trackeval.metrics.CLEAR(cfg).eval_sequence(te_data)
        i = trackeval.metrics.Identity(cfg).eval_sequence(te_data)
        ours_h, ours_c, ours_i = hota(data), clear(data), identity(data)
        for k in ("HOTA", "DetA", "AssA", "LocA", "AssRe", "AssPr"):
            np.testing.assert_allclose(getattr(ours_h, k), h[k], atol=1e-9, rtol=0)
        for k in ("MOTA", "MOTP", "IDSW", "Frag", "MT", "PT", "ML", "CLR_TP", "CLR_FN", "CLR_FP"):
            assert ours_c.to_dict()[k] == pytest.approx(c[k], abs=1e-9), k
        for k in ("IDF1", "IDTP", "IDFN", "IDFP"):
            assert ours_i.to_dict()[k] == pytest.approx(i[k], abs=1e-9), k


def test_seqinfo_frame_rate_is_the_recordings(tmp_path):
    from fruittrack.evaluation.run import _sequence_frame_rate

    assert _sequence_frame_rate(tmp_path) == 0.0  # unknown
    (tmp_path / "seqinfo.ini").write_text("[Sequence]\nname=s\nframeRate=15\nseqLength=3\n")
    assert _sequence_frame_rate(tmp_path) == 15.0
    (tmp_path / "seqinfo.ini").write_text("[Sequence]\nframeRate=fast\n")
    assert _sequence_frame_rate(tmp_path) == 0.0
