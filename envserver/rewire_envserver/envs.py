"""Construction of the vectorised environments, shared by the server and the in-process bench.

Everything that decides how an environment behaves lives here, so that the bench measures the
very environment the server serves: `gymnasium.make` per copy, `SyncVectorEnv` with SAME_STEP
autoreset and ``copy=False`` (the server serialises every batch before it steps again).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, SyncVectorEnv


class EnvError(Exception):
    """A request the environment layer refuses. `code` is the name of a grpc.StatusCode."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


# Keyword arguments of gymnasium.make that make no sense behind the protocol: there is no way to
# get frames back ("human" rendering would try to open a window on the server), and an
# Autoreset wrapper inside each copy would fight the vector env's SAME_STEP autoreset. MuJoCo's
# xml_file is a path on the server: a client could probe the server's files with it or load a
# model from anywhere it can write.
REFUSED_KWARGS = frozenset({"render_mode", "autoreset", "xml_file"})


def check_env_id(env_id: str) -> gymnasium.envs.registration.EnvSpec:
    """The registered spec of `env_id`; EnvError NOT_FOUND when there is none.

    Ids of the form ``module:EnvName-vN`` are refused: gymnasium would import `module`, and a
    client must not be able to make the server import arbitrary modules. Register such envs
    with the server's ``--import MODULE`` option instead.
    """
    if not env_id:
        raise EnvError("INVALID_ARGUMENT", "Make.env_id is empty")
    if ":" in env_id:
        raise EnvError(
            "NOT_FOUND",
            f"env id {env_id!r}: 'module:' prefixes are not served; start the envserver with "
            "--import MODULE to register the module's environments",
        )
    try:
        return gymnasium.spec(env_id)
    except gymnasium.error.Error as exc:
        raise EnvError("NOT_FOUND", f"unknown env id {env_id!r}: {exc}") from None


def make_envs(env_id: str, num_envs: int, kwargs: Mapping[str, Any] | None = None) -> SyncVectorEnv:
    """`num_envs` copies of `env_id` as a SyncVectorEnv with SAME_STEP autoreset.

    Errors from gymnasium become EnvError: NOT_FOUND for an unknown id, INVALID_ARGUMENT for
    keyword arguments the env refuses, FAILED_PRECONDITION for a missing dependency. Envs made
    before a failure are closed.
    """
    kwargs = dict(kwargs or {})
    check_env_id(env_id)
    refused = REFUSED_KWARGS.intersection(kwargs)
    if refused:
        raise EnvError(
            "INVALID_ARGUMENT", f"keyword argument(s) {sorted(refused)} are not supported"
        )
    made: list[gymnasium.Env] = []
    try:
        for _ in range(num_envs):
            made.append(gymnasium.make(env_id, **kwargs))
    except EnvError:
        _close_all(made)
        raise
    except gymnasium.error.DependencyNotInstalled as exc:
        _close_all(made)
        raise EnvError("FAILED_PRECONDITION", f"cannot make {env_id!r}: {exc}") from None
    except (TypeError, ValueError, AttributeError, AssertionError, gymnasium.error.Error) as exc:
        _close_all(made)
        raise EnvError(
            "INVALID_ARGUMENT",
            f"cannot make {env_id!r} with kwargs {kwargs!r}: {type(exc).__name__}: {exc}",
        ) from None
    except BaseException:
        _close_all(made)
        raise
    try:
        return SyncVectorEnv(
            [(lambda env=env: env) for env in made],
            copy=False,
            autoreset_mode=AutoresetMode.SAME_STEP,
        )
    except BaseException as exc:
        _close_all(made)
        if isinstance(exc, (RuntimeError, TypeError, ValueError)):
            raise EnvError("INVALID_ARGUMENT", f"cannot vectorise {env_id!r}: {exc}") from None
        raise


def _close_all(envs: list[gymnasium.Env]) -> None:
    for env in envs:
        try:
            env.close()
        except Exception:  # noqa: BLE001 - closing is best effort
            pass


def max_episode_steps(venv: SyncVectorEnv) -> int:
    """The time limit of one env (from its spec, including a `max_episode_steps` kwarg), or 0
    when there is none (or none that a uint32 holds)."""
    spec = getattr(venv.envs[0], "spec", None)
    steps = getattr(spec, "max_episode_steps", None) if spec is not None else None
    if isinstance(steps, int) and 0 < steps < 2**32:
        return steps
    return 0


@dataclass(frozen=True)
class SpaceInfo:
    """What the server needs to know about one env's observation or action space."""

    kind: str  # "box" or "discrete"
    shape: tuple[int, ...]
    size: int  # product(shape)
    low: np.ndarray | None = None  # flattened float32, box only
    high: np.ndarray | None = None
    n: int = 0  # discrete only
    start: int = 0
    dtype: np.dtype | None = None

    @staticmethod
    def of(space: gymnasium.Space, what: str) -> SpaceInfo:
        if isinstance(space, spaces.Box):
            shape = tuple(int(d) for d in space.shape)
            return SpaceInfo(
                kind="box",
                shape=shape,
                size=int(math.prod(shape)),
                low=np.asarray(space.low, dtype=np.float32).ravel(),
                high=np.asarray(space.high, dtype=np.float32).ravel(),
                dtype=np.dtype(space.dtype),
            )
        if isinstance(space, spaces.Discrete):
            return SpaceInfo(
                kind="discrete",
                shape=(),
                size=1,
                n=int(space.n),
                start=int(space.start),
                dtype=np.dtype(np.int64),
            )
        raise EnvError(
            "INVALID_ARGUMENT",
            f"unsupported {what} space {space}: the protocol carries Box and Discrete spaces only",
        )


def space_to_proto(info: SpaceInfo, pb) -> Any:
    """The `rewire.v1.Space` message of `info` (`pb` is the env_pb2 module)."""
    if info.kind == "box":
        return pb.Space(
            box=pb.BoxSpace(shape=list(info.shape), low=info.low.tolist(), high=info.high.tolist())
        )
    return pb.Space(discrete=pb.DiscreteSpace(n=info.n, start=info.start))
