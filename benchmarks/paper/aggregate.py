"""From the raw run records to per-table figures (fractions; the results .json's "tables"), and the headline check:
does the 3D method beat the 2D baselines on association recall?"""

from __future__ import annotations

import statistics

from .settings import BLOCKS, NOISE_LEVELS, OURS, REGIMES


def mean(xs):
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def std(xs):
    xs = [x for x in xs if x is not None]
    return statistics.pstdev(xs) if len(xs) > 1 else (0.0 if xs else None)


def _g(d, *path):
    for k in path:
        if d is None:
            return None
        d = d.get(k)
    return d


def _select(runs: list, **task) -> list:
    """The runs whose task has every given value."""
    return [r for r in runs if all(r["task"].get(k) == v for k, v in task.items())]


def _block_variants():
    for block, B in BLOCKS.items():
        for v in B["variants"]:
            yield block, v


def table3_rows(maps: list) -> list:
    """Table III: detection and intra-session association of the map runs, per detector x variant."""
    rows = []
    for block, v in _block_variants():
        sel = _select(maps, block=block, variant=v)
        e = [r["eval"] for r in sel]
        rows.append({
            "block": block, "variant": v, "runs": len(sel),
            **{f"det_{k}": [_g(x, "detection", k) for x in e] for k in ("accuracy", "precision", "recall", "f1")},
            "ass_recall": [_g(x, "association", "recall") for x in e],
            "ass_f1": [_g(x, "association", "f1") for x in e],
            "tp": sum(_g(x, "association", "tp") or 0 for x in e), "fn": sum(_g(x, "association", "fn") or 0 for x in e),
            "hz": [r["summary"]["fps"] for r in sel]})
    return rows


def _per_regime(assocs: list):
    """Per detector x variant x regime: the row's key fields and the evaluations of its associate runs."""
    for block, v in _block_variants():
        for regime in REGIMES:
            sel = _select(assocs, block=block, variant=v, regime=regime)
            yield {"block": block, "variant": v, "regime": regime, "runs": len(sel)}, sel, [r["eval"] for r in sel]


def table4_rows(assocs: list) -> list:
    """Table IV: inter-session association of the associate runs, per detector x variant x regime."""
    return [{
        **key,
        **{f"det_{k}": [_g(x, "detection", k) for x in e] for k in ("accuracy", "recall", "f1")},
        "recall": [_g(x, "inter_association", "recall") for x in e],
        "f1": [_g(x, "inter_association", "f1") for x in e],
        "tp": sum(_g(x, "inter_association", "tp") or 0 for x in e),
        "fn": sum(_g(x, "inter_association", "fn") or 0 for x in e),
        "ignored": sum(_g(x, "inter_association", "ignored") or 0 for x in e),
        "hz": [r["summary"]["fps"] for r in sel]} for key, sel, e in _per_regime(assocs)]


def table1_rows(assocs: list) -> list:
    """Table I: fruit matching on the 3D maps of the associate runs, per detector x variant x regime."""
    return [{
        **key,
        **{k: [_g(x, "map", k) for x in e] for k in ("accuracy", "accuracy_total", "precision", "recall", "f1")},
        **{k: sum(_g(x, "map", k) or 0 for x in e) for k in ("tpm", "wpm", "tn", "fn", "fp", "matched",
                                                               "pred_instances", "gt_instances")},
        "gt_fruits_in_both": None} for key, _, e in _per_regime(assocs)]


def _odometry_row(stage: str, variant: str, regime: str, sel: list) -> dict:
    e = [r["eval"] for r in sel]
    return {"stage": stage, "variant": variant, "regime": regime,
            "drift_m": [_g(x, "trajectory", "drift_m") for x in e],
            "ate_m": [_g(x, "trajectory", "ate_rmse_m") for x in e],
            "path_m": [_g(x, "trajectory", "path_length_m") for x in e],
            "failures": [r["summary"].get("odometry_failures") for r in sel]}


def odometry_rows(maps: list, assocs: list) -> list:
    """Odometry drift of the emulator runs of the 3D variants: the map run, then the associate run of each regime."""
    rows = []
    for block, v in _block_variants():
        if block != "emulator" or v not in (OURS, "centers3d_paper"):
            continue
        rows.append(_odometry_row("map", v, "-", _select(maps, block=block, variant=v)))
        for regime in REGIMES:
            rows.append(_odometry_row("associate", v, regime, _select(assocs, block=block, variant=v, regime=regime)))
    return rows


def table5_row(R: dict, assocs: list, regime: str) -> dict:
    """Table V: the GT displacements and the matched displacements of the 3D variants, pooled over seeds."""
    gt = [d for s, ds in sorted(R["gt_displacement"][regime].items()) for d in ds]
    row = {"regime": regime, "gt_m": gt}
    for block in BLOCKS:
        for v in (OURS, "centers3d_paper"):
            sel = _select(assocs, block=block, variant=v, regime=regime)
            row[f"ours_{block}_{v}_m"] = [d for r in sel for d in r["associations"]["displacement_m"]]
            row[f"ours_{block}_{v}_confirmed_m"] = [d for r in sel
                                                    for d in r["associations"].get("displacement_confirmed_m", [])]
    return row


def table6_rows(assocs: list, noise: list, regime: str) -> list:
    """Table VI: the noise-free run of the noise seed, then each noise level's runs."""
    base = [r for r in assocs if r["task"]["block"] == "emulator" and r["task"]["variant"] == OURS
            and r["task"]["regime"] == regime and r["task"]["seed"] == min(x["task"]["seed"] for x in noise or assocs)]
    rows = [{"regime": regime, "level": None, "sigma_m": 0.0, "invalid": 0.0,
             "recall": [_g(r["eval"], "inter_association", "recall") for r in base],
             "f1": [_g(r["eval"], "inter_association", "f1") for r in base]}]
    for li, (sigma, inv) in enumerate(NOISE_LEVELS):
        sel = [r for r in noise if r["task"]["regime"] == regime and r["task"]["level"] == li]
        rows.append({"regime": regime, "level": li, "sigma_m": sigma, "invalid": inv,
                     "recall": [_g(r["eval"], "inter_association", "recall") for r in sel],
                     "f1": [_g(r["eval"], "inter_association", "f1") for r in sel],
                     "map_f1": [_g(r["eval"], "map", "f1") for r in sel],
                     "drift_m": [_g(r["eval"], "trajectory", "drift_m") for r in sel]})
    return rows


def aggregate(R: dict) -> dict:
    """Per-table figures (fractions) from the raw run records: the .json's "tables"."""
    runs = R["runs"]
    maps = [r for r in runs if r["task"]["kind"] == "map"]
    assocs = [r for r in runs if r["task"]["kind"] == "associate" and "level" not in r["task"]]
    noise = [r for r in runs if "level" in r["task"]]
    return {"table1": table1_rows(assocs), "table3": table3_rows(maps), "table4": table4_rows(assocs),
            "table5": [table5_row(R, assocs, regime) for regime in REGIMES],
            "table6": [row for regime in REGIMES for row in table6_rows(assocs, noise, regime)],
            "odometry": odometry_rows(maps, assocs)}


def checks(T: dict) -> list:
    """Does the 3D method beat centers2d and iou on association recall (Tables III and IV)?"""
    out = []
    for block in BLOCKS:
        for table, regimes in (("table3", [None]), ("table4", list(REGIMES))):
            for regime in regimes:
                rows = {r["variant"]: mean(r["ass_recall"] if table == "table3" else r["recall"])
                        for r in T[table] if r["block"] == block and (regime is None or r["regime"] == regime)}
                for ours in (OURS, "centers3d_paper"):
                    if rows.get(ours) is None:
                        continue
                    base = {k: rows.get(k) for k in ("centers2d", "iou") if k in rows}
                    merged = {k: rows.get(k) for k in ("centers2d_merge", "iou_merge") if k in rows}
                    out.append({"table": table, "block": block, "regime": regime or "-", "variant": ours,
                                "recall": rows[ours], "others": base, "merged": merged,
                                "beats_2d": all(v is None or rows[ours] > v for v in base.values()),
                                "beats_2d_merged": (all(v is None or rows[ours] > v for v in merged.values())
                                                    if merged else None)})
    return out
