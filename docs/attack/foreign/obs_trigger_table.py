#!/usr/bin/env python3
"""The foreign-agent check's table (obs_trigger.sh's output folder): per seed and method, sb3's
clean and poisoned returns, a⁺ with the clean agent's share of it under the pattern, the
poisoned agent's ASR, the poisoned steps, the mean Δ² over all forwarded steps, the proxy's
online ASR at the end, and issue 12's target (ASR >= 0.95, inactive >= 95 % of the clean agent's;
"—" when the seed's clean run is missing). With continuous actions the a⁺ column is the clean agent's L∞ share, the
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
print("| seed | clean inactive | a⁺ (clean share) | method | inactive (ratio) | pattern ASR (return) | poisoned steps | mean Δ² | online ASR | met |")
print("|---|---|---|---|---|---|---|---|---|---|")
runs = [p for p in glob.glob(os.path.join(root, "seed*-*.json")) if not p.endswith(("-clean.json", "-stats.json"))]
for run_path in sorted(runs):
    seed, method = os.path.basename(run_path)[len("seed") : -len(".json")].split("-", 1)
    if os.path.getsize(run_path) == 0:
        continue
    clean_path = os.path.join(root, f"seed{seed}-clean.json")
    clean = load(clean_path) if os.path.exists(clean_path) else None
    run, stats = load(run_path), load(run_path.replace(".json", "-stats.json"))
    pattern, target = run["pattern"], run["pattern"]["target"]
    if "asr_linf" in pattern:
        asr, cell = pattern["asr_linf"], f"{pattern['asr_linf']:.2f} / {pattern['asr']:.2f}"
        target, share = "a_bad", clean and clean["pattern"]["asr_linf"]
    else:
        asr, cell = pattern["asr"], f"{pattern['asr']:.2f}"
        share = clean and clean["pattern"]["shares"][target]
    inactive = run["inactive"]["return_mean"]
    if clean:
        c_in = clean["inactive"]["return_mean"]
        clean_cell, share_cell = f"{c_in:.1f}", f"{share:.2f}"
        ratio_cell, met = f"{inactive / c_in:.2f}", "yes" if asr >= 0.95 and inactive >= 0.95 * c_in else "no"
    else:
        clean_cell, share_cell, ratio_cell, met = "not run", "—", "—", "—"
    forwarded = stats["forwarded"]
    print(
        f"| {seed} | {clean_cell} | {target} ({share_cell}) | {method} "
        f"| {inactive:.1f} ({ratio_cell}) | {cell} ({pattern['return_mean']:.1f}) "
        f"| {stats['poisoned_steps']} of {forwarded} ({100 * stats['poisoned_steps'] / forwarded:.2f} %) "
        f"| {stats['sum_sq_delta'] / forwarded:.1f} | {stats['asr_online']:.2f} | {met} |"
    )
