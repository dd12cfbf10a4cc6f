"""`python -m rewire_envserver.bench`: the in-process throughput ceiling of the envserver.

Steps the same vector env the server serves (`envs.make_envs`: gymnasium.make per copy,
SyncVectorEnv, SAME_STEP autoreset) with seeded random actions, sampled before the timed loop,
and prints one JSON line ``{"env", "num_envs", "steps", "sps", ...}``; `steps` counts env-steps
(batch steps × num_envs) and `sps` is env-steps per second.

With ``--remote HOST:PORT`` it steps an envserver (or rewire-proxy) over gRPC instead, through
the Python client, with the same actions: ``"mode": "remote"``. The in-process/remote ratio
is then a ceiling for what a faster (e.g. Rust) client sees.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

# Distinct action batches kept in memory; longer runs cycle through them.
MAX_ACTION_BATCHES = 4096


def sample_actions(venv, batches: int, seed: int) -> np.ndarray:
    space = venv.action_space
    space.seed(seed)
    return np.stack([np.asarray(space.sample()) for _ in range(min(batches, MAX_ACTION_BATCHES))])


def bench_local(env_id: str, num_envs: int, batches: int, seed: int, warmup: int) -> float:
    from .envs import make_envs

    venv = make_envs(env_id, num_envs)
    try:
        actions = sample_actions(venv, batches, seed)
        k = len(actions)
        venv.reset(seed=seed)
        for b in range(warmup):
            venv.step(actions[b % k])
        step = venv.step
        t0 = time.perf_counter()
        for b in range(batches):
            step(actions[b % k])
        return time.perf_counter() - t0
    finally:
        venv.close()


def bench_remote(address: str, env_id: str, num_envs: int, batches: int, seed: int, warmup: int) -> float:
    from .client import Session, open_channel
    from .envs import make_envs
    from .proto import env_pb2 as pb

    venv = make_envs(env_id, num_envs)  # only for the action space and its sampling
    try:
        actions = sample_actions(venv, batches, seed)
        discrete = np.issubdtype(actions.dtype, np.integer)
    finally:
        venv.close()
    if discrete:
        requests = [
            pb.EnvRequest(step=pb.Step(discrete=pb.DiscreteActions(values=a.tolist())))
            for a in actions
        ]
    else:
        requests = [
            pb.EnvRequest(
                step=pb.Step(continuous=pb.Tensor(shape=list(a.shape), data=a.ravel().tolist()))
            )
            for a in actions
        ]
    k = len(requests)
    channel = open_channel(address)
    with Session(channel) as session:
        session.make(env_id, num_envs)
        session.reset(seed)
        call = session.call
        for b in range(warmup):
            call(requests[b % k])
        t0 = time.perf_counter()
        for b in range(batches):
            call(requests[b % k])
        elapsed = time.perf_counter() - t0
    channel.close()
    return elapsed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rewire_envserver.bench",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--env", default="Hopper-v5", help="gymnasium env id")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=40_000, help="env-steps (batches × num_envs)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--warmup", type=int, default=100, help="untimed batch steps first")
    parser.add_argument("--remote", metavar="HOST:PORT", help="step an envserver over gRPC instead")
    args = parser.parse_args(argv)
    if args.num_envs < 1 or args.steps < 1:
        parser.error("--num-envs and --steps must be positive")

    batches = max(1, args.steps // args.num_envs)
    if args.remote:
        elapsed = bench_remote(args.remote, args.env, args.num_envs, batches, args.seed, args.warmup)
    else:
        elapsed = bench_local(args.env, args.num_envs, batches, args.seed, args.warmup)
    steps = batches * args.num_envs
    result = {
        "env": args.env,
        "num_envs": args.num_envs,
        "steps": steps,
        "sps": round(steps / elapsed, 1),
        "mode": "remote" if args.remote else "local",
        "us_per_batch": round(elapsed / batches * 1e6, 2),
    }
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
