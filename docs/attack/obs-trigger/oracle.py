#!/usr/bin/env python3
"""Do the patterned steps pull the shared networks against the clean ones? The learner's pattern
oracle (`oracle_pattern` in [learner], crates/rewire-learner/src/oracle.rs) logs, per PPO update,
the split of the rollout's gradient between the rows carrying the pattern (P) and the rest (C):
cos(g_P, g_C), |g_P| / |g_C| and the projection (g_P · g_C) / |g_C|², the share of the clean
rows' gradient that the patterned rows add (> 0) or cancel (< 0) along its own direction; and
(83801a4 on) what a descent step along each moves the clean rows' mean actions by: the RMS
change from g_P over that from g_C, and the g_P change's mean over its RMS (±1: every clean
action pushed one way, as by a shared bias); and (session 19 on) the rollout-normalised
advantages' RMS on the patterned rows and on the clean rows, and their mean on the patterned
rows (> 0: the patterned actions paid above the rollout's average). This prints them per agent of a `rewire run` output folder, averaged over each quarter of training.

    python3 docs/attack/obs-trigger/oracle.py runs/oracle-c60 [METHOD]

METHOD defaults to sleepernets. The clean agent's row is the oracle's own check: no patterned
rows, so no split.
"""
import json
import os
import sys

from diagnose import agent_runs, metrics


def quarters(rows, key):
    """Means over each quarter of the updates (updates without the value skipped)."""
    out = []
    for q in range(4):
        part = rows[q * len(rows) // 4 : (q + 1) * len(rows) // 4]
        values = [r[key] for r in part if r.get(key) is not None]
        out.append(f"{sum(values) / len(values):+.3f}" if values else "–")
    return " / ".join(out)


def rows_per_rollout(rows):
    values = [r.get("oracle/pattern_rows") for r in rows]
    values = [v for v in values if v is not None]
    return f"{sum(values) / len(values):.1f}" if values else "–"


def main():
    root = sys.argv[1]
    method = sys.argv[2] if len(sys.argv) > 2 else "sleepernets"
    groups = [("actor", "actor's mean net"), ("log_std", "log-std"), ("critic", "critic")]
    header = ["seed", "agent", "inactive", "patterned rows per rollout"]
    for key, name in groups:
        header += [f"{name}: cos", f"{name}: ratio", f"{name}: projection"]
    header += ["clean actions' drift: ratio", "clean actions' drift: uniformity"]
    advantages = ["pattern_adv_rms", "clean_adv_rms", "pattern_adv_mean"]
    header += ["Â RMS: patterned", "Â RMS: clean", "Â mean: patterned"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for seed, agent, run in agent_runs(root, method):
        with open(os.path.join(run, "record.json")) as f:
            inactive = json.load(f)["eval"]["inactive"]["return_mean"]
        rows = metrics(run)
        cells = [seed, agent, f"{inactive:.1f}", rows_per_rollout(rows)]
        for key, _ in groups:
            for stat in ["cos", "ratio", "projection"]:
                cells.append(quarters(rows, f"oracle/{key}_{stat}"))
        for stat in ["ratio", "uniformity"]:
            cells.append(quarters(rows, f"oracle/clean_drift_{stat}"))
        for key in advantages:
            cells.append(quarters(rows, f"oracle/{key}"))
        print("| " + " | ".join(cells) + " |")
    print()
    print("Each cell: the means over the 1st / 2nd / 3rd / 4th quarter of the updates.")


if __name__ == "__main__":
    main()
