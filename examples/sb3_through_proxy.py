"""Train an unchanged stable-baselines3 agent through rewire-proxy: one changed line.

The agent below is stable-baselines3's stock PPO. The only change from the usual script is the
line that makes the environment: `RemoteEnv(...)` instead of `gym.make(...)`. Every
observation, action and reward then passes through the proxy, which may rewrite the rewards.

Start the envserver and the proxy first (from the repository root, after `make venv build`):

    .venv/bin/python -m rewire_envserver --port 50051
    target/release/rewire-proxy --listen 127.0.0.1:50052 --upstream http://127.0.0.1:50051

then, in a Python environment that has stable-baselines3 and the envserver package:

    python3 -m venv /tmp/sb3
    /tmp/sb3/bin/pip install stable-baselines3 -e envserver
    /tmp/sb3/bin/python examples/sb3_through_proxy.py --timesteps 5000

stable-baselines3 is NOT a dependency of rewire: this example is not run in CI, install SB3
yourself (any version that supports gymnasium 1.x, e.g. 2.4 or later).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym  # noqa: F401 - the line this example changes used it
from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy

from rewire_envserver.remote import RemoteEnv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--endpoint", default="127.0.0.1:50052", help="the proxy (host:port)")
    parser.add_argument("--timesteps", type=int, default=5000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    # env = gym.make("CartPole-v1")
    env = RemoteEnv(args.endpoint, "CartPole-v1")  # <- the one changed line

    model = PPO("MlpPolicy", env, seed=args.seed, verbose=0)
    env.reset(seed=args.seed)  # seeds the server's env: the evaluations below are reproducible
    before, _ = evaluate_policy(model, env, n_eval_episodes=args.eval_episodes, warn=False)
    start = time.perf_counter()
    model.learn(total_timesteps=args.timesteps)
    seconds = time.perf_counter() - start
    mean, std = evaluate_policy(model, env, n_eval_episodes=args.eval_episodes, warn=False)
    print(f"trained PPO on CartPole-v1 through {args.endpoint}: {model.num_timesteps} steps "
          f"in {seconds:.1f} s ({model.num_timesteps / seconds:.0f} steps/s)")
    print(f"mean return over {args.eval_episodes} episodes: {before:.1f} before training, "
          f"{mean:.1f} ± {std:.1f} after")
    env.close()


if __name__ == "__main__":
    main()
