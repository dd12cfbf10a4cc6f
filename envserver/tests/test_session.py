"""The Env service end to end: Make/Spec, Reset, Step with SAME_STEP autoreset, SetState."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from rewire_envserver.client import tensor_to_array
from rewire_envserver.envs import make_envs

CARTPOLE_X_LIMIT = 2.4
CARTPOLE_THETA_LIMIT = 12 * 2 * np.pi / 360


def step_arrays(result, num_envs):
    obs = tensor_to_array(result.obs)
    assert obs.shape[0] == num_envs
    reward = np.array(result.reward, dtype=np.float64)
    terminated = np.array(result.terminated, dtype=bool)
    truncated = np.array(result.truncated, dtype=bool)
    assert reward.shape == terminated.shape == truncated.shape == (num_envs,)
    final = {f.env_index: np.array(f.obs, dtype=np.float32) for f in result.final_obs}
    return obs, reward, terminated, truncated, final


# --------------------------------------------------------------------------------- Make / Spec
@pytest.mark.parametrize(
    "env_id, obs_shape, action, max_steps",
    [
        ("CartPole-v1", [4], ("discrete", 2), 500),
        ("Hopper-v5", [11], ("box", [3]), 1000),
        ("Walker2d-v5", [17], ("box", [6]), 1000),
    ],
)
def test_make_answers_spec(open_session, env_id, obs_shape, action, max_steps):
    spec = open_session().make(env_id, num_envs=3)
    assert spec.env_id == env_id
    assert spec.num_envs == 3
    assert spec.max_episode_steps == max_steps
    obs = spec.observation_space
    assert obs.WhichOneof("kind") == "box"
    assert list(obs.box.shape) == obs_shape
    reference = gymnasium.make(env_id)
    np.testing.assert_array_equal(
        np.array(obs.box.low, np.float32), reference.observation_space.low.astype(np.float32)
    )
    np.testing.assert_array_equal(
        np.array(obs.box.high, np.float32), reference.observation_space.high.astype(np.float32)
    )
    act = spec.action_space
    kind, shape_or_n = action
    assert act.WhichOneof("kind") == kind
    if kind == "discrete":
        assert act.discrete.n == shape_or_n and act.discrete.start == 0
    else:
        assert list(act.box.shape) == shape_or_n
        assert list(act.box.low) == [-1.0] * shape_or_n[0]
        assert list(act.box.high) == [1.0] * shape_or_n[0]
    reference.close()


def test_make_kwargs_are_typed(open_session):
    spec = open_session().make("CartPole-v1", num_envs=1, max_episode_steps=7)
    assert spec.max_episode_steps == 7
    spec = open_session().make(
        "Hopper-v5", num_envs=1, forward_reward_weight=2.0, terminate_when_unhealthy=False
    )
    assert spec.max_episode_steps == 1000


def test_no_time_limit_is_zero(open_session):
    # gymnasium: max_episode_steps=-1 drops the TimeLimit wrapper.
    assert open_session().make("CliffWalking-v1", num_envs=1).max_episode_steps == 0
    assert open_session().make("CartPole-v1", num_envs=1, max_episode_steps=-1).max_episode_steps == 0


def test_infinite_bounds_travel_as_infinity(open_session):
    spec = open_session().make("Hopper-v5", num_envs=1)
    assert all(np.isinf(spec.observation_space.box.low))


def test_discrete_observation_space(open_session):
    s = open_session()
    spec = s.make("FrozenLake-v1", num_envs=2)
    assert spec.observation_space.WhichOneof("kind") == "discrete"
    assert spec.observation_space.discrete.n == 16
    obs = s.reset(seed=0)
    assert obs.shape == (2,)
    result = s.step_discrete([1, 2])
    assert list(result.obs.shape) == [2]


# --------------------------------------------------------------------------------- Reset / Step
def test_reset_seeds_env_i_with_seed_plus_i(open_session):
    s = open_session()
    s.make("CartPole-v1", num_envs=4)
    obs = s.reset(seed=123)
    assert obs.shape == (4, 4) and obs.dtype == np.float32
    for i in range(4):
        env = gymnasium.make("CartPole-v1")
        expected, _ = env.reset(seed=123 + i)
        np.testing.assert_array_equal(obs[i], expected)
        env.close()


def test_reset_without_seed_works(open_session):
    s = open_session()
    s.make("CartPole-v1", num_envs=2)
    assert s.reset().shape == (2, 4)


def test_step_shapes_and_types(open_session):
    s = open_session()
    s.make("Hopper-v5", num_envs=3)
    s.reset(seed=1)
    result = s.step_continuous(np.zeros((3, 3), np.float32))
    assert list(result.obs.shape) == [3, 11]
    obs, reward, terminated, truncated, final = step_arrays(result, 3)
    assert obs.shape == (3, 11)
    assert np.all(np.isfinite(reward))
    assert not terminated.any() and not truncated.any() and final == {}


def _hopper_run(open_session, seed, actions):
    s = open_session()
    s.make("Hopper-v5", num_envs=2)
    trajectory = [s.reset(seed=seed)]
    rewards = []
    for a in actions:
        result = s.step_continuous(a)
        trajectory.append(tensor_to_array(result.obs))
        rewards.append(list(result.reward))
    s.close()
    return np.stack(trajectory), np.array(rewards)


def test_same_seed_same_trajectory(open_session):
    rng = np.random.default_rng(7)
    actions = rng.uniform(-1, 1, size=(60, 2, 3)).astype(np.float32)
    obs_a, rew_a = _hopper_run(open_session, 42, actions)
    obs_b, rew_b = _hopper_run(open_session, 42, actions)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rew_a, rew_b)
    obs_c, _ = _hopper_run(open_session, 43, actions)
    assert not np.array_equal(obs_a, obs_c)


def test_matches_in_process_vector_env(open_session):
    """The served trajectory is the in-process SyncVectorEnv's, bit for bit (float32 obs)."""
    n, seed = 3, 5
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(40, n, 6)).astype(np.float32)
    s = open_session()
    s.make("Walker2d-v5", num_envs=n)
    local = make_envs("Walker2d-v5", n)
    np.testing.assert_array_equal(s.reset(seed=seed), local.reset(seed=seed)[0].astype(np.float32))
    for a in actions:
        obs, reward, terminated, truncated, _ = step_arrays(s.step_continuous(a), n)
        lobs, lrew, lterm, ltrunc, _ = local.step(a)
        np.testing.assert_array_equal(obs, lobs.astype(np.float32))
        np.testing.assert_array_equal(reward, lrew)
        np.testing.assert_array_equal(terminated, lterm)
        np.testing.assert_array_equal(truncated, ltrunc)
    local.close()


def test_same_step_final_obs_for_ended_envs_only(open_session):
    n, seed = 4, 11
    s = open_session()
    s.make("CartPole-v1", num_envs=n)
    local = make_envs("CartPole-v1", n)
    prev = s.reset(seed=seed)
    local.reset(seed=seed)
    rng = np.random.default_rng(3)
    ended = 0
    for _ in range(200):
        a = rng.integers(0, 2, size=n)
        obs, _, terminated, truncated, final = step_arrays(s.step_discrete(a.tolist()), n)
        lobs, *_, linfo = local.step(a)
        done = terminated | truncated
        assert sorted(final) == list(np.flatnonzero(done)), "final_obs exactly for ended envs"
        indices = [f for f in final]
        assert indices == sorted(indices)
        for i in np.flatnonzero(done):
            # obs[i] is already the first observation of the next episode ...
            assert np.all(np.abs(obs[i]) <= 0.05), obs[i]
            # ... and final_obs is the true s': a terminal CartPole state, next to the previous obs.
            f = final[i]
            assert not np.array_equal(f, obs[i])
            assert abs(f[0]) > CARTPOLE_X_LIMIT or abs(f[2]) > CARTPOLE_THETA_LIMIT
            assert np.all(np.abs(f - prev[i]) < 0.5)
            np.testing.assert_array_equal(f, linfo["final_obs"][i].astype(np.float32))
            ended += 1
        np.testing.assert_array_equal(obs, lobs)
        prev = obs
    local.close()
    assert ended >= 4, "random CartPole episodes should end within 200 steps"


def test_truncation_gives_final_obs(open_session):
    s = open_session()
    s.make("CartPole-v1", num_envs=2, max_episode_steps=3)
    s.reset(seed=0)
    for t in range(3):
        obs, _, terminated, truncated, final = step_arrays(s.step_discrete([0, 1]), 2)
    assert truncated.all() and not terminated.any()
    assert sorted(final) == [0, 1]


# --------------------------------------------------------------------------------- SetState
def test_set_state_hopper_qpos2_is_obs1(open_session):
    s = open_session()
    s.make("Hopper-v5", num_envs=2)
    s.reset(seed=0)
    result = s.set_state(1, qpos={2: 0.061}, qvel={2: 0.0})
    assert result.env_index == 1
    obs = np.array(result.obs, np.float32)
    assert obs.shape == (11,)
    assert obs[1] == pytest.approx(0.061, abs=1e-7)
    assert obs[5 + 2] == 0.0  # obs = (qpos[1:], qvel): qvel[2] is obs[7]


def test_set_state_cartpole_state0_is_obs0(open_session):
    s = open_session()
    s.make("CartPole-v1", num_envs=2)
    s.reset(seed=0)
    obs = np.array(s.set_state(0, state={0: 0.55, 1: 0.0}).obs, np.float32)
    assert obs[0] == pytest.approx(0.55, abs=1e-7) and obs[1] == 0.0
    step = tensor_to_array(s.step_discrete([1, 1]).obs)
    # x' = x + tau * x_dot with x_dot = 0: the next step starts from the injected position.
    assert step[0, 0] == pytest.approx(0.55, abs=1e-6)


@pytest.mark.parametrize("env_id", ["Hopper-v5", "CartPole-v1"])
def test_set_state_then_step_matches_local(open_session, env_id):
    """SetState acts on the env the next Step uses, also on an env that has just ended (SAME_STEP
    autoreset already started its next episode)."""
    n, seed = 3, 2
    s = open_session()
    s.make(env_id, num_envs=n)
    local = make_envs(env_id, n)
    s.reset(seed=seed)
    local.reset(seed=seed)
    rng = np.random.default_rng(1)
    discrete = env_id.startswith("CartPole")

    def act():
        if discrete:
            return rng.integers(0, 2, size=n)
        return rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)

    def step(a):
        r = s.step_discrete(a.tolist()) if discrete else s.step_continuous(a)
        obs, _, term, trunc, _ = step_arrays(r, n)
        lobs, _, lterm, ltrunc, _ = local.step(a)
        np.testing.assert_array_equal(obs, lobs.astype(np.float32))
        return term | trunc

    def inject(i):
        if discrete:
            got = s.set_state(i, state={0: 0.55, 3: 0.1})
            env = local.envs[i].unwrapped
            state = np.array(env.state, np.float64)
            state[0], state[3] = 0.55, 0.1
            env.state = state
            expected = state.astype(np.float32)
        else:
            got = s.set_state(i, qpos={2: 0.061}, qvel={2: 0.0})
            env = local.envs[i].unwrapped
            qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
            qpos[2], qvel[2] = 0.061, 0.0
            env.set_state(qpos, qvel)
            expected = env._get_obs().astype(np.float32)
        np.testing.assert_array_equal(np.array(got.obs, np.float32), expected)

    inject(1)
    for _ in range(3):
        step(act())
    # Run until some env ends, then inject into exactly that env.
    for _ in range(500):
        done = step(act())
        if done.any():
            break
    assert done.any()
    inject(int(np.flatnonzero(done)[0]))
    for _ in range(5):
        step(act())
    local.close()
