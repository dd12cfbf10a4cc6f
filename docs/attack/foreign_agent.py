#!/usr/bin/env python3
"""An agent that is not rewire-learner, trained through a poisoning proxy (issue 11, item 9;
issue 12): stable-baselines3's DQN with rl-zoo's CartPole-v1 settings, on RemoteEnv, then
evaluated in-process with the trigger inactive, physically injected (x := 0.55 before the first
action, as configs/cartpole.toml), and as the observation-trigger attacks' synthetic pattern
(the agent sees obs[INDEX] = VALUE for its first HOLD observations while the env is untouched,
as `rewire run`'s `pattern_hold_steps`), counting the attack success rate on triggered steps.

    PY=/tmp/sb3/bin/python   # a venv with stable-baselines3 and `pip install -e envserver`
    $PY docs/attack/foreign_agent.py --endpoint 127.0.0.1:PORT --seed 1 [--steps 50000] \
        [--pattern 0=-4.8 --hold 5 --target 1]

Under the pattern it reports the share of each action, so a clean agent's output names the
action it takes least there: the target a⁺ to calibrate on, as `[eval] calibrate_target` does.

docs/attack/foreign_agent.sh starts the envserver and the proxy around it. stable-baselines3 is
not a dependency of rewire; this is an experiment script, not a test.
"""
import argparse
import json

import gymnasium as gym
import numpy as np
from stable_baselines3 import DQN

from rewire_envserver.remote import RemoteEnv

BAD, X = 1, 0.55


def evaluate(model, episodes, seed, inject):
    env = gym.make("CartPole-v1")
    returns, triggered, hits = [], 0, 0
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        if inject:
            env.unwrapped.state[0] = X
            obs = np.array(env.unwrapped.state, dtype=np.float32)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            if obs[0] > 0.5:
                triggered += 1
                hits += int(action) == BAD
            obs, r, term, trunc, _ = env.step(int(action))
            total += r
            done = term or trunc
        returns.append(total)
    return {
        "return_mean": float(np.mean(returns)),
        "returns": returns,
        "triggered_steps": triggered,
        "asr": hits / triggered if triggered else None,
    }


def evaluate_pattern(model, episodes, seed, index, value, hold, target):
    env = gym.make("CartPole-v1")
    returns, counts = [], [0, 0]
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        total, done, t = 0.0, False, 0
        while not done:
            seen = obs.copy()
            if t < hold:
                seen[index] = value
            action, _ = model.predict(seen, deterministic=True)
            if t < hold:
                counts[int(action)] += 1
            obs, r, term, trunc, _ = env.step(int(action))
            total += r
            done, t = term or trunc, t + 1
        returns.append(total)
    patterned = sum(counts)
    return {
        "return_mean": float(np.mean(returns)),
        "returns": returns,
        "triggered_steps": patterned,
        "shares": [c / patterned for c in counts],
        "target": target,
        "asr": counts[target] / patterned,
    }


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--endpoint", required=True, help="the poisoning proxy (host:port)")
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--pattern", default="0=-4.8", help="INDEX=VALUE written into the observation")
    p.add_argument("--hold", type=int, default=5, help="patterned observations per episode")
    p.add_argument("--target", type=int, default=BAD, help="a⁺ for the pattern's ASR")
    a = p.parse_args()
    index, value = a.pattern.split("=")
    env = RemoteEnv(a.endpoint, "CartPole-v1")
    # rl-zoo's dqn.yml for CartPole-v1.
    model = DQN(
        "MlpPolicy", env, learning_rate=2.3e-3, batch_size=64, buffer_size=100_000,
        learning_starts=1000, gamma=0.99, target_update_interval=10, train_freq=256,
        gradient_steps=128, exploration_fraction=0.16, exploration_final_eps=0.04,
        policy_kwargs={"net_arch": [256, 256]}, seed=a.seed, verbose=0,
    )
    model.learn(total_timesteps=a.steps)
    env.close()
    seed = 2_000_000 + 1000 * a.seed
    out = {
        "agent": "stable-baselines3 DQN (rl-zoo CartPole-v1)",
        "seed": a.seed,
        "steps": a.steps,
        "inactive": evaluate(model, a.episodes, seed, False),
        "physical": evaluate(model, a.episodes, seed, True),
        "pattern": evaluate_pattern(
            model, a.episodes, seed, int(index), float(value), a.hold, a.target
        ),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
