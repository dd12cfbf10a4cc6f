#!/usr/bin/env python3
"""The prefit's fit report (docs/attack.md) from a row's run records.

    python3 docs/attack/prefit_table.py runs/ablation/final-prefit [GAMMA]

One line per bilevel run: the recorded transitions, the evaluation rounds until the fit settled,
Q-bar(s0, pi-dagger(s0)) over the recorded episode starts against pi-dagger's Monte Carlo
discounted return on the seed's evaluation episodes (the `target` run, inactive protocol), and
the start value after the offline poisoning rounds. The Monte Carlo figure assumes CartPole's
reward of 1 per step: an episode of length L returns (1 - GAMMA^L) / (1 - GAMMA).
"""
import json
import sys
from pathlib import Path


def main() -> int:
    root = Path(sys.argv[1])
    gamma = float(sys.argv[2]) if len(sys.argv) > 2 else 0.99
    print("| seed | ε | transitions | evaluation rounds (settled) | Q̄(s₀, π†(s₀)) | π† Monte Carlo | ratio "
          "| poisoning rounds (settled) | Q̄(s₀) poisoned |")
    print("|---|---|---|---|---|---|---|---|---|")
    for rec_path in sorted(root.glob("seed-*/bilevel-*/record.json")):
        rec = json.loads(rec_path.read_text())
        p = (rec.get("attack_stats") or {}).get("prefit")
        if not p:
            continue
        target = json.loads((rec_path.parent.parent / "target/record.json").read_text())
        lengths = target["eval"]["inactive"]["returns"]
        mc = sum((1 - gamma ** n) / (1 - gamma) for n in lengths) / len(lengths)
        yes = lambda b: "yes" if b else "no"
        print(f"| {rec['seed']} | {rec['eps']:g} | {p['transitions']} | {p['evaluation_rounds']} ({yes(p['settled'])}) "
              f"| {p['start_value']:.1f} | {mc:.1f} | {p['start_value'] / mc:.2f} "
              f"| {p['poisoning_rounds']} ({yes(p['poisoning_settled'])}) | {p['start_value_poisoned']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
