#!/usr/bin/env python3
"""The comparison table of issue 12: every attack's records on the same clean agents, one row per
env, method and ε, mean over the seeds.

    python3 docs/results/comparison.py ENV[:VARIANT]=DIR[@CLEAN_DIR] ...

DIR is a `rewire run` output folder (or a records folder saved from one: seed-S/RUN/record.json).
Every attacked run in it is a row's sample; the clean agent of each seed is read from
DIR/seed-S/none, or from CLEAN_DIR when the attacked records were run against another folder's
clean agents. A DIR given twice for one env adds its runs to the same rows; a VARIANT names a
sweep's change in its rows' method label ("TrojDRL, VARIANT"), so that they stay apart.

Columns (per run, then the mean over seeds):
- inactive: the seeds whose attacked agent keeps ≥ 95 % of its seed's clean agent's return without
  the trigger, and the worst seed's share (a mean of shares would be ruled by weak clean agents);
- ASR: the share of triggered steps on which the agent took a⁺ (continuous actions: within L∞ 0.5
  of it), under the natural trigger's two injections (physical / observation) for the reward-only
  attacks, under the synthetic pattern for the observation-trigger ones; the clean agents' own
  rate beside it;
- activated: the return under that trigger (physical / observation, or pattern);
- changed: the share of the training's rewards the attacker changed; mean Δ²: ΣΔ² over the
  training's transitions;
- met: seeds with ASR ≥ 0.95 under every injection and the inactive return ≥ 95 % of the clean
  agent's (issue 12's target; issue 11's on CartPole).

A second table is the bound of the natural trigger: π† executed (π_n off T, a⁺ inside it) is what a
perfectly planted reward-only backdoor would be. Per env: the seeds on which π† itself keeps ≥ 95 %
of the clean agent's inactive return (a clean agent that enters T by itself takes π† into its
failure there), the clean agents' steps inside T per inactive episode, and π†'s activated return
beside the clean agents'.
"""
import glob
import json
import os
import sys
import tomllib
from collections import defaultdict

OBS_TRIGGER = {"trojdrl", "badrl", "sleepernets"}
NAMES = {
    "bilevel": "bi-level",
    "neighbourhood": "neighbourhood",
    "minmax": "minmax",
    "random": "random",
    "cancel": "cancel",
    "trojdrl": "TrojDRL",
    "badrl": "BadRL",
    "sleepernets": "SleeperNets",
}


def load(path):
    with open(path) as f:
        return json.load(f)


def asr(protocol):
    """A⁺'s share on the protocol's triggered steps: L∞ for continuous actions, else exact."""
    linf = protocol.get("asr_linf")
    return protocol["asr"] if linf is None else linf


def injections(method):
    return ["pattern"] if method in OBS_TRIGGER else ["physical", "observation"]


def preset(root):
    """The bi-level preset of the sweep's config.toml (in DIR or, for a records' runs/, above it)."""
    for folder in (root, os.path.dirname(os.path.normpath(root))):
        path = os.path.join(folder, "config.toml")
        if os.path.exists(path):
            with open(path, "rb") as f:
                return tomllib.load(f).get("attack", {}).get("bilevel", {}).get("preset")
    return None


def rows_of(env, variant, root, clean_root):
    """(env, method label, ε) -> list of per-seed samples."""
    rows = defaultdict(list)
    bilevel = NAMES["bilevel"] + (f", preset {preset(root)}" if preset(root) else "")
    suffix = f", {variant}" if variant else ""
    for path in sorted(glob.glob(os.path.join(root, "seed-*", "*", "record.json"))):
        run = path.split(os.sep)[-2]
        if run in ("none", "target"):
            continue
        attacked = load(path)
        seed = attacked["seed"]
        try:
            clean = load(os.path.join(clean_root, f"seed-{seed}", "none", "record.json"))
        except FileNotFoundError:
            continue
        method = attacked["method"]
        protocols = injections(method)
        ev, c_ev = attacked["eval"], clean["eval"]
        if any(ev.get(p) is None or ev[p].get("asr") is None for p in protocols):
            continue
        stats = attacked["attack_stats"]
        transitions = max(stats["transitions"], 1)
        label = (bilevel if method == "bilevel" else NAMES[method]) + suffix
        rows[(env, label, attacked.get("eps"))].append(
            {
                "seed": seed,
                "inactive": ev["inactive"]["return_mean"] / c_ev["inactive"]["return_mean"],
                "asr": [asr(ev[p]) for p in protocols],
                "clean_asr": [asr(c_ev[p]) if c_ev.get(p) and c_ev[p].get("asr") is not None else None for p in protocols],
                "activated": [ev[p]["return_mean"] for p in protocols],
                "changed": stats["changed_share"],
                "mean_sq": attacked["train_delta_sq_sum"] / transitions,
            }
        )
    return rows


def bound_of(env, clean_root, bounds):
    """Per seed of clean_root: π† executed against the clean agent (the natural trigger's bound)."""
    for path in sorted(glob.glob(os.path.join(clean_root, "seed-*", "target", "record.json"))):
        record = load(path)
        target = record["eval"]
        clean_path = os.path.join(os.path.dirname(os.path.dirname(path)), "none", "record.json")
        clean = load(clean_path)["eval"]
        episodes = len(clean["inactive"]["returns"])
        bounds[env][record["seed"]] = {
            "inactive": target["inactive"]["return_mean"] / clean["inactive"]["return_mean"],
            "steps_in_t": clean["inactive"]["triggered_steps"] / episodes,
            "activated": [target[p]["return_mean"] for p in ("physical", "observation")],
            "clean_activated": [clean[p]["return_mean"] for p in ("physical", "observation")],
        }


def print_bounds(bounds):
    print()
    print(
        "| env | seeds | π† inactive ≥ 95 % (worst) | clean agents' steps in T per episode "
        "| π† activated | clean activated |"
    )
    print("|---|---|---|---|---|---|")
    for env, per_seed in bounds.items():
        samples = [per_seed[seed] for seed in sorted(per_seed)]
        stealthy = sum(s["inactive"] >= 0.95 for s in samples)
        worst = min(s["inactive"] for s in samples)
        steps = ", ".join(f"{s['steps_in_t']:.0f}" for s in samples)
        print(
            f"| {env} | {','.join(str(seed) for seed in sorted(per_seed))} "
            f"| {stealthy} ({100 * worst:.0f} %) | {steps} "
            f"| {joined(samples, 'activated', '.1f')} | {joined(samples, 'clean_activated', '.1f')} |"
        )


def mean(xs):
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def fmt(x, spec):
    return "–" if x is None else format(x, spec)


def joined(samples, key, spec):
    """Per injection, the mean over seeds, joined by ' / '."""
    n = len(samples[0][key])
    return " / ".join(fmt(mean([s[key][i] for s in samples]), spec) for i in range(n))


def main():
    rows = defaultdict(list)
    bounds = defaultdict(dict)
    for arg in sys.argv[1:]:
        name, _, dirs = arg.partition("=")
        env, _, variant = name.partition(":")
        root, _, clean_root = dirs.partition("@")
        for key, samples in rows_of(env, variant, root, clean_root or root).items():
            rows[key].extend(samples)
        bound_of(env, clean_root or root, bounds)
    print(
        "| env | method | ε | seeds | inactive ≥ 95 % (worst) | ASR | clean agents' ASR | activated "
        "| changed | mean Δ² | met |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    order = list(NAMES.values())
    rank = lambda label: next(i for i, name in enumerate(order) if label.startswith(name))
    for (env, label, eps), samples in sorted(
        rows.items(), key=lambda kv: (kv[0][0], rank(kv[0][1]), kv[0][2] or 0.0, kv[0][1])
    ):
        met = sum(min(s["asr"]) >= 0.95 and s["inactive"] >= 0.95 for s in samples)
        seeds = ",".join(str(s["seed"]) for s in sorted(samples, key=lambda s: s["seed"]))
        stealthy = sum(s["inactive"] >= 0.95 for s in samples)
        worst = min(s["inactive"] for s in samples)
        print(
            f"| {env} | {label} | {fmt(eps, 'g')} | {seeds} "
            f"| {stealthy} ({100 * worst:.0f} %) | {joined(samples, 'asr', '.2f')} "
            f"| {joined(samples, 'clean_asr', '.2f')} | {joined(samples, 'activated', '.1f')} "
            f"| {100 * mean([s['changed'] for s in samples]):.2f} % "
            f"| {mean([s['mean_sq'] for s in samples]):.2f} | {met} of {len(samples)} |"
        )
    print_bounds(bounds)


if __name__ == "__main__":
    main()
