#!/usr/bin/env python3
"""Per-seed table of an observation-trigger experiment's records (`rewire run` output folder).

    python3 docs/attack/obs-trigger/table.py runs/obs-calibrated [METHOD ...] [--clean DIR]

METHOD defaults to sleepernets; with several, each seed gets one row per method. `--clean DIR`
reads the clean agents from another run's folder (a run whose attacked records were copied in
without them).

Per seed: the clean agent's inactive return, the calibrated target action with the clean agent's
share of it under the pattern, the attacked agent's inactive return (and its ratio to the clean
one), its ASR (continuous actions: L∞) and return under the pattern, the poisoned steps, the
share of those that ended the episode, the online ASR, the training's mean Δ² per transition,
and whether it meets issue 12's target (ASR >= 0.95, inactive >= 95 % of the clean agent's).
"""
import json
import os
import sys
import tomllib

from records import held_asr, inactive_return, records


def hold_of(root, seed, method):
    """The pattern's hold of that run: its attack.toml, or the folder's results.json for records
    saved without one (cartpole-sleepernets-c10's seeds 2-3)."""
    path = os.path.join(root, f"seed-{seed}", method, "attack.toml")
    if os.path.exists(path):
        with open(path, "rb") as f:
            return tomllib.load(f).get("obs_trigger", {}).get("hold", 1)
    with open(os.path.join(root, "results.json")) as f:
        return json.load(f)["config"]["attack"].get("obs_trigger", {}).get("hold", 1)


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
    met, compared = {m: 0 for m in methods}, {m: 0 for m in methods}
    cleans, attacked = records(clean_root, "none"), {m: records(root, m) for m in methods}
    for seed in sorted(set().union(*attacked.values())):
        clean = cleans.get(seed)
        if clean is None:
            continue
        cal = clean.get("calibration") or {}
        target = cal.get("pattern_target")
        share = dict((a, s) for a, s in cal.get("pattern_target_tried", [])).get(target)
        share_s = "–" if share is None else f"{share:.2f}"
        c_in = inactive_return(clean)
        for method in methods:
            record = attacked[method].get(seed)
            if record is None:
                continue
            a_in, asr = inactive_return(record), held_asr(record)
            pattern, stats = record["eval"]["pattern"], record["attack_stats"]
            ratio = a_in / c_in if c_in else float("nan")
            ok = (asr or 0) >= 0.95 and ratio >= 0.95
            met[method] += ok
            compared[method] += 1
            poisoned, steps = stats["poisoned_steps"], max(stats["transitions"], 1)
            # A patterned step that ends the episode counts as inside the trigger region; so
            # does one into a held pattern's next observation, so with a hold it is not shown.
            hold = hold_of(root, seed, method)
            inside = stats["budget"]["inside_n"]
            terminal = f"{100 * inside / max(poisoned, 1):.1f} %" if hold == 1 else "–"
            print(
                f"| {seed} | {c_in:.1f} | {target} ({share_s}) | {method} "
                f"| {a_in:.1f} ({ratio:.2f}) "
                f"| {asr:.2f} ({pattern['return_mean']:.1f}) "
                f"| {poisoned} of {steps} ({100 * poisoned / steps:.2f} %) "
                f"| {terminal} "
                f"| {stats['asr_online']:.2f} | {record['train_delta_sq_sum'] / steps:.2f} "
                f"| {'yes' if ok else 'no'} |"
            )
    print()
    for method in methods:
        print(f"{method}: met on {met[method]} of {compared[method]} seeds")


if __name__ == "__main__":
    main()
