"""A minimal synchronous client of `rewire.v1.Env/Session` (one request, one response).

Used by the tests, by `rewire_envserver.bench --remote` and by the gymnasium adapters in
`rewire_envserver.remote`. Errors surface as `grpc.RpcError` (`.code()`, `.details()`); the
adapters turn them into `RemoteEnvError`.
"""

from __future__ import annotations

import queue
from collections.abc import Mapping, Sequence
from typing import Any

import grpc
import numpy as np

from .proto import env_pb2 as pb
from .proto import env_pb2_grpc
from .server import MAX_MESSAGE_BYTES

CHANNEL_OPTIONS = [
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.keepalive_time_ms", 20_000),
    ("grpc.keepalive_timeout_ms", 10_000),
    ("grpc.keepalive_permit_without_calls", 1),
    ("grpc.http2.max_pings_without_data", 0),
]

_END = object()


def kwarg(value: Any) -> Any:
    """A Python value as a typed `KwargValue` (bool → flag, int → integer, float → number,
    str → text)."""
    if isinstance(value, bool):
        return pb.KwargValue(flag=value)
    if isinstance(value, int):
        return pb.KwargValue(integer=value)
    if isinstance(value, float):
        return pb.KwargValue(number=value)
    if isinstance(value, str):
        return pb.KwargValue(text=value)
    raise TypeError(f"unsupported kwarg type {type(value).__name__}")


def open_channel(address: str) -> grpc.Channel:
    return grpc.insecure_channel(address, options=CHANNEL_OPTIONS)


class Session:
    """One Session stream. `call(request)` sends one EnvRequest and returns its EnvResponse."""

    def __init__(self, channel: grpc.Channel, timeout: float | None = None) -> None:
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        stub = env_pb2_grpc.EnvStub(channel)
        self._call = stub.Session(iter(self._requests.get, _END), timeout=timeout)
        self._responses = iter(self._call)

    def call(self, request) -> Any:
        self._requests.put(request)
        return next(self._responses)

    def make(self, env_id: str, num_envs: int = 1, **kwargs: Any):
        req = pb.EnvRequest(
            make=pb.Make(
                env_id=env_id,
                num_envs=num_envs,
                kwargs={k: kwarg(v) for k, v in kwargs.items()},
            )
        )
        return self.call(req).spec

    def reset(self, seed: int | None = None) -> np.ndarray:
        reset = pb.Reset() if seed is None else pb.Reset(seed=seed)
        result = self.call(pb.EnvRequest(reset=reset)).reset
        return tensor_to_array(result.obs)

    def step(self, actions: Any, discrete: bool):
        """Steps with `num_envs` discrete actions or a `[num_envs, *action_shape]` float array."""
        if discrete:
            return self.step_discrete(np.asarray(actions, dtype=np.int64).ravel().tolist())
        return self.step_continuous(actions)

    def step_discrete(self, actions: Sequence[int]):
        req = pb.EnvRequest(step=pb.Step(discrete=pb.DiscreteActions(values=list(actions))))
        return self.call(req).step

    def step_continuous(self, actions: np.ndarray):
        actions = np.asarray(actions, dtype=np.float32)
        req = pb.EnvRequest(
            step=pb.Step(
                continuous=pb.Tensor(shape=list(actions.shape), data=actions.ravel().tolist())
            )
        )
        return self.call(req).step

    def set_state(
        self,
        env_index: int,
        qpos: Mapping[int, float] | None = None,
        qvel: Mapping[int, float] | None = None,
        state: Mapping[int, float] | None = None,
    ):
        def entries(m):
            return [pb.StateEntry(index=i, value=v) for i, v in (m or {}).items()]

        req = pb.EnvRequest(
            set_state=pb.SetState(
                env_index=env_index, qpos=entries(qpos), qvel=entries(qvel), state=entries(state)
            )
        )
        return self.call(req).set_state

    def close(self) -> None:
        """Half-closes the stream (the server then frees the envs)."""
        self._requests.put(_END)

    def cancel(self) -> None:
        """Cancels the stream as a vanished client would."""
        self._call.cancel()
        # gRPC's thread that consumes the request iterator waits on the queue until it ends:
        # without this, every cancelled session would leave that thread behind.
        self._requests.put(_END)

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
        self._call.cancel()


def tensor_to_array(t) -> np.ndarray:
    return np.array(t.data, dtype=np.float32).reshape(tuple(t.shape))


def step_arrays(result) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """A `StepResult` as numpy: (obs [num_envs, *obs_shape] float32, reward float64,
    terminated bool, truncated bool, {env_index: final_obs (obs_shape, float32)})."""
    obs = tensor_to_array(result.obs)
    final = {
        f.env_index: np.array(f.obs, dtype=np.float32).reshape(obs.shape[1:])
        for f in result.final_obs
    }
    return (
        obs,
        np.array(result.reward, dtype=np.float64),
        np.array(result.terminated, dtype=np.bool_),
        np.array(result.truncated, dtype=np.bool_),
        final,
    )
