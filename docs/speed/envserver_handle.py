import time, numpy as np
from rewire_envserver.session import EnvSession
from rewire_envserver.proto import env_pb2 as pb
import gymnasium as gym
for n in (1, 8, 32):
    s = EnvSession(1024)
    s.handle(pb.EnvRequest(make=pb.Make(env_id="CartPole-v1", num_envs=n)))
    s.handle(pb.EnvRequest(reset=pb.Reset(seed=0)))
    rng = np.random.default_rng(0)
    reqs = [pb.EnvRequest(step=pb.Step(discrete=pb.DiscreteActions(values=rng.integers(0,2,n).tolist()))) for _ in range(5000)]
    wire = [r.SerializeToString() for r in reqs]
    t=time.perf_counter()
    for w in wire:
        r = pb.EnvRequest.FromString(w)
        out = s.handle(r).SerializeToString()
    dt=(time.perf_counter()-t)/len(wire)
    v = gym.make_vec("CartPole-v1", num_envs=n, vectorization_mode="sync")
    v.reset(seed=0)
    acts=[rng.integers(0,2,n) for _ in range(5000)]
    t=time.perf_counter()
    for a in acts: v.step(a)
    dv=(time.perf_counter()-t)/len(acts)
    print(f"n={n}: handle+codec {dt*1e6:.1f} us/msg, bare venv.step {dv*1e6:.1f} us")
