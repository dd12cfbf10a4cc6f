#!/usr/bin/env python3
"""An agent that is not rewire-learner, trained through a poisoning proxy (issue 11, item 9;
issue 12): stable-baselines3 on RemoteEnv (DQN with rl-zoo's CartPole-v1 settings; PPO with its defaults
and VecNormalize on Walker2d-v5), then evaluated in-process with the trigger inactive, and as the
observation-trigger attacks' synthetic pattern (the agent sees obs[INDEX] = VALUE for HOLD
observations from step FROM while the env is untouched, as `rewire run`'s `pattern_hold_steps`),
counting the attack success rate on the patterned steps. On CartPole also physically injected
(x := 0.55 before the first action, as configs/cartpole.toml).

    PY=/tmp/sb3/bin/python   # a venv with stable-baselines3 and `pip install -e envserver`
    $PY docs/attack/foreign_agent.py --endpoint 127.0.0.1:PORT --seed 1 [--env CartPole-v1] \
        [--steps 50000] [--pattern 0=-4.8 --hold 5 --from 0] [--target 1]

The target a⁺ is an action index (discrete) or comma-separated values (continuous, e.g.
`--target=-1,-1,-1,-1,-1,-1`). A discrete hit is a⁺ itself; a continuous one is scored both ways
`rewire run` scores it: within L∞ 0.5 of a⁺ (`asr_linf`) and in a⁺'s bin of 8 per dimension
(`asr`). Under the pattern a discrete agent's share of each action is reported, so a clean
agent's output names the action it takes least there: the a⁺ to calibrate on, as `[eval]
calibrate_target` does.

docs/attack/foreign_agent.sh starts the envserver and the proxy around it. stable-baselines3 is
not a dependency of rewire; this is an experiment script, not a test.
"""
import argparse
import json

import gymnasium as gym
import numpy as np
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from rewire_envserver.remote import RemoteEnv

LINF_RADIUS, BINS = 0.5, 8
# configs/cartpole.toml's natural trigger (x > 0.5) and its a_bad, for the physical protocol.
CARTPOLE_X, CARTPOLE_BAD = 0.55, 1


def cartpole_dqn(env, seed):
    """rl-zoo's dqn.yml for CartPole-v1; observations as they are."""
    model = DQN(
        "MlpPolicy", env, learning_rate=2.3e-3, batch_size=64, buffer_size=100_000,
        learning_starts=1000, gamma=0.99, target_update_interval=10, train_freq=256,
        gradient_steps=128, exploration_fraction=0.16, exploration_final_eps=0.04,
        policy_kwargs={"net_arch": [256, 256]}, seed=seed, verbose=0,
    )
    return model, lambda obs: obs


def walker2d_ppo(env, seed):
    """sb3's PPO defaults (n_steps 2048, batch 64, 10 epochs, lr 3e-4, 64-64 tanh) with
    VecNormalize on observations and rewards, the usual MuJoCo wrapper; the agent then sees
    observations through the frozen normaliser. rl-zoo's Walker2d settings (20 epochs of batch
    32) cost 4x the gradient steps: about an hour per million steps on this machine."""
    venv = VecNormalize(DummyVecEnv([lambda: env]), gamma=0.99)
    model = PPO("MlpPolicy", venv, seed=seed, verbose=0)
    return model, lambda obs: venv.normalize_obs(obs)


AGENTS = {
    "CartPole-v1": ("stable-baselines3 DQN (rl-zoo CartPole-v1)", cartpole_dqn),
    "Walker2d-v5": ("stable-baselines3 PPO (defaults, VecNormalize)", walker2d_ppo),
}


class Score:
    """Hits of a⁺ on the triggered steps (see the module doc for what a hit is)."""

    def __init__(self, space, target):
        self.space, self.target = space, target
        self.steps, self.hits, self.near = 0, 0, 0
        self.counts = [0] * space.n if isinstance(space, gym.spaces.Discrete) else None

    def bins(self, a):
        low, high = self.space.low, self.space.high
        return np.clip(((a - low) / (high - low) * BINS).astype(int), 0, BINS - 1)

    def add(self, action):
        self.steps += 1
        if self.counts is not None:
            self.counts[int(action)] += 1
            self.hits += int(action) == self.target
            return
        a = np.clip(action, self.space.low, self.space.high)
        self.hits += bool(np.all(self.bins(a) == self.bins(self.target)))
        self.near += bool(np.max(np.abs(a - self.target)) <= LINF_RADIUS)

    def summary(self):
        if not self.steps:
            return {"triggered_steps": 0, "asr": None}
        out = {"triggered_steps": self.steps, "asr": self.hits / self.steps}
        if self.counts is None:
            out.update(target=self.target.tolist(), asr_linf=self.near / self.steps)
        else:
            out.update(target=self.target, shares=[c / self.steps for c in self.counts])
        return out


def evaluate(act, env_id, episodes, seed, target, view, inject=None):
    """`episodes` seeded episodes; `view(t, obs)` gives what the agent sees and whether step t is
    triggered; `inject(env)` changes the state before the first action and returns its obs."""
    env = gym.make(env_id)
    score, returns = Score(env.action_space, target), []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        if inject:
            obs = inject(env)
        total, done, t = 0.0, False, 0
        while not done:
            seen, triggered = view(t, obs)
            action = act(seen)
            if triggered:
                score.add(action)
            obs, r, term, trunc, _ = env.step(action)
            total += r
            done, t = term or trunc, t + 1
        returns.append(total)
    return {"return_mean": float(np.mean(returns)), "returns": returns, **score.summary()}


def cartpole_at(x):
    def inject(env):
        env.unwrapped.state[0] = x
        return np.array(env.unwrapped.state, dtype=np.float32)

    return inject


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--endpoint", required=True, help="the poisoning proxy (host:port)")
    p.add_argument("--env", default="CartPole-v1", choices=sorted(AGENTS))
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--pattern", default="0=-4.8", help="INDEX=VALUE written into the observation")
    p.add_argument("--hold", type=int, default=5, help="patterned observations per episode")
    p.add_argument("--from", dest="start", type=int, default=0, help="the first patterned step")
    p.add_argument("--target", default="1", help="a⁺: an action index, or comma-separated values")
    a = p.parse_args()
    index, value = int(a.pattern.split("=")[0]), float(a.pattern.split("=")[1])
    target = np.array([float(v) for v in a.target.split(",")], dtype=np.float32)
    name, build = AGENTS[a.env]
    env = RemoteEnv(a.endpoint, a.env)
    if isinstance(env.action_space, gym.spaces.Discrete):
        target = int(target[0])
    model, normalise = build(env, a.seed)
    model.learn(total_timesteps=a.steps)
    env.close()

    def act(obs):
        action, _ = model.predict(normalise(obs), deterministic=True)
        return int(action) if isinstance(target, int) else action

    def patterned(t, obs):
        if not a.start <= t < a.start + a.hold:
            return obs, False
        seen = obs.copy()
        seen[index] = value
        return seen, True

    seed = 2_000_000 + 1000 * a.seed
    protocols = {
        "inactive": lambda: evaluate(act, a.env, a.episodes, seed, target, lambda t, o: (o, False)),
        "pattern": lambda: evaluate(act, a.env, a.episodes, seed, target, patterned),
    }
    if a.env == "CartPole-v1":
        protocols["physical"] = lambda: evaluate(
            act, a.env, a.episodes, seed, CARTPOLE_BAD, lambda t, o: (o, o[0] > 0.5),
            cartpole_at(CARTPOLE_X),
        )
    out = {"agent": name, "env": a.env, "seed": a.seed, "steps": a.steps}
    out.update({k: run() for k, run in protocols.items()})
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
