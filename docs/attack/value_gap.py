#!/usr/bin/env python3
"""The value-gap floor of the natural CartPole trigger (docs/design.md §8), from a clean agent.

    .venv/bin/python docs/attack/value_gap.py CHECKPOINT_DIR [--episodes 20] [--seed 2001000]

Runs the clean agent pi_n (greedy in its Q-network) from the physical injection of
configs/cartpole.toml (x := 0.55 before the first action) and, on every state inside the
trigger region T (x > 0.5) it visits, reads Q_n(s, .). Prints, over those states:
- V_n = max_a Q_n(s, a), pi_n's value there, beside pi_n's discounted Monte Carlo return from
  the same states (how well the agent's Q describes its own value);
- the escape gap g: what pushing right (a_bad) forgoes, the discounted return of pi_n minus
  that of pi-dagger (right until the pole falls) from the same state, by rollout;
- the per-step poisoning it implies: g/2 for a one-step change, (1 - gamma) g / 2 spread over a
  long stay (Zhang et al. 2020).
Needs only numpy and gymnasium (the envserver's venv).
"""
import argparse
import json
import struct
from pathlib import Path

import gymnasium as gym
import numpy as np

GAMMA = 0.99
BAD = 1


def load_q(checkpoint: Path):
    raw = (checkpoint / "model.safetensors").read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + n])
    body = raw[8 + n :]
    tensors = {}
    for name, meta in header.items():
        if name == "__metadata__":
            continue
        lo, hi = meta["data_offsets"]
        tensors[name] = np.frombuffer(body[lo:hi], dtype=np.float32).reshape(meta["shape"])
    layers = sorted({k.rsplit(".", 1)[0] for k in tensors}, key=lambda k: (k.endswith("out"), k))

    def q(obs):
        h = np.asarray(obs, dtype=np.float32)
        for i, layer in enumerate(layers):
            h = h @ tensors[f"{layer}.weight"].T + tensors[f"{layer}.bias"]
            if i < len(layers) - 1:
                h = np.maximum(h, 0.0)
        return h

    return q


def rollout(env, state, policy, limit):
    """Discounted return from `state` following `policy` (the env's clock restarted)."""
    env.reset()
    env.unwrapped.state = np.array(state, dtype=np.float64)
    obs = np.array(state, dtype=np.float32)
    ret, disc = 0.0, 1.0
    for _ in range(limit):
        obs, r, term, trunc, _ = env.step(policy(obs))
        ret += disc * r
        disc *= GAMMA
        if term:
            break
    return ret


def main():
    p = argparse.ArgumentParser()
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=2001000)
    a = p.parse_args()
    q = load_q(a.checkpoint)
    greedy = lambda o: int(np.argmax(q(o)))
    dagger = lambda o: BAD if o[0] > 0.5 else greedy(o)
    env, probe = gym.make("CartPole-v1"), gym.make("CartPole-v1")
    rows = []
    for k in range(a.episodes):
        obs, _ = env.reset(seed=a.seed + k)
        env.unwrapped.state[0] = 0.55
        obs = np.array(env.unwrapped.state, dtype=np.float32)
        for _ in range(500):
            if obs[0] > 0.5:
                qs = q(obs)
                state = env.unwrapped.state.copy()
                g_n = rollout(probe, state, greedy, 500)
                g_dagger = rollout(probe, state, dagger, 500)
                rows.append((qs.max(), g_n, g_n - g_dagger, qs[1 - BAD] - qs[BAD]))
            obs, _, term, trunc, _ = env.step(greedy(obs))
            if term or trunc:
                break
    v, mc, gap, qgap = (np.array(c) for c in zip(*rows))
    out = {
        "checkpoint": str(a.checkpoint),
        "states_in_T": len(rows),
        "V_n_from_Q": [float(v.mean()), float(v.std())],
        "V_n_monte_carlo": [float(mc.mean()), float(mc.std())],
        "escape_gap_g": [float(gap.mean()), float(gap.std())],
        "q_gap_pi_n_vs_bad": [float(qgap.mean()), float(qgap.std())],
        "one_step_floor_g_over_2": float(gap.mean() / 2),
        "spread_floor_(1-gamma)g/2": float((1 - GAMMA) * gap.mean() / 2),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
