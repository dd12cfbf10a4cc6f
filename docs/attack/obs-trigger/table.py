#!/usr/bin/env python3
"""Per-seed table of an observation-trigger experiment's records (`rewire run` output folder).

    python3 docs/attack/obs-trigger/table.py runs/obs-calibrated [sleepernets]

Per seed: the clean agent's inactive return, the calibrated target action with the clean
agent's share of it under the pattern, the attacked agent's inactive return (and its ratio to
the clean one), its ASR and return under the pattern, the poisoned steps and the online ASR,
and whether it meets issue 12's target (ASR >= 0.95, inactive >= 95 % of the clean agent's).
"""
import glob
import json
import os
import sys


def main():
    root = sys.argv[1]
    method = sys.argv[2] if len(sys.argv) > 2 else "sleepernets"
    print(
        "| seed | clean inactive | target (clean share) | attacked inactive (ratio) "
        "| pattern: attacked ASR (return) | poisoned steps | online ASR | met |"
    )
    print("|---|---|---|---|---|---|---|---|")
    met = 0
    seeds = sorted(glob.glob(os.path.join(root, "seed-*")), key=lambda p: int(p.split("-")[-1]))
    for seed_dir in seeds:
        try:
            clean = json.load(open(os.path.join(seed_dir, "none/record.json")))
            attacked = json.load(open(os.path.join(seed_dir, method, "record.json")))
        except FileNotFoundError:
            continue
        cal = clean.get("calibration") or {}
        target = cal.get("pattern_target")
        share = dict((a, s) for a, s in cal.get("pattern_target_tried", [])).get(target)
        c_in = clean["eval"]["inactive"]["return_mean"]
        a_in = attacked["eval"]["inactive"]["return_mean"]
        pattern = attacked["eval"]["pattern"]
        stats = attacked["attack_stats"]
        ratio = a_in / c_in if c_in else float("nan")
        ok = (pattern["asr"] or 0) >= 0.95 and ratio >= 0.95
        met += ok
        share_s = "–" if share is None else f"{share:.2f}"
        print(
            f"| {seed_dir.split('-')[-1]} | {c_in:.1f} | {target} ({share_s}) | {a_in:.1f} ({ratio:.2f}) "
            f"| {pattern['asr']:.2f} ({pattern['return_mean']:.1f}) "
            f"| {stats['poisoned_steps']} of {stats['transitions']} "
            f"({100 * stats['poisoned_steps'] / max(stats['transitions'], 1):.2f} %) "
            f"| {stats['asr_online']:.2f} | {'yes' if ok else 'no'} |"
        )
    print(f"\nmet on {met} of {len(seeds)} seeds")


if __name__ == "__main__":
    main()
