"""The gymnasium adapters (RemoteEnv, RemoteVectorEnv) against a real envserver and, through
the real rewire-proxy binary, against the proxy in front of it.

The proxy binary: $REWIRE_PROXY_BIN, else <repo>/target/release/rewire-proxy. When neither
exists the proxy variants fail (they do not skip): run `cargo build --release -p rewire-proxy`.
"""

from __future__ import annotations

import os
import selectors
import socket
import subprocess
import tempfile
import time
import warnings
from pathlib import Path

import gymnasium as gym
import grpc
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from rewire_envserver.remote import RemoteEnv, RemoteEnvError, RemoteVectorEnv, make, make_vec

from conftest import wait_until

REPO = Path(__file__).resolve().parents[2]
LISTENING = "rewire-proxy listening on "


def proxy_binary() -> Path:
    env = os.environ.get("REWIRE_PROXY_BIN")
    path = Path(env) if env else REPO / "target" / "release" / "rewire-proxy"
    if not path.is_file():
        origin = "REWIRE_PROXY_BIN" if env else "the default location"
        pytest.fail(
            f"rewire-proxy binary not found at {path} ({origin}): run "
            "`cargo build --release -p rewire-proxy` (or set REWIRE_PROXY_BIN)",
            pytrace=False,
        )
    return path


@pytest.fixture(scope="session")
def proxy(server):
    """A real rewire-proxy in front of the test envserver; yields its host:port."""
    binary = proxy_binary()
    env = {k: v for k, v in os.environ.items() if not k.startswith("REWIRE_PROXY_")}
    env.setdefault("RUST_LOG", "warn")
    log = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(
        [str(binary), "--listen", "127.0.0.1:0", "--control-listen", "127.0.0.1:0",
         "--upstream", f"http://{server.address}"],
        stdout=subprocess.PIPE,
        stderr=log,
        text=True,
        env=env,
    )
    try:
        line = _read_line(proc, timeout=15)
        if not line.startswith(LISTENING):
            log.seek(0)
            pytest.fail(f"rewire-proxy printed {line!r}; stderr: {log.read()}", pytrace=False)
        yield line[len(LISTENING) :].strip()
    finally:
        proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()
        log.close()


def _read_line(proc: subprocess.Popen, timeout: float) -> str:
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        if not sel.select(timeout):
            return f"<nothing within {timeout} s>"
        return proc.stdout.readline().rstrip("\n")
    finally:
        sel.close()


@pytest.fixture(params=["direct", "proxy"])
def endpoint(request, server) -> str:
    if request.param == "direct":
        return server.address
    return request.getfixturevalue("proxy")


@pytest.fixture
def remote(endpoint):
    """Factory of RemoteEnvs on `endpoint`; all are closed at the end of the test."""
    envs = []

    def factory(env_id: str, **kwargs):
        env = RemoteEnv(endpoint, env_id, **kwargs)
        envs.append(env)
        return env

    yield factory
    for env in envs:
        env.close()


def balance(obs) -> int:
    """A CartPole policy that keeps the pole up for long (so that time limits are reached)."""
    return int(3.0 * obs[2] + obs[3] > 0)


# ------------------------------------------------------------------------------ check_env
@pytest.mark.parametrize("env_id", ["CartPole-v1", "Hopper-v5"])
def test_check_env_passes(remote, env_id):
    env = remote(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    # Unbounded observation boxes draw the same warnings from gymnasium's own envs.
    other = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert other == []
    assert env.spec is not None and env.spec.nondeterministic is False  # checks ran in full


def test_spaces_from_spec(remote):
    cart = remote("CartPole-v1")
    local = gym.make("CartPole-v1")
    assert cart.action_space == local.action_space
    assert cart.observation_space == local.observation_space
    assert cart.max_episode_steps == 500
    hopper = remote("Hopper-v5")
    local = gym.make("Hopper-v5")
    assert hopper.action_space == local.action_space
    assert hopper.observation_space.dtype == np.float32
    assert hopper.observation_space.shape == local.observation_space.shape


# ------------------------------------------------------------------------------ trajectories
def run_pair(remote_env, local_env, steps, policy, seed, reseed_every=None):
    """Steps both envs with the same actions; resets both (without a seed, as an agent does)
    whenever an episode ends. Returns the number of episode ends seen."""
    obs_r, info = remote_env.reset(seed=seed)
    obs_l, _ = local_env.reset(seed=seed)
    assert info == {}
    np.testing.assert_array_equal(obs_r, np.asarray(obs_l, dtype=np.float32))
    ends = 0
    for t in range(steps):
        action = policy(obs_r, t)
        obs_r, rew_r, term_r, trunc_r, info = remote_env.step(action)
        obs_l, rew_l, term_l, trunc_l, _ = local_env.step(action)
        np.testing.assert_array_equal(
            obs_r, np.asarray(obs_l, dtype=np.float32), err_msg=f"step {t}"
        )
        assert obs_r.dtype == np.float32
        assert (rew_r, term_r, trunc_r) == (float(rew_l), term_l, trunc_l), f"step {t}"
        assert type(rew_r) is float and type(term_r) is bool and type(trunc_r) is bool
        if term_r or trunc_r:
            ends += 1
            with pytest.raises(ResetNeeded):
                remote_env.step(action)  # no step past the end of an episode
            reseed = reseed_every is not None and ends % reseed_every == 0
            s = seed + ends if reseed else None
            obs_r, _ = remote_env.reset(seed=s)
            obs_l, _ = local_env.reset(seed=s)
            np.testing.assert_array_equal(
                obs_r, np.asarray(obs_l, dtype=np.float32), err_msg=f"reset after step {t}"
            )
    return ends


def test_cartpole_matches_local_across_episode_ends(remote):
    rng = np.random.default_rng(0)
    ends = run_pair(
        remote("CartPole-v1"),
        gym.make("CartPole-v1"),
        steps=300,
        policy=lambda obs, t: int(rng.integers(2)),
        seed=7,
        reseed_every=3,  # mixes reset() (the autoreset obs) and reset(seed) (a real Reset)
    )
    assert ends >= 8


def test_truncation_and_kwargs_match_local(remote):
    # max_episode_steps goes to gymnasium.make on the server; the balancing policy survives
    # 25 steps, so every episode ends by truncation.
    env = remote("CartPole-v1", max_episode_steps=25)
    assert env.max_episode_steps == 25
    local = gym.make("CartPole-v1", max_episode_steps=25)
    ends = run_pair(env, local, steps=100, policy=lambda obs, t: balance(obs), seed=3)
    assert ends == 4


def test_hopper_matches_local(remote):
    rng = np.random.default_rng(1)
    local = gym.make("Hopper-v5")
    ends = run_pair(
        remote("Hopper-v5"),
        local,
        steps=250,
        policy=lambda obs, t: rng.uniform(-1, 1, size=3).astype(np.float32),
        seed=11,
        reseed_every=2,
    )
    assert ends >= 2


def test_reset_mid_episode_and_reset_determinism(remote):
    env = remote("CartPole-v1")
    local = gym.make("CartPole-v1")
    first, _ = env.reset(seed=5)
    env.step(0)
    again, _ = env.reset(seed=5)
    np.testing.assert_array_equal(first, again)
    # reset() mid-episode is a real Reset that continues the env's random stream.
    local.reset(seed=5)
    np.testing.assert_array_equal(env.reset()[0], np.float32(local.reset()[0]))


# ------------------------------------------------------------------------------ vector env
@pytest.mark.parametrize(("env_id", "num_envs", "steps"), [("CartPole-v1", 4, 300), ("Hopper-v5", 3, 200)])
def test_vector_matches_sync_vector_env_same_step(endpoint, env_id, num_envs, steps):
    venv = RemoteVectorEnv(endpoint, env_id, num_envs)
    local = SyncVectorEnv(
        [lambda: gym.make(env_id) for _ in range(num_envs)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )
    try:
        assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
        assert venv.num_envs == num_envs
        assert venv.single_action_space == local.single_action_space
        assert venv.action_space == local.action_space
        assert venv.observation_space.shape == local.observation_space.shape
        assert venv.single_observation_space.shape == local.single_observation_space.shape

        obs_r, _ = venv.reset(seed=21)
        obs_l, _ = local.reset(seed=21)
        np.testing.assert_array_equal(obs_r, obs_l.astype(np.float32))
        venv.action_space.seed(0)
        ended = 0
        for t in range(steps):
            actions = venv.action_space.sample()
            obs_r, rew_r, term_r, trunc_r, info_r = venv.step(actions)
            obs_l, rew_l, term_l, trunc_l, info_l = local.step(actions)
            np.testing.assert_array_equal(obs_r, obs_l.astype(np.float32), err_msg=f"step {t}")
            np.testing.assert_array_equal(rew_r, rew_l)
            assert rew_r.dtype == np.float64 and term_r.dtype == np.bool_
            np.testing.assert_array_equal(term_r, term_l)
            np.testing.assert_array_equal(trunc_r, trunc_l)
            assert ("_final_obs" in info_r) == ("_final_obs" in info_l), f"step {t}"
            if "_final_obs" in info_l:
                ended += int(info_l["_final_obs"].sum())
                np.testing.assert_array_equal(info_r["_final_obs"], info_l["_final_obs"])
                np.testing.assert_array_equal(info_r["_final_info"], info_l["_final_info"])
                for i in np.flatnonzero(info_l["_final_obs"]):
                    np.testing.assert_array_equal(
                        info_r["final_obs"][i], np.float32(info_l["final_obs"][i])
                    )
                assert all(
                    info_r["final_obs"][i] is None for i in np.flatnonzero(~info_r["_final_obs"])
                )
        assert ended >= 2
        # Seeds as a list are accepted when they follow the protocol's seed + i convention.
        np.testing.assert_array_equal(
            venv.reset(seed=list(range(30, 30 + num_envs)))[0], local.reset(seed=30)[0].astype(np.float32)
        )
        with pytest.raises(ValueError, match="seed \\+ i"):
            venv.reset(seed=[1] * num_envs if num_envs > 1 else [None])
    finally:
        venv.close()
        local.close()
    venv.close()  # closing twice is fine
    assert venv.closed


# ------------------------------------------------------------------------------ state injection
def test_set_state_cartpole_matches_local(remote):
    env = remote("CartPole-v1")
    local = gym.make("CartPole-v1")
    env.reset(seed=2)
    local.reset(seed=2)
    obs = env.set_state(state={0: 0.55})
    state = np.array(local.unwrapped.state, dtype=np.float64)
    state[0] = 0.55
    local.unwrapped.state = state
    np.testing.assert_array_equal(obs, state.astype(np.float32))
    for _ in range(5):
        o_r, r_r, *_ = env.step(1)
        o_l, r_l, *_ = local.step(1)
        np.testing.assert_array_equal(o_r, np.float32(o_l))


def test_set_state_hopper_and_vector(endpoint):
    with RemoteVectorEnv(endpoint, "Hopper-v5", 2) as venv:
        venv.reset(seed=0)
        obs = venv.set_state(1, qpos={2: 0.061}, qvel={2: 0.0})
        assert obs.shape == (11,) and obs[1] == pytest.approx(0.061)
        with pytest.raises(ValueError):
            venv.set_state(2, qpos={2: 0.0})
    env = RemoteEnv(endpoint, "Hopper-v5")
    try:
        with pytest.raises(ResetNeeded):
            env.set_state(qpos={2: 0.06})
        env.reset(seed=0)
        full = np.zeros(6)
        full[1] = 1.5
        obs = env.set_state(qpos=full)  # a whole vector is accepted too
        assert obs[0] == pytest.approx(1.5) and obs[1] == 0.0
    finally:
        env.close()


# ------------------------------------------------------------------------------ errors
def test_unknown_env_id_is_not_found(endpoint):
    with pytest.raises(RemoteEnvError) as info:
        make(endpoint, "NoSuchEnv-v0")
    assert info.value.code == grpc.StatusCode.NOT_FOUND
    assert "NoSuchEnv-v0" in info.value.details
    assert "NOT_FOUND" in str(info.value)
    with pytest.raises(RemoteEnvError) as info:
        make_vec(endpoint, "NoSuchEnv-v0", 2)
    assert info.value.code == grpc.StatusCode.NOT_FOUND


def test_action_outside_box_is_invalid_argument(remote):
    env = remote("Hopper-v5")
    env.reset(seed=0)
    with pytest.raises(RemoteEnvError) as info:
        env.step(np.array([2.0, 0.0, 0.0], dtype=np.float32))
    assert info.value.code == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(RemoteEnvError, match="already ended") as info:
        env.reset(seed=0)  # the session is over after an error
    assert info.value.code == grpc.StatusCode.INVALID_ARGUMENT


def test_bad_make_kwarg_is_invalid_argument(remote):
    with pytest.raises(RemoteEnvError) as info:
        remote("CartPole-v1", no_such_kwarg=1)
    assert info.value.code == grpc.StatusCode.INVALID_ARGUMENT


def test_step_before_reset_and_options(remote):
    env = remote("CartPole-v1")
    with pytest.raises(ResetNeeded):
        env.step(0)
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"low": -0.1})
    env.reset(options={})


def test_unreachable_endpoint_is_unavailable():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    with pytest.raises(RemoteEnvError) as info:
        RemoteEnv(f"http://127.0.0.1:{port}", "CartPole-v1", connect_timeout=0.5)
    assert info.value.code == grpc.StatusCode.UNAVAILABLE
    assert time.monotonic() - start < 5
    with pytest.raises(RemoteEnvError) as info:  # without the wait: gRPC's own error
        RemoteEnv(f"127.0.0.1:{port}", "CartPole-v1", connect_timeout=None)
    assert info.value.code == grpc.StatusCode.UNAVAILABLE


def test_close_frees_the_session(server):
    before = server.servicer.active_sessions
    env = RemoteEnv(server.address, "CartPole-v1")
    env.reset(seed=0)
    assert server.servicer.active_sessions == before + 1
    env.close()
    env.close()  # idempotent
    assert wait_until(lambda: server.servicer.active_sessions == before)
    with pytest.raises(RemoteEnvError) as info:
        env.reset(seed=0)
    assert info.value.code == grpc.StatusCode.CANCELLED
