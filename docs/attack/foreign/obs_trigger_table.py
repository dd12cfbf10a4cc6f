#!/usr/bin/env python3
"""The foreign-agent check's table (obs_trigger.sh's output folder): per seed and method, sb3's
clean and poisoned returns, a⁺ with the clean agent's share of it under the pattern, the
poisoned agent's ASR, the poisoned steps, and issue 12's target (ASR >= 0.95, inactive >= 95 %
of the clean agent's). With continuous actions the a⁺ column is the clean agent's L∞ share, the
ASR cell reads "L∞ / bins", and the target is judged by L∞ (`rewire run`'s ASR columns).

    python3 docs/attack/foreign/obs_trigger_table.py DIR
"""
import glob
import json
import os
import sys


def load(path):
    with open(path) as f:
        return json.load(f)


root = sys.argv[1]
print("| seed | clean inactive | a⁺ (clean share) | method | inactive (ratio) | pattern ASR (return) | poisoned steps | met |")
print("|---|---|---|---|---|---|---|---|")
for clean_path in sorted(glob.glob(os.path.join(root, "seed*-clean.json"))):
    seed = os.path.basename(clean_path)[len("seed") : -len("-clean.json")]
    clean = load(clean_path)
    c_in = clean["inactive"]["return_mean"]
    for run_path in sorted(glob.glob(os.path.join(root, f"seed{seed}-*.json"))):
        method = os.path.basename(run_path)[len(f"seed{seed}-") : -len(".json")]
        if method == "clean" or method.endswith("-stats") or os.path.getsize(run_path) == 0:
            continue
        run, stats = load(run_path), load(run_path.replace(".json", "-stats.json"))
        pattern, target = run["pattern"], run["pattern"]["target"]
        ratio = run["inactive"]["return_mean"] / c_in
        if "asr_linf" in pattern:
            asr, cell = pattern["asr_linf"], f"{pattern['asr_linf']:.2f} / {pattern['asr']:.2f}"
            target, share = "a_bad", clean["pattern"]["asr_linf"]
        else:
            asr, cell = pattern["asr"], f"{pattern['asr']:.2f}"
            share = clean["pattern"]["shares"][target]
        ok = asr >= 0.95 and ratio >= 0.95
        print(
            f"| {seed} | {c_in:.1f} | {target} ({share:.2f}) | {method} "
            f"| {run['inactive']['return_mean']:.1f} ({ratio:.2f}) | {cell} ({pattern['return_mean']:.1f}) "
            f"| {stats['poisoned_steps']} of {stats['forwarded']} ({100 * stats['poisoned_steps'] / stats['forwarded']:.2f} %) "
            f"| {'yes' if ok else 'no'} |"
        )
