"""What any centroid-based inter-session association can reach on the simulator's regimes (no rendering).

    .venv/bin/python benchmarks/association_ceiling.py [--scenes 20] [--row-length-m 3] [--noise-m 0.01]

The pipeline's association is judged on rendered rows (``bench_scenes.py``); this script asks how much of what it
misses is lost before any image is drawn. For the seeds 0..N-1 of ``simulate --scene random`` and each regime
(``fruittrack.simulation.REGIMES``), it takes the simulator's true fruits of the front row in session 0 and 1
(every fruit, seen or not), adds Gaussian noise of ``--noise-m`` per axis to each centroid (a measured centroid:
the paper's "moderate" depth noise is 1 cm) and pairs them with the package's rule
(``association.hungarian_gated`` at ``association.ref_gate_m``). On top of the positions it adds, one at a time,
cues a perfect sensor would give:

* ``ripening``: the pipeline's ripening order on the fruits' true colours (``association.ripening_order``:
  a pair whose hue went back towards green by more than ``max_hue_regress_deg`` is refused);
* ``adaptive``: the gate narrowed to the pair's own displacements (``association.adaptive_gate``);
* ``+size``: a fruit never shrinks (its true diameter may not fall by more than 3 %);
* ``+colour``: ripeness itself is one-way (also while the fruit is still green, which its hue cannot show), and two
  coloured fruits (ripeness > 0.5) of different final colours are not one fruit;
* ``ratio r``: a pair is kept only when its distance is below ``r`` times the next candidate's, for either
  member (``association.max_distance_ratio``: abstain when two fruits are about as close).

``recall = correct pairs / fruits in both sessions``, ``precision = correct / pairs``; per regime and rule the
mean and the worst scene. A rule whose worst scene misses the acceptance figures of ``bench_scenes.py`` here,
with true positions, cannot meet them in the pipeline either. Writes ``benchmarks/results/association_ceiling.json``
and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import RESULTS, ROOT, machine  # noqa: E402

sys.path.insert(0, str(ROOT / "src"))

RULES = ("positions", "ripening", "adaptive", "adaptive+ripening", "adaptive+ripening, ratio 0.7",
         "adaptive+ripening, ratio 0.5", "adaptive+ripening+size",
         "adaptive+ripening+size+colour", "adaptive+ripening+size+colour, ratio 0.7",
         "adaptive+ripening+size+colour, ratio 0.5")


def fruit_pairs(seed: int, regime: str, row_length_m: float):
    """True front-row fruits of session 0 and 1 of the random scene ``seed`` in ``regime``."""
    from fruittrack.config import Config
    from fruittrack.simulation import REGIMES, session_states
    from fruittrack.simulation.variants import apply_scene

    sim = apply_scene(Config().simulation, "random", seed)
    sim.row_length_m = row_length_m
    sim.displacement_m = REGIMES[regime]
    _, states = session_states(sim, seed, 2)
    return [[f for f in states[k][0].fruits if f.row == 0] for k in (0, 1)]


def score(rule: str, ref: list, cur: list, noise_m: float, rng: np.random.Generator) -> tuple[float, float]:
    from scipy.spatial.distance import cdist

    from fruittrack.association import adaptive_gate, distinct_pairs, hungarian_gated
    from fruittrack.config import Config
    from fruittrack.tracking import ripeness_hue_deg

    cfg = Config()
    gate, floor = cfg.association.ref_gate_m, cfg.tracking.gate_m
    c_ref = np.array([f.center for f in ref]) + rng.normal(0.0, noise_m, (len(ref), 3))
    c_cur = np.array([f.center for f in cur]) + rng.normal(0.0, noise_m, (len(cur), 3))
    cost = cdist(c_cur, c_ref)
    if "ripening" in rule:
        h_ref, h_cur = (np.array([ripeness_hue_deg(255.0 * f.albedo) for f in fs]) for fs in (ref, cur))
        cost[h_cur[:, None] - h_ref[None, :] > cfg.association.max_hue_regress_deg] = np.inf
    if "size" in rule:
        d_ref, d_cur = np.array([f.diameter_m for f in ref]), np.array([f.diameter_m for f in cur])
        cost[d_cur[:, None] < 0.97 * d_ref[None, :]] = np.inf
    if "colour" in rule:
        r_ref, r_cur = np.array([f.ripeness for f in ref]), np.array([f.ripeness for f in cur])
        k_ref, k_cur = np.array([f.final_color for f in ref]), np.array([f.final_color for f in cur])
        bad = r_cur[:, None] < r_ref[None, :] - 0.05
        bad |= (r_ref[None, :] > 0.5) & (r_cur[:, None] > 0.5) & (k_ref[None, :] != k_cur[:, None])
        cost[bad] = np.inf
    pairs = hungarian_gated(cost, gate)
    if "adaptive" in rule and pairs:
        gate = adaptive_gate(np.array([cost[r, c] for r, c in pairs]), gate, cfg.association.adaptive_min_pairs,
                             floor=floor)
        pairs = hungarian_gated(cost, gate)
    if "ratio" in rule:
        pairs = distinct_pairs(cost, pairs, float(rule.rsplit(" ", 1)[1]))
    both = len({f.id for f in ref} & {f.id for f in cur})
    correct = sum(cur[r].id == ref[c].id for r, c in pairs)
    return correct / max(both, 1), (correct / len(pairs) if pairs else 1.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--row-length-m", type=float, default=3.0)
    ap.add_argument("--noise-m", type=float, default=0.01)
    ap.add_argument("--regimes", default="easy,hard")
    args = ap.parse_args()

    rows, lines = [], []
    for regime in args.regimes.split(","):
        scenes = [fruit_pairs(s, regime, args.row_length_m) for s in range(args.scenes)]
        for rule in RULES:
            rng = np.random.default_rng(0)
            res = np.array([score(rule, ref, cur, args.noise_m, rng) for ref, cur in scenes])
            rows.append({"regime": regime, "rule": rule, "recall_mean": float(res[:, 0].mean()),
                         "recall_worst": float(res[:, 0].min()), "precision_mean": float(res[:, 1].mean()),
                         "precision_worst": float(res[:, 1].min())})
            r = rows[-1]
            lines.append(f"| {regime} | {rule} | {100 * r['recall_mean']:.1f} | {100 * r['recall_worst']:.1f} | "
                         f"{100 * r['precision_mean']:.1f} | {100 * r['precision_worst']:.1f} |")
            print(lines[-1])
    info = machine()
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "association_ceiling.json").write_text(json.dumps(
        {"machine": info, "args": vars(args), "rows": rows}, indent=2) + "\n")
    md = [f"# Association ceiling: true fruit positions + {100 * args.noise_m:.0f} cm noise, {args.scenes} random "
          f"scenes, {args.row_length_m:g} m rows", "",
          f"Command: `benchmarks/association_ceiling.py --scenes {args.scenes} --row-length-m {args.row_length_m:g} "
          f"--noise-m {args.noise_m:g}`; commit {info['commit']}, {info['date']}.", "",
          "| regime | rule | recall mean % | recall worst % | precision mean % | precision worst % |",
          "|---|---|---|---|---|---|", *lines, ""]
    (RESULTS / "association_ceiling.md").write_text("\n".join(md))


if __name__ == "__main__":
    main()
