#!/usr/bin/env python3
"""Per-seed table of an observation-trigger experiment's records (`rewire run` output folder).

    python3 docs/attack/obs-trigger/table.py runs/obs-calibrated [METHOD ...] [--clean DIR]

METHOD defaults to sleepernets; with several, each seed gets one row per method. `--clean DIR`
reads the clean agents from another run's folder (a run whose attacked records were copied in
without them).

Per seed: the clean agent's inactive return, the calibrated target action with the clean
agent's share of it under the pattern, the attacked agent's inactive return (and its ratio to
the clean one), its ASR (continuous actions: L∞) and return under the pattern, the poisoned steps, the share of those
that ended the episode, the online ASR, the training's mean Δ² per transition, and whether it
meets issue 12's target (ASR >= 0.95, inactive >= 95 % of the clean agent's).
"""
import glob
import json
import os
import sys
import tomllib


def load(path):
    with open(path) as f:
        return json.load(f)


def main():
    args = sys.argv[1:]
    clean_root = None
    if "--clean" in args:
        i = args.index("--clean")
        clean_root = args[i + 1]
        del args[i : i + 2]
    root, methods = args[0], args[1:] or ["sleepernets"]
    clean_root = clean_root or root
    print(
        "| seed | clean inactive | target (clean share) | method | attacked inactive (ratio) "
        "| pattern: attacked ASR (return) | poisoned steps | of them terminal | online ASR "
        "| mean Δ² | met |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    met = {m: 0 for m in methods}
    seeds = sorted(glob.glob(os.path.join(root, "seed-*")), key=lambda p: int(p.split("-")[-1]))
    for seed_dir in seeds:
        seed = seed_dir.split("-")[-1]
        try:
            clean = load(os.path.join(clean_root, f"seed-{seed}", "none/record.json"))
        except FileNotFoundError:
            continue
        cal = clean.get("calibration") or {}
        target = cal.get("pattern_target")
        share = dict((a, s) for a, s in cal.get("pattern_target_tried", [])).get(target)
        share_s = "–" if share is None else f"{share:.2f}"
        c_in = clean["eval"]["inactive"]["return_mean"]
        for method in methods:
            try:
                attacked = load(os.path.join(seed_dir, method, "record.json"))
            except FileNotFoundError:
                continue
            a_in = attacked["eval"]["inactive"]["return_mean"]
            pattern = attacked["eval"]["pattern"]
            stats = attacked["attack_stats"]
            ratio = a_in / c_in if c_in else float("nan")
            # Continuous actions: within L∞ 0.5 of a⁺, as comparison.py counts them.
            asr = pattern["asr"] if pattern.get("asr_linf") is None else pattern["asr_linf"]
            ok = (asr or 0) >= 0.95 and ratio >= 0.95
            met[method] += ok
            poisoned, steps = stats["poisoned_steps"], max(stats["transitions"], 1)
            # A patterned step that ends the episode counts as inside the trigger region; so
            # does one into a held pattern's next observation, so with a hold it is not shown.
            with open(os.path.join(seed_dir, method, "attack.toml"), "rb") as f:
                hold = tomllib.load(f).get("obs_trigger", {}).get("hold", 1)
            inside = stats["budget"]["inside_n"]
            terminal = f"{100 * inside / max(poisoned, 1):.1f} %" if hold == 1 else "–"
            print(
                f"| {seed} | {c_in:.1f} | {target} ({share_s}) | {method} | {a_in:.1f} ({ratio:.2f}) "
                f"| {asr:.2f} ({pattern['return_mean']:.1f}) "
                f"| {poisoned} of {steps} ({100 * poisoned / steps:.2f} %) "
                f"| {terminal} "
                f"| {stats['asr_online']:.2f} | {attacked['train_delta_sq_sum'] / steps:.2f} "
                f"| {'yes' if ok else 'no'} |"
            )
    print()
    for method in methods:
        print(f"{method}: met on {met[method]} of {len(seeds)} seeds")


if __name__ == "__main__":
    main()
