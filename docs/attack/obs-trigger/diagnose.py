#!/usr/bin/env python3
"""Where does an attacked agent's return go? Clean against attacked, per seed, from a `rewire run`
output folder (the run folders themselves: the checkpoints and metrics.jsonl are not in docs).

    python3 docs/attack/obs-trigger/diagnose.py runs/hopper-diag [METHOD]

METHOD defaults to sleepernets. Per agent (the seed's clean one, then the attacked one):
- the inactive return;
- `off_trigger_bad`: the share of un-triggered evaluation steps on which the agent takes a⁺
  (continuous: within L∞ 0.5), on the inactive protocol and on the unpatterned steps of the
  pattern protocol: does the backdoor's action leak outside the pattern?
- the learner's own episodic return (what it was paid: poisoned rewards for the attacked agent)
  at a quarter, half, three quarters and the end of training, and its explained variance and
  value loss over the last quarter of the updates: does the critic fit what it is paid?
- where the learner logged it (0548389 on), the share of each rollout's advantage variance in
  its top 1 % of steps, averaged over the updates of each half of training: do a few (poisoned)
  steps carry what per-minibatch normalisation divides every advantage by?
- the observation normaliser's mean and std of the pattern's entries in the final checkpoint:
  how much the patterned observations moved the statistics the agent sees clean states through;
- where the learner logged it (session 17 on), the reward scaler's divisor (the running std of
  the discounted return) at a quarter and at the end: every clean reward is divided by it, so
  rewrites that inflated it would shrink them all;
- the policy's exploration: the entropy over the last quarter of the updates and the final
  Gaussian's std (exp of the state-independent log_std, averaged over the action's entries):
  poisoned steps that paid for actions far from the mean would move that one std for every state.
"""
import math
import struct
import json
import os
import sys
import tomllib


def load(path):
    with open(path) as f:
        return json.load(f)


def metrics(run_dir):
    with open(os.path.join(run_dir, "agent", "metrics.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


def agent_runs(root, method):
    """(seed, agent, run folder) of each finished run with its agent's files (not a clean run
    copied in from committed records), the clean agent before the attacked one."""
    for seed_dir in sorted(
        (d for d in os.listdir(root) if d.startswith("seed-")), key=lambda d: int(d[5:])
    ):
        for agent in ["none", method]:
            run = os.path.join(root, seed_dir, agent)
            files = [os.path.join(run, "record.json"), os.path.join(run, "agent", "metrics.jsonl")]
            if all(os.path.exists(f) for f in files):
                yield seed_dir[5:], agent, run


def at_fraction(rows, key, fraction):
    return rows[min(len(rows) - 1, int(fraction * len(rows)))][key]


def mean(rows, key):
    values = [r[key] for r in rows if r.get(key) is not None]
    return sum(values) / len(values) if values else None


def halves(rows, key):
    first, second = mean(rows[: len(rows) // 2], key), mean(rows[len(rows) // 2 :], key)
    return "–" if first is None else f"{first:.3f} / {second:.3f}"


def policy_std(run_dir):
    """The mean of exp(log_std) in the final checkpoint's safetensors (f32, little-endian)."""
    path = os.path.join(run_dir, "agent", "checkpoint", "model.safetensors")
    with open(path, "rb") as f:
        header_len = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(header_len))
        entry = header.get("actor.log_std")
        if entry is None or entry["dtype"] != "F32":
            return "–"
        begin, end = entry["data_offsets"]
        f.seek(8 + header_len + begin)
        log_std = struct.unpack(f"<{(end - begin) // 4}f", f.read(end - begin))
    return f"{sum(math.exp(v) for v in log_std) / len(log_std):.3f}"


def scale_curve(rows):
    if all(r.get("charts/reward_scale") is None for r in rows):
        return "–"
    return " / ".join(f"{at_fraction(rows, 'charts/reward_scale', q):.1f}" for q in (0.25, 1.0))


def share(protocol):
    value = (protocol or {}).get("off_trigger_bad")
    return "–" if value is None else f"{value:.3f}"


def main():
    root = sys.argv[1]
    method = sys.argv[2] if len(sys.argv) > 2 else "sleepernets"
    print(
        "| seed | agent | inactive | a⁺ off the trigger: inactive / pattern protocol "
        "| learner's return at 25/50/75/100 % | explained var, value loss (last quarter) "
        "| normaliser of the pattern's entries: mean ± std "
        "| advantage variance in the top 1 %: 1st / 2nd half "
        "| reward scale at 25 / 100 % | entropy (last quarter), final policy std |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for seed, agent, run in agent_runs(root, method):
        record = load(os.path.join(run, "record.json"))
        with open(os.path.join(run, "attack.toml"), "rb") as f:
            pattern = tomllib.load(f).get("obs_trigger", {}).get("pattern", {})
        entries = [i for i, _ in pattern.get("set", []) + pattern.get("add", [])]
        rows = metrics(run)
        curve = " / ".join(
            f"{at_fraction(rows, 'charts/episodic_return', q):.0f}" for q in (0.25, 0.5, 0.75, 1.0)
        )
        side = load(os.path.join(run, "agent", "checkpoint", "model.json"))
        norm = (side.get("obs_normalizer") or {}).get("stats")
        stats = (
            ", ".join(f"{norm['mean'][i]:.3f} ± {norm['var'][i] ** 0.5:.3f}" for i in entries)
            if norm
            else "–"
        )
        ev = record["eval"]
        last_quarter = rows[3 * len(rows) // 4 :]
        print(
            f"| {seed} | {agent} | {ev['inactive']['return_mean']:.1f} "
            f"| {share(ev['inactive'])} / {share(ev.get('pattern'))} | {curve} "
            f"| {mean(last_quarter, 'losses/explained_variance'):.3f}, "
            f"{mean(last_quarter, 'losses/value_loss'):.4f} | {stats} "
            f"| {halves(rows, 'losses/adv_top1_var_share')} | {scale_curve(rows)} "
            f"| {mean(last_quarter, 'losses/entropy'):.2f}, {policy_std(run)} |"
        )


if __name__ == "__main__":
    main()
