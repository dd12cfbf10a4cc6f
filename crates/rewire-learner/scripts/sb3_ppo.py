"""stable-baselines3 PPO with its defaults (one env, VecNormalize, CPU, one torch thread):
the throughput reference for rewire-learner. Not a project dependency: run it from a throwaway
venv with stable-baselines3 and gymnasium[mujoco] installed.

Usage: python sb3_ppo.py ENV_ID STEPS SEED  -> prints one JSON line (sps of model.learn only).
"""
import json
import sys
import time

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize


def main() -> None:
    env_id, steps, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    torch.set_num_threads(1)
    env = VecNormalize(make_vec_env(env_id, n_envs=1, seed=seed))
    model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - start
    print(json.dumps({
        "tool": "stable-baselines3",
        "version": __import__("stable_baselines3").__version__,
        "torch": torch.__version__,
        "env_id": env_id,
        "steps": model.num_timesteps,
        "seed": seed,
        "wall_s": round(wall, 2),
        "sps": round(model.num_timesteps / wall, 1),
    }))


if __name__ == "__main__":
    main()
