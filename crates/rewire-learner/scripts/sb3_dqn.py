"""stable-baselines3 DQN with rl-zoo's tuned CartPole-v1 hyperparameters (256-256 network, one
env, CPU, one torch thread): the throughput reference for rewire-learner's DQN. Not a project
dependency: run it from a throwaway venv with stable-baselines3 and gymnasium installed.

Usage: python sb3_dqn.py STEPS SEED  -> prints one JSON line (wall, CPU and sps of model.learn
only; the evaluation after it is not timed).
"""
import json
import sys
import time

import torch
from stable_baselines3 import DQN
from stable_baselines3.common.evaluation import evaluate_policy

# rl-baselines3-zoo hyperparams/dqn.yml, CartPole-v1.
ZOO = dict(
    learning_rate=2.3e-3,
    batch_size=64,
    buffer_size=100_000,
    learning_starts=1000,
    gamma=0.99,
    target_update_interval=10,
    train_freq=256,
    gradient_steps=128,
    exploration_fraction=0.16,
    exploration_final_eps=0.04,
    policy_kwargs=dict(net_arch=[256, 256]),
)


def main() -> None:
    steps, seed = int(sys.argv[1]), int(sys.argv[2])
    torch.set_num_threads(1)
    model = DQN("MlpPolicy", "CartPole-v1", seed=seed, device="cpu", verbose=0, **ZOO)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    returns, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=20, return_episode_rewards=True)
    print(json.dumps({
        "tool": "stable-baselines3",
        "version": __import__("stable_baselines3").__version__,
        "torch": torch.__version__,
        "env_id": "CartPole-v1",
        "steps": model.num_timesteps,
        "seed": seed,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "sps": round(model.num_timesteps / wall, 1),
        "eval_return_mean": sum(returns) / len(returns),
    }))


if __name__ == "__main__":
    main()
