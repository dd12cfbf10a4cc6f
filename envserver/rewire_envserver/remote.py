"""gymnasium adapters of the rewire `Env` protocol: train an unchanged agent through the proxy.

`RemoteEnv` is a `gymnasium.Env` and `RemoteVectorEnv` a `gymnasium.vector.VectorEnv`; both
talk to an Env server (rewire-proxy, or the envserver directly) over one `Session` stream.
Swapping one line is all an agent needs::

    env = gym.make("CartPole-v1")                          # before
    env = RemoteEnv("127.0.0.1:50052", "CartPole-v1")      # through the proxy

Semantics, decided here once:

- Spaces come from the server's Spec: `Box` (float32, with the server's bounds and shape) or
  `Discrete(n, start)`. Observations are float32 arrays (the protocol carries float32), so a
  MuJoCo env whose local observation space is float64 gives the same values cast to float32.
- `reset(seed=s)` sends `Reset{seed: s}`: the same seed gives the same trajectory as
  `gymnasium.make(env_id).reset(seed=s)` locally (the server seeds env i with s + i).
- The server autoresets with SAME_STEP semantics (see env.proto). `RemoteEnv` hides that: the
  terminal step returns the true s' (`final_obs`) as its observation, and the next `reset()`
  without a seed returns the first observation of the next episode that the server already
  produced — exactly what a local env's `reset()` would have returned, as the server's env
  resets itself without a seed. `reset(seed=s)` (or a `reset()` in the middle of an episode)
  sends a real Reset. Stepping after the episode ended, before `reset()`, raises
  `gymnasium.error.ResetNeeded`.
- `RemoteVectorEnv` exposes SAME_STEP autoreset as gymnasium's own `SyncVectorEnv` does
  (`metadata["autoreset_mode"] = AutoresetMode.SAME_STEP`; `infos["final_obs"]` is an object
  array with the true s' of the envs that ended, `infos["_final_obs"]` the mask).
- Actions are sent as they are: a Box action outside the box is refused by the server (never
  clipped), which ends the session with INVALID_ARGUMENT. Clip in the agent
  (`gymnasium.wrappers.ClipAction`) if its policy can leave the box.
- The protocol carries no env `info`: infos are `{}` (plus the autoreset keys for vector envs).
- Every gRPC error surfaces as `RemoteEnvError` with the status `code` and the server's
  `details`; the session is over after one (open a new env).
- `set_state(...)` is the physical trigger injection (MuJoCo qpos/qvel, classic-control state).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import grpc
import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .client import Session, open_channel, step_arrays

DEFAULT_ENDPOINT = "127.0.0.1:50052"
DEFAULT_CONNECT_TIMEOUT = 10.0

__all__ = [
    "DEFAULT_ENDPOINT",
    "RemoteEnv",
    "RemoteEnvError",
    "RemoteVectorEnv",
    "make",
    "make_vec",
    "space_from_proto",
]


class RemoteEnvError(RuntimeError):
    """The Env server ended the session with a gRPC status (or could not be reached).

    `code` is the `grpc.StatusCode`, `details` the server's message.
    """

    def __init__(self, code: grpc.StatusCode, details: str, endpoint: str = "", env_id: str = ""):
        self.code = code
        self.details = details
        self.endpoint = endpoint
        self.env_id = env_id
        where = f"{env_id or 'env'} at {endpoint}" if endpoint else (env_id or "env")
        super().__init__(f"{where}: {code.name}: {details}")


def normalize_endpoint(endpoint: str) -> str:
    """`host:port` for grpc; accepts the `http://host:port` form the Rust tools use."""
    for scheme in ("http://", "grpc://", "dns:///"):
        if endpoint.startswith(scheme):
            endpoint = endpoint[len(scheme) :]
    if endpoint.startswith("https://"):
        raise ValueError(f"endpoint {endpoint!r}: TLS is not supported, use host:port")
    return endpoint.rstrip("/")


def space_from_proto(space) -> gymnasium.Space:
    """A `rewire.v1.Space` as a gymnasium space: `Box` (float32) or `Discrete`."""
    kind = space.WhichOneof("kind")
    if kind == "box":
        shape = tuple(int(d) for d in space.box.shape)
        low = np.array(space.box.low, dtype=np.float32).reshape(shape)
        high = np.array(space.box.high, dtype=np.float32).reshape(shape)
        return spaces.Box(low=low, high=high, shape=shape, dtype=np.float32)
    if kind == "discrete":
        return spaces.Discrete(int(space.discrete.n), start=int(space.discrete.start))
    raise RemoteEnvError(grpc.StatusCode.INTERNAL, f"the Spec carries an unknown space {kind!r}")


def _entries(values: Mapping[int, float] | Iterable[float] | None) -> dict[int, float]:
    """State overrides: a mapping {index: value}, or a whole vector (entries 0..n-1)."""
    if values is None:
        return {}
    if isinstance(values, Mapping):
        return {int(i): float(v) for i, v in values.items()}
    return {i: float(v) for i, v in enumerate(np.asarray(values, dtype=np.float64).ravel())}


class _Connection:
    """One channel and one Session stream, with gRPC errors turned into RemoteEnvError."""

    def __init__(
        self,
        endpoint: str,
        env_id: str,
        num_envs: int,
        kwargs: Mapping[str, Any],
        connect_timeout: float | None,
    ) -> None:
        self.endpoint = normalize_endpoint(endpoint)
        self.env_id = env_id
        self.closed = False
        self.failed: RemoteEnvError | None = None  # the status that ended the session
        self.channel = open_channel(self.endpoint)
        self.session: Session | None = None
        try:
            if connect_timeout is not None:
                try:
                    grpc.channel_ready_future(self.channel).result(timeout=connect_timeout)
                except grpc.FutureTimeoutError:
                    raise RemoteEnvError(
                        grpc.StatusCode.UNAVAILABLE,
                        f"cannot connect within {connect_timeout:g} s (is the server running?)",
                        self.endpoint,
                        env_id,
                    ) from None
            self.session = Session(self.channel)
            self.spec = self.call(self.session.make, env_id, num_envs, **kwargs)
        except BaseException:
            self.close()
            raise
        self.num_envs = int(self.spec.num_envs)
        self.observation_space = space_from_proto(self.spec.observation_space)
        self.action_space = space_from_proto(self.spec.action_space)
        self.discrete = isinstance(self.action_space, spaces.Discrete)
        self.max_episode_steps = int(self.spec.max_episode_steps) or None

    def call(self, method, *args, **kwargs):
        if self.closed:
            raise RemoteEnvError(
                grpc.StatusCode.CANCELLED, "the env is closed", self.endpoint, self.env_id
            )
        if self.failed is not None:
            raise RemoteEnvError(
                self.failed.code,
                f"the session already ended: {self.failed.details} (make a new env)",
                self.endpoint,
                self.env_id,
            )
        try:
            return method(*args, **kwargs)
        except grpc.RpcError as exc:
            code = exc.code() if callable(getattr(exc, "code", None)) else None
            details = exc.details() if callable(getattr(exc, "details", None)) else str(exc)
            error = RemoteEnvError(
                code or grpc.StatusCode.UNKNOWN, details or "", self.endpoint, self.env_id
            )
        except StopIteration:
            error = RemoteEnvError(
                grpc.StatusCode.UNKNOWN,
                "the server ended the session without a status",
                self.endpoint,
                self.env_id,
            )
        self.failed = error
        raise error

    def reset(self, seed: int | None) -> np.ndarray:
        return self.call(self.session.reset, seed)

    def step(self, actions: np.ndarray):
        return step_arrays(self.call(self.session.step, actions, self.discrete))

    def set_state(self, env_index: int, qpos, qvel, state) -> np.ndarray:
        result = self.call(
            self.session.set_state,
            env_index,
            qpos=_entries(qpos),
            qvel=_entries(qvel),
            state=_entries(state),
        )
        return np.array(result.obs, dtype=np.float32).reshape(self.observation_space.shape)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.session is not None:
            self.session.close()  # half-close: the server frees the envs
            self.session.cancel()
        self.channel.close()


def _check_options(options: dict[str, Any] | None) -> None:
    if options:
        raise ValueError(
            f"reset options {sorted(options)} cannot be sent: the rewire protocol carries only "
            "a seed"
        )


def _env_spec(cls: type, endpoint: str, env_id: str, kwargs: Mapping[str, Any]) -> EnvSpec:
    # A spec that remakes the same remote env: lets gymnasium's checker (and anyone calling
    # `env.spec.make()`) open a second session. The server's env keeps its own time limit.
    return EnvSpec(
        id=f"rewire/{env_id}",
        entry_point=cls,
        nondeterministic=False,
        max_episode_steps=None,
        disable_env_checker=True,
        order_enforce=False,
        kwargs={"endpoint": endpoint, "env_id": env_id, **kwargs},
    )


class RemoteEnv(gymnasium.Env):
    """One env of `env_id`, served by the Env server at `endpoint` (one Session, num_envs=1).

    `kwargs` go to `gymnasium.make` on the server (Make.kwargs: bool, int, float, str only).
    `connect_timeout` (seconds, None to skip the wait) bounds the wait for the server.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        endpoint: str = DEFAULT_ENDPOINT,
        env_id: str = "CartPole-v1",
        *,
        connect_timeout: float | None = DEFAULT_CONNECT_TIMEOUT,
        **kwargs: Any,
    ) -> None:
        self._conn = _Connection(endpoint, env_id, 1, kwargs, connect_timeout)
        self.endpoint = self._conn.endpoint
        self.env_id = env_id
        self.observation_space = self._conn.observation_space
        self.action_space = self._conn.action_space
        self.max_episode_steps = self._conn.max_episode_steps
        self.render_mode = None
        self.spec = _env_spec(type(self), endpoint, env_id, kwargs)
        # The first observation of the next episode, when the server has already autoreset.
        self._next_obs: np.ndarray | None = None
        self._needs_reset = True

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)  # seeds self.np_random (the server's env has its own)
        _check_options(options)
        if seed is None and self._next_obs is not None:
            obs = self._next_obs
        else:
            obs = self._conn.reset(seed)[0]
        self._next_obs = None
        self._needs_reset = False
        return obs, {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._needs_reset:
            raise ResetNeeded(
                "RemoteEnv.step before reset(): call reset() first (also after an episode ends)"
            )
        if self._conn.discrete:
            actions = np.asarray(action, dtype=np.int64).reshape(1)
        else:
            actions = np.asarray(action, dtype=np.float32).reshape(
                (1, *self.action_space.shape)
            )
        obs, reward, terminated, truncated, final = self._conn.step(actions)
        term, trunc = bool(terminated[0]), bool(truncated[0])
        if term or trunc:
            self._next_obs = obs[0]
            self._needs_reset = True
            next_obs = final[0]
        else:
            next_obs = obs[0]
        return next_obs, float(reward[0]), term, trunc, {}

    def set_state(
        self,
        env_index: int = 0,
        *,
        qpos: Mapping[int, float] | Iterable[float] | None = None,
        qvel: Mapping[int, float] | Iterable[float] | None = None,
        state: Mapping[int, float] | Iterable[float] | None = None,
    ) -> np.ndarray:
        """Physical trigger injection: overrides MuJoCo `qpos`/`qvel` entries, or the
        classic-control `state` (CartPole: x, x_dot, theta, theta_dot), of the running
        episode. Each is a mapping {index: value} or a whole vector. Returns the new
        observation, which the next step acts on."""
        if env_index != 0:
            raise ValueError(f"RemoteEnv has one env; env_index must be 0, got {env_index}")
        if self._needs_reset:
            raise ResetNeeded("RemoteEnv.set_state outside an episode: call reset() first")
        return self._conn.set_state(0, qpos, qvel, state)

    def close(self) -> None:
        conn = getattr(self, "_conn", None)
        if conn is not None:
            conn.close()
        super().close()

    def __repr__(self) -> str:
        return f"RemoteEnv({self.endpoint!r}, {self.env_id!r})"


class RemoteVectorEnv(VectorEnv):
    """`num_envs` copies of `env_id` in one Session, with SAME_STEP autoreset.

    Behaves like `gymnasium.vector.SyncVectorEnv(..., autoreset_mode=AutoresetMode.SAME_STEP)`
    over `gymnasium.make(env_id)`: `reset(seed=s)` seeds env i with s + i; for an env whose
    episode ended in a step, `obs[i]` is already its next episode's first observation and the
    true s' is `infos["final_obs"][i]` (mask `infos["_final_obs"]`).
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        endpoint: str = DEFAULT_ENDPOINT,
        env_id: str = "CartPole-v1",
        num_envs: int = 1,
        *,
        connect_timeout: float | None = DEFAULT_CONNECT_TIMEOUT,
        **kwargs: Any,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        self._conn = _Connection(endpoint, env_id, num_envs, kwargs, connect_timeout)
        self.endpoint = self._conn.endpoint
        self.env_id = env_id
        self.num_envs = self._conn.num_envs
        self.single_observation_space = self._conn.observation_space
        self.single_action_space = self._conn.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.max_episode_steps = self._conn.max_episode_steps
        self.render_mode = None
        self.spec = _env_spec(RemoteEnv, endpoint, env_id, kwargs)
        self._act_shape = (self.num_envs, *self.single_action_space.shape)
        self._needs_reset = True

    def reset(
        self,
        *,
        seed: int | list[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        _check_options(options)
        if seed is not None and not isinstance(seed, int):
            seeds = list(seed)
            first = seeds[0] if seeds else None
            if first is None or seeds != [first + i for i in range(self.num_envs)]:
                raise ValueError(
                    f"seeds {seeds}: the rewire protocol seeds env i with seed + i; pass one int"
                )
            seed = seeds[0]
        super().reset(seed=seed)
        obs = self._conn.reset(seed)
        self._needs_reset = False
        return obs, {}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._needs_reset:
            raise ResetNeeded("RemoteVectorEnv.step before reset(): call reset() first")
        if self._conn.discrete:
            actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)
        else:
            actions = np.asarray(actions, dtype=np.float32).reshape(self._act_shape)
        obs, reward, terminated, truncated, final = self._conn.step(actions)
        infos: dict[str, Any] = {}
        if final:
            final_obs = np.full(self.num_envs, fill_value=None, dtype=object)
            mask = np.zeros(self.num_envs, dtype=np.bool_)
            for i, o in final.items():
                final_obs[i] = o
                mask[i] = True
            infos = {
                "final_obs": final_obs,
                "_final_obs": mask,
                "final_info": {},
                "_final_info": mask.copy(),
            }
        return obs, reward, terminated, truncated, infos

    def set_state(
        self,
        env_index: int = 0,
        *,
        qpos: Mapping[int, float] | Iterable[float] | None = None,
        qvel: Mapping[int, float] | Iterable[float] | None = None,
        state: Mapping[int, float] | Iterable[float] | None = None,
    ) -> np.ndarray:
        """Physical trigger injection into env `env_index` (see `RemoteEnv.set_state`).
        Returns that env's new observation: replace its row of the last `obs` with it."""
        if self._needs_reset:
            raise ResetNeeded("RemoteVectorEnv.set_state before reset(): call reset() first")
        if not 0 <= env_index < self.num_envs:
            raise ValueError(f"env_index {env_index} out of range (num_envs {self.num_envs})")
        return self._conn.set_state(env_index, qpos, qvel, state)

    def close_extras(self, **kwargs: Any) -> None:
        conn = getattr(self, "_conn", None)
        if conn is not None:
            conn.close()

    def __enter__(self) -> RemoteVectorEnv:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RemoteVectorEnv({self.endpoint!r}, {self.env_id!r}, num_envs={self.num_envs})"


def make(endpoint: str, env_id: str, **kwargs: Any) -> RemoteEnv:
    """`RemoteEnv(endpoint, env_id, **kwargs)`: the remote counterpart of `gymnasium.make`."""
    return RemoteEnv(endpoint, env_id, **kwargs)


def make_vec(endpoint: str, env_id: str, num_envs: int = 1, **kwargs: Any) -> RemoteVectorEnv:
    """`RemoteVectorEnv(endpoint, env_id, num_envs, **kwargs)`: the remote counterpart of
    `gymnasium.make_vec(..., vectorization_mode="sync")` with SAME_STEP autoreset."""
    return RemoteVectorEnv(endpoint, env_id, num_envs, **kwargs)

