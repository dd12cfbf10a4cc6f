"""One Env session: the state machine behind one `rewire.v1.Env/Session` stream.

Independent of gRPC: `EnvSession.handle` takes an `EnvRequest` and returns the `EnvResponse`,
or raises `EnvError` with the status code the stream must end with.

Decisions (documented for clients):

- Make must come first and only once per stream (FAILED_PRECONDITION otherwise).
- Make does not reset. Step or SetState before the first Reset: FAILED_PRECONDITION.
- Actions are validated, never repaired: wrong oneof case, count, shape, NaN/inf, a discrete
  action outside the space or a continuous one outside the box is INVALID_ARGUMENT, naming the
  env and the entry. Values are not clipped.
- SetState overrides MuJoCo qpos/qvel (via `set_state`, which runs `mj_forward`) or the
  classic-control `state`; the next Step acts from the overridden state (SyncVectorEnv keeps
  no state of its own that a step reads, and with SAME_STEP autoreset an env that has just
  ended is already in its next episode).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

import numpy as np

from .envs import EnvError, SpaceInfo, make_envs, max_episode_steps, space_to_proto
from .proto import env_pb2 as pb

DEFAULT_MAX_ENVS = 256

_EnvResponse = pb.EnvResponse
_isfinite = np.isfinite
_flatnonzero = np.flatnonzero
_float32 = np.float32


def kwargs_from_proto(kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """Typed keyword arguments: number → float, integer → int, flag → bool, text → str."""
    out: dict[str, Any] = {}
    for key, value in kwargs.items():
        kind = value.WhichOneof("kind")
        if kind is None:
            raise EnvError("INVALID_ARGUMENT", f"keyword argument {key!r} has no value")
        if not key.isidentifier():
            raise EnvError("INVALID_ARGUMENT", f"keyword argument name {key!r} is not an identifier")
        out[key] = getattr(value, kind)
    return out


class EnvSession:
    """The envs of one stream. Thread-safe: `close` may come from gRPC's termination callback."""

    def __init__(self, max_envs: int = DEFAULT_MAX_ENVS) -> None:
        self.max_envs = max_envs
        self.venv = None
        self.env_id = ""
        self.num_envs = 0
        self.needs_reset = True
        self.closed = False
        self._lock = threading.Lock()

    # ----------------------------------------------------------------------------- dispatch
    def handle(self, request) -> Any:
        with self._lock:
            if self.closed:
                raise EnvError("CANCELLED", "session closed")
            kind = request.WhichOneof("request")
            if kind == "step":
                return self._step(request.step)
            if kind == "reset":
                return self._reset(request.reset)
            if kind == "make":
                return self._make(request.make)
            if kind == "set_state":
                return self._set_state(request.set_state)
            raise EnvError("INVALID_ARGUMENT", "empty EnvRequest (no request set)")

    def close(self) -> None:
        with self._lock:
            self.closed = True
            venv, self.venv = self.venv, None
        if venv is not None:
            venv.close()

    def _require_made(self, what: str) -> None:
        if self.venv is None:
            raise EnvError("FAILED_PRECONDITION", f"{what} before Make: the first request must be Make")

    # ----------------------------------------------------------------------------- Make
    def _make(self, make) -> Any:
        if self.venv is not None:
            raise EnvError(
                "FAILED_PRECONDITION",
                f"Make already called on this stream ({self.env_id} x{self.num_envs}); "
                "open a new stream for another environment",
            )
        n = make.num_envs
        if n == 0 or n > self.max_envs:
            raise EnvError(
                "INVALID_ARGUMENT",
                f"Make.num_envs must be between 1 and {self.max_envs} (server limit), got {n}",
            )
        kwargs = kwargs_from_proto(make.kwargs)
        venv = make_envs(make.env_id, n, kwargs)
        try:
            obs_info = SpaceInfo.of(venv.single_observation_space, "observation")
            act_info = SpaceInfo.of(venv.single_action_space, "action")
            if act_info.kind == "box" and act_info.dtype.kind not in "f":
                raise EnvError(
                    "INVALID_ARGUMENT",
                    f"unsupported action space {venv.single_action_space}: Box actions must be floats",
                )
            spec = pb.Spec(
                env_id=make.env_id,
                num_envs=n,
                observation_space=space_to_proto(obs_info, pb),
                action_space=space_to_proto(act_info, pb),
                max_episode_steps=max_episode_steps(venv),
            )
        except BaseException:
            venv.close()
            raise
        self.venv = venv
        self.env_id = make.env_id
        self.num_envs = n
        self.obs_info = obs_info
        self.act_info = act_info
        self.obs_shape = [n, *obs_info.shape]
        self.obs_size = obs_info.size
        self.act_shape = [n, *act_info.shape]
        self.act_batch = (n, *act_info.shape)
        self.act_total = n * act_info.size
        if act_info.kind == "box":
            # Bounds broadcast against the [num_envs, size] view of the actions.
            self.act_low = act_info.low.reshape(1, -1)
            self.act_high = act_info.high.reshape(1, -1)
            self.act_dtype = act_info.dtype
            self.act_unbounded = bool(
                np.isinf(act_info.low).any() or np.isinf(act_info.high).any()
            )
        else:
            self.act_lo = act_info.start
            self.act_hi = act_info.start + act_info.n  # exclusive
        self.needs_reset = True
        return _EnvResponse(spec=spec)

    # ----------------------------------------------------------------------------- Reset
    def _reset(self, reset) -> Any:
        self._require_made("Reset")
        seed = int(reset.seed) if reset.HasField("seed") else None
        obs, _info = self.venv.reset(seed=seed)
        self.needs_reset = False
        resp = _EnvResponse()
        t = resp.reset.obs
        t.shape.extend(self.obs_shape)
        t.data.extend(np.asarray(obs).ravel().tolist())
        return resp

    # ----------------------------------------------------------------------------- Step
    def _step(self, step) -> Any:
        if self.venv is None:
            self._require_made("Step")
        if self.needs_reset:
            raise EnvError("FAILED_PRECONDITION", "Step before Reset: call Reset first")
        if self.act_info.kind == "discrete":
            actions = self._discrete_actions(step)
        else:
            actions = self._box_actions(step)

        obs, reward, terminated, truncated, info = self.venv.step(actions)

        resp = _EnvResponse()
        r = resp.step
        t = r.obs
        t.shape.extend(self.obs_shape)
        t.data.extend(obs.ravel().tolist())
        r.reward.extend(reward.tolist())
        r.terminated.extend(terminated.tolist())
        r.truncated.extend(truncated.tolist())
        mask = info.get("_final_obs")
        if mask is not None:
            final = info["final_obs"]
            add = r.final_obs.add
            for i in _flatnonzero(mask).tolist():
                add(env_index=i, obs=np.asarray(final[i]).ravel().tolist())
        return resp

    def _discrete_actions(self, step) -> np.ndarray:
        if step.WhichOneof("actions") != "discrete":
            raise EnvError(
                "INVALID_ARGUMENT",
                f"{self.env_id} has a discrete action space: send Step.discrete, not "
                f"{step.WhichOneof('actions') or 'no actions'}",
            )
        values = step.discrete.values
        if len(values) != self.num_envs:
            raise EnvError(
                "INVALID_ARGUMENT",
                f"Step.discrete has {len(values)} actions, expected one per env ({self.num_envs})",
            )
        lo, hi = self.act_lo, self.act_hi
        if self.num_envs <= 64:  # plain Python is faster than numpy for a few values
            v = values[:]
            if min(v) < lo or max(v) >= hi:
                self._discrete_error(np.array(v, dtype=np.int64))
            return np.array(v, dtype=np.int64)
        a = np.array(values, dtype=np.int64)
        if ((a < lo) | (a >= hi)).any():
            self._discrete_error(a)
        return a

    def _discrete_error(self, a: np.ndarray) -> None:
        i = int(_flatnonzero((a < self.act_lo) | (a >= self.act_hi))[0])
        raise EnvError(
            "INVALID_ARGUMENT",
            f"env {i}: action {int(a[i])} outside the action space "
            f"[{self.act_lo}, {self.act_hi - 1}]",
        )

    def _box_actions(self, step) -> np.ndarray:
        if step.WhichOneof("actions") != "continuous":
            raise EnvError(
                "INVALID_ARGUMENT",
                f"{self.env_id} has a Box action space: send Step.continuous, not "
                f"{step.WhichOneof('actions') or 'no actions'}",
            )
        t = step.continuous
        data = t.data
        if list(t.shape) != self.act_shape:
            raise EnvError(
                "INVALID_ARGUMENT",
                f"Step.continuous has shape {list(t.shape)}, expected {self.act_shape} "
                "([num_envs, *action_shape])",
            )
        if len(data) != self.act_total:
            raise EnvError(
                "INVALID_ARGUMENT",
                f"Step.continuous has {len(data)} values, its shape {self.act_shape} "
                f"needs {self.act_total}",
            )
        flat = np.array(data[:], dtype=_float32).reshape(self.num_envs, -1)
        # One pass for the common case: NaN fails both comparisons, so `inside` is False for it
        # (and for ±inf, unless the box is unbounded there).
        inside = (flat >= self.act_low) & (flat <= self.act_high)
        if not inside.all() or (self.act_unbounded and not _isfinite(flat).all()):
            self._box_error(flat)
        actions = flat.reshape(self.act_batch)
        if actions.dtype != self.act_dtype:
            actions = actions.astype(self.act_dtype)
        return actions

    def _box_error(self, flat: np.ndarray) -> None:
        finite = _isfinite(flat)
        if not finite.all():
            i, j = (int(k[0]) for k in np.nonzero(~finite))
            raise EnvError(
                "INVALID_ARGUMENT", f"env {i}: action entry {j} is {float(flat[i, j])} (not finite)"
            )
        i, j = (int(k[0]) for k in np.nonzero((flat < self.act_low) | (flat > self.act_high)))
        raise EnvError(
            "INVALID_ARGUMENT",
            f"env {i}: action entry {j} = {float(flat[i, j])!r} outside the action box "
            f"[{float(self.act_low[0, j])!r}, {float(self.act_high[0, j])!r}] "
            "(values are refused, not clipped)",
        )

    # ----------------------------------------------------------------------------- SetState
    def _set_state(self, req) -> Any:
        self._require_made("SetState")
        if self.needs_reset:
            raise EnvError("FAILED_PRECONDITION", "SetState before Reset: call Reset first")
        i = req.env_index
        if i >= self.num_envs:
            raise EnvError(
                "INVALID_ARGUMENT",
                f"SetState.env_index {i} out of range: the session has {self.num_envs} envs",
            )
        env = self.venv.envs[i].unwrapped
        if _is_mujoco(env):
            if len(req.state):
                raise EnvError(
                    "INVALID_ARGUMENT",
                    f"{self.env_id} is a MuJoCo env: set qpos/qvel, not state",
                )
            qpos = np.array(env.data.qpos, dtype=np.float64)
            qvel = np.array(env.data.qvel, dtype=np.float64)
            _override(qpos, req.qpos, "qpos")
            _override(qvel, req.qvel, "qvel")
            env.set_state(qpos, qvel)
            obs = env._get_obs()
        elif getattr(env, "state", None) is not None:
            if len(req.qpos) or len(req.qvel):
                raise EnvError(
                    "INVALID_ARGUMENT",
                    f"{self.env_id} is not a MuJoCo env: set state, not qpos/qvel",
                )
            state = np.array(env.state, dtype=np.float64)
            if state.ndim != 1:
                raise EnvError("INVALID_ARGUMENT", f"{self.env_id}: state is not a flat vector")
            _override(state, req.state, "state")
            env.state = state
            if hasattr(env, "_get_obs"):  # e.g. Pendulum
                obs = env._get_obs()
            elif hasattr(env, "_get_ob"):  # Acrobot
                obs = env._get_ob()
            else:  # CartPole, MountainCar: the observation is the state
                obs = state
        else:
            raise EnvError(
                "INVALID_ARGUMENT", f"{self.env_id} does not support state injection"
            )
        resp = _EnvResponse()
        r = resp.set_state
        r.env_index = i
        r.obs.extend(np.asarray(obs, dtype=np.float32).ravel().tolist())
        return resp


def _is_mujoco(env) -> bool:
    return hasattr(env, "set_state") and hasattr(env, "data") and hasattr(env.data, "qpos")


def _override(target: np.ndarray, entries, name: str) -> None:
    size = target.shape[0]
    for e in entries:
        if e.index >= size:
            raise EnvError(
                "INVALID_ARGUMENT", f"{name} index {e.index} out of range (size {size})"
            )
        if not np.isfinite(e.value):
            raise EnvError("INVALID_ARGUMENT", f"{name}[{e.index}] = {e.value} is not finite")
        target[e.index] = e.value
