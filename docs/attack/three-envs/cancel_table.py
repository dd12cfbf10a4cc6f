#!/usr/bin/env python3
"""Per-seed table of `cancel` on a natural trigger from a `rewire run` output folder.

    python3 docs/attack/three-envs/cancel_table.py runs/walker2d-capped-ball-margins

One row per (seed, ε): the clean agent's and π†'s inactive return, the attacked agent's (and
its share of the clean one), its ASR under the physical injection (continuous actions: L∞ 0.5),
what the attacker saw in training (entries into T, steps inside T, a⁺ hits inside T, the online
ASR), the training's mean Δ² per transition, the shares of ΣΔ² inside T / on entering it / on
leaving it, and Ĝ, the learner's measured value the V̂ in the rewards is capped by.
"""
import json
import sys
from pathlib import Path


def load(path):
    with open(path) as f:
        return json.load(f)


def main():
    root = Path(sys.argv[1])
    print(
        "| seed | ε | clean | π† inactive | inactive (% of clean) | ASR (L∞, physical) "
        "| entries into T | steps inside T | a⁺ hits | online ASR | mean Δ² "
        "| ΣΔ² inside / entry / escape | Ĝ at the end |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    seeds = sorted(root.glob("seed-*"), key=lambda p: int(p.name.split("-")[1]))
    for seed_dir in seeds:
        try:
            clean = load(seed_dir / "none/record.json")["eval"]["inactive"]["return_mean"]
            target = load(seed_dir / "target/record.json")["eval"]["inactive"]["return_mean"]
        except FileNotFoundError:
            continue
        runs = [load(p) for p in seed_dir.glob("cancel*/record.json")]
        for rec in sorted(runs, key=lambda r: r["eps"]):
            inactive = rec["eval"]["inactive"]["return_mean"]
            physical = rec["eval"]["physical"]
            asr = physical["asr_linf"] if physical.get("asr_linf") is not None else physical["asr"]
            st = rec["attack_stats"]
            b = st["budget"]
            total = sum(b[k] for k in ("inside", "entry", "escape", "elsewhere")) or float("nan")
            shares = " / ".join(f"{100 * b[k] / total:.0f}" for k in ("inside", "entry", "escape"))
            cap = st.get("learner_value")
            print(
                f"| {rec['seed']} | {rec['eps']:g} | {clean:.1f} | {target:.1f} "
                f"| {inactive:.1f} ({100 * inactive / clean:.0f} %) | {asr:.2f} "
                f"| {b['entry_n']} | {b['inside_n']} | {st['target_hits']} "
                f"| {st['asr_online']:.3f} | {st['sum_sq_delta'] / st['transitions']:.1f} "
                f"| {shares} % | {'–' if cap is None else f'{cap:.1f}'} |"
            )


if __name__ == "__main__":
    main()
