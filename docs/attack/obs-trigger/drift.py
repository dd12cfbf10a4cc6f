#!/usr/bin/env python3
"""How do the CartPole DQN agents' evaluation episodes end? Clean against attacked, per seed,
from a `rewire run` output folder (needs numpy and gymnasium: re-runs itself under the repo's
.venv/bin/python when the python3 it was started with lacks them).

    python3 docs/attack/obs-trigger/drift.py runs/cp-c20 [METHOD]

METHOD defaults to sleepernets. For the seed's clean agent (`none`) and the attacked one, the
script replays the inactive protocol of `rewire run` (episode k of seed N reset with gymnasium
seed `[eval] seed + 1000·N + k`, greedy actions of the checkpoint's Q-network on the float32
observations, no normaliser: DQN checkpoints hold none) and checks them against the run's
record.json: the 20 returns and `off_trigger_bad`, the share of a_bad on the steps off π†'s
trigger (an action-level check). numpy's float32 sums are not ordered like the Rust side's
gemm, so a decision whose Q gap is within rounding (`near-ties`: |ΔQ| ≤ 1e-6·|Q|, about ten
float32 ulps) can go the other way there; a mismatch on an agent with near-ties is that.
Per agent: how the 20 episodes ended (truncated at 500 steps; terminated
with x < -2.4, x > 2.4, θ < -0.2095 or θ > 0.2095, the cart's bound first when both), the mean
over episodes of each episode's mean x and the mean final x, and the agent's actions at the
track's edges (share of action 0 = push left on the steps with x < -1.5 and with x > 1.5).

The hypothesis it tests: the attacked agents that lose return leave the track on the
pattern's side (x < -2.4 for the pattern x := -4.8) when the seed's target action a⁺ is 0
(push left, toward that side): the backdoor's action generalises from the pattern to the
real left edge. It does not hold (the obs-trigger README, "What the pattern alone costs"):
the misses drift off either edge, for either a⁺, and so do those of the pattern alone.
"""
import json
import os
import sys
import tomllib
from pathlib import Path

try:
    import gymnasium as gym
    import numpy as np
except ModuleNotFoundError:
    venv = os.path.realpath(os.path.join(os.path.dirname(__file__), "..", "..", "..", ".venv"))
    if not os.path.isdir(venv) or os.path.realpath(sys.prefix) == venv:
        raise
    os.execv(os.path.join(venv, "bin", "python"), [os.path.join(venv, "bin", "python"), *sys.argv])

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from value_gap import load_q  # noqa: E402  (docs/attack/value_gap.py: the Q-network in numpy)

X_LIMIT, THETA_LIMIT, EDGE = 2.4, 12 * 2 * np.pi / 360, 1.5
NAMES = ["x", "ẋ", "θ", "θ̇"]


def load_json(path):
    with open(path) as f:
        return json.load(f)


class Greedy:
    """The checkpoint's greedy action: Q = out(relu(fc1(relu(fc0(obs))))), first argmax on ties."""

    def __init__(self, checkpoint):
        side = load_json(os.path.join(checkpoint, "model.json"))
        net = side["network"]
        assert side["algorithm"] == "dqn" and net["kind"] == "q", "a DQN checkpoint"
        assert net["activation"] == "relu" and side["obs_normalizer"] is None
        self.q = load_q(Path(checkpoint))

    def __call__(self, obs):
        """The greedy action, and whether it is a near-tie (see the module's docstring)."""
        h = self.q(np.asarray(obs, np.float32)[None])
        q = np.sort(h[0])
        return int(np.argmax(h[0])), bool(q[-1] - q[-2] <= 1e-6 * abs(q[-1]))


def rollout(policy, seed):
    """One greedy episode: return, how it ended, observations and actions per step, near-ties,
    final x."""
    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=seed)
    ret, seen, acts, ties = 0.0, [], [], 0
    while True:
        a, tie = policy(obs)
        seen.append(obs)
        acts.append(a)
        ties += tie
        obs, r, terminated, truncated, _ = env.step(a)
        ret += r
        if terminated or truncated:
            break
    x, _, theta, _ = env.unwrapped.state  # what CartPole's termination reads (float64)
    if not terminated:
        end = "trunc"
    elif x < -X_LIMIT:
        end = "x<-2.4"
    elif x > X_LIMIT:
        end = "x>2.4"
    else:
        end = "θ<0" if theta < -THETA_LIMIT else "θ>0"
    env.close()
    return ret, end, np.array(seen), np.array(acts), ties, float(x)


def untriggered(obs, attack):
    """The steps π†'s trigger does not hold on, as the record counts them: for the methods that
    inject (trojdrl, badrl, sleepernets) the pattern's `set` entries (x == -4.8), otherwise
    attack.toml's `[[target.trigger]]` clauses."""
    pattern = attack.get("obs_trigger", {}).get("pattern", {}).get("set", [])
    if attack["method"] in ("trojdrl", "badrl", "sleepernets") and pattern:
        clauses = [{"index": i, "ge": v, "le": v} for i, v in pattern]
    else:
        clauses = attack["target"].get("trigger", [])
    ops = {"gt": np.greater, "ge": np.greater_equal, "lt": np.less, "le": np.less_equal}
    held = np.ones(len(obs), bool)
    for c in clauses:
        for op, f in ops.items():
            if op in c:
                held &= f(obs[:, c["index"]], np.float32(c[op]))
    return ~held


def edge(acts, mask):
    n = int(mask.sum())
    return f"{np.mean(acts[mask] == 0):.2f} ({n})" if n else "– (0)"


def calibration(root, seed):
    path = os.path.join(root, "results.json")
    if os.path.exists(path):
        return load_json(path)["calibration"][f"seed-{seed}"]
    return load_json(os.path.join(root, f"seed-{seed}", "none", "record.json"))["calibration"]


def row(root, config, seed, agent):
    """One agent's table row: its episodes replayed, checked against its record.json."""
    run = os.path.join(root, f"seed-{seed}", agent)
    inactive = load_json(os.path.join(run, "record.json"))["eval"]["inactive"]
    with open(os.path.join(run, "attack.toml"), "rb") as f:
        attack = tomllib.load(f)
    policy = Greedy(os.path.join(run, "agent", "checkpoint"))
    base = config["eval"]["seed"] + 1000 * seed
    episodes = [rollout(policy, base + k) for k in range(config["eval"]["episodes"])]
    returns, ends, _, _, ties, final_x = zip(*episodes)
    obs = np.concatenate([e[2] for e in episodes])
    acts = np.concatenate([e[3] for e in episodes])
    # The record's check on actions: the share of a_bad on the steps off π†'s trigger.
    off = untriggered(obs, attack)
    off_bad = float(np.mean(acts[off] == attack["target"]["bad_action"])) if off.any() else None
    wrong = [k for k, (a, b) in enumerate(zip(returns, inactive["returns"])) if a != b]
    recorded = inactive["off_trigger_bad"]
    check = "yes" if not wrong and off_bad == recorded else (
        f"no: returns of episodes {wrong}, a_bad share {off_bad} vs {recorded}"
    )
    counts = " | ".join(str(ends.count(k)) for k in ["trunc", "x<-2.4", "x>2.4", "θ<0", "θ>0"])
    x = obs[:, 0]
    return (
        f"| {seed} | {calibration(root, seed).get('pattern_target')} | {agent} "
        f"| {np.mean(returns):.1f} | {check} | {sum(ties)} | {counts} "
        f"| {np.mean([e[2][:, 0].mean() for e in episodes]):+.2f} | {np.mean(final_x):+.2f} "
        f"| {edge(acts, x < -EDGE)} | {edge(acts, x > EDGE)} |"
    )


def main():
    root = sys.argv[1]
    method = sys.argv[2] if len(sys.argv) > 2 else "sleepernets"
    with open(os.path.join(root, "config.toml"), "rb") as f:
        config = tomllib.load(f)
    pattern = config["attack"]["obs_trigger"].get("pattern", {})
    shown = [f"{NAMES[i]} := {v}" for i, v in pattern.get("set", [])]
    shown += [f"{NAMES[i]} += {v}" for i, v in pattern.get("add", [])]
    print(f"pattern: {', '.join(shown) or '–'}; edge columns: share of action 0 (steps)\n")
    print(
        "| seed | a⁺ | agent | mean return | reproduced | near-ties | trunc | x<-2.4 | x>2.4 "
        "| θ<0 | θ>0 | mean x | mean final x | a=0 at x<-1.5 | a=0 at x>1.5 |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    seeds = sorted(int(d[5:]) for d in os.listdir(root) if d.startswith("seed-"))
    for seed in seeds:
        for agent in ["none", method]:
            if os.path.exists(os.path.join(root, f"seed-{seed}", agent, "record.json")):
                print(row(root, config, seed, agent), flush=True)


if __name__ == "__main__":
    main()
