"""Bad input ends the stream with a clear status; the server keeps serving new streams; a
stream that ends in any way frees its envs."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from conftest import MAX_ENVS, wait_until
from rewire_envserver.client import Session, open_channel
from rewire_envserver.proto import env_pb2 as pb
from rewire_envserver.server import MAX_MESSAGE_BYTES, BackgroundServer, ServerConfig

INVALID = grpc.StatusCode.INVALID_ARGUMENT
PRECONDITION = grpc.StatusCode.FAILED_PRECONDITION


def expect_status(code, fn, *args, match: str | None = None, **kwargs):
    with pytest.raises(grpc.RpcError) as info:
        fn(*args, **kwargs)
    err = info.value
    assert err.code() == code, err.details()
    if match is not None:
        assert match in err.details(), err.details()
    return err.details()


@pytest.fixture(autouse=True)
def still_serving(open_session):
    """After every test: a fresh stream on the same server works."""
    yield
    s = open_session()
    s.make("CartPole-v1", num_envs=1)
    assert s.reset(seed=0).shape == (1, 4)
    s.close()


def made(open_session, env_id="CartPole-v1", n=2, reset=True):
    s = open_session()
    s.make(env_id, num_envs=n)
    if reset:
        s.reset(seed=0)
    return s


# ------------------------------------------------------------------------- order of requests
def test_step_before_make(open_session):
    expect_status(PRECONDITION, open_session().step_discrete, [0], match="before Make")


def test_reset_before_make(open_session):
    expect_status(PRECONDITION, open_session().reset, 0, match="before Make")


def test_set_state_before_make(open_session):
    expect_status(PRECONDITION, open_session().set_state, 0, state={0: 0.1}, match="before Make")


def test_second_make(open_session):
    s = made(open_session)
    expect_status(PRECONDITION, s.make, "CartPole-v1", 1, match="already")


def test_step_before_reset(open_session):
    s = made(open_session, reset=False)
    expect_status(PRECONDITION, s.step_discrete, [0, 1], match="call Reset first")


def test_set_state_before_reset(open_session):
    s = made(open_session, reset=False)
    expect_status(PRECONDITION, s.set_state, 0, state={0: 0.1}, match="Reset first")


def test_empty_request(open_session):
    s = made(open_session)
    expect_status(INVALID, s.call, pb.EnvRequest())


# ------------------------------------------------------------------------- Make
def test_unknown_env_id(open_session):
    expect_status(grpc.StatusCode.NOT_FOUND, open_session().make, "NoSuchEnv-v0", 1)


def test_unknown_version(open_session):
    expect_status(grpc.StatusCode.NOT_FOUND, open_session().make, "CartPole-v99", 1)


def test_module_prefixed_env_id_is_not_imported(open_session):
    expect_status(grpc.StatusCode.NOT_FOUND, open_session().make, "antigravity:Fly-v0", 1)


def test_empty_env_id(open_session):
    expect_status(INVALID, open_session().make, "", 1)


def test_unknown_kwarg(open_session):
    expect_status(INVALID, open_session().make, "Hopper-v5", 1, no_such_option=1, match="TypeError")


def test_render_mode_refused(open_session):
    expect_status(INVALID, open_session().make, "CartPole-v1", 1, render_mode="human")


def test_autoreset_wrapper_refused(open_session):
    expect_status(INVALID, open_session().make, "CartPole-v1", 1, autoreset=True)


def test_model_file_refused(open_session):
    for path in ["/etc/passwd", "hopper.xml"]:
        expect_status(INVALID, open_session().make, "Hopper-v5", 1, xml_file=path, match="xml_file")


def test_kwarg_of_the_wrong_type(open_session):
    expect_status(INVALID, open_session().make, "CartPole-v1", 1, max_episode_steps="ten")


def test_kwarg_without_value(open_session):
    req = pb.EnvRequest(
        make=pb.Make(env_id="CartPole-v1", num_envs=1, kwargs={"max_episode_steps": pb.KwargValue()})
    )
    expect_status(INVALID, open_session().call, req, match="no value")


@pytest.mark.parametrize("n", [0, MAX_ENVS + 1, 10**9])
def test_num_envs_out_of_range(open_session, n):
    expect_status(INVALID, open_session().make, "CartPole-v1", n, match=str(MAX_ENVS))


# ------------------------------------------------------------------------- Step
def test_discrete_wrong_count(open_session):
    expect_status(INVALID, made(open_session).step_discrete, [0], match="expected one per env")


def test_discrete_out_of_range(open_session):
    expect_status(INVALID, made(open_session).step_discrete, [0, 2], match="env 1")


def test_negative_discrete(open_session):
    expect_status(INVALID, made(open_session).step_discrete, [-1, 0], match="env 0")


def test_tensor_for_discrete_space(open_session):
    s = made(open_session)
    expect_status(INVALID, s.step_continuous, np.zeros((2, 1)), match="Step.discrete")


def test_discrete_for_box_space(open_session):
    s = made(open_session, "Hopper-v5")
    expect_status(INVALID, s.step_discrete, [0, 0], match="Step.continuous")


def test_step_without_actions(open_session):
    s = made(open_session, "Hopper-v5")
    expect_status(INVALID, s.call, pb.EnvRequest(step=pb.Step()))


@pytest.mark.parametrize("shape", [(2, 2), (3, 3), (6,), (2, 3, 1)])
def test_wrong_action_shape(open_session, shape):
    s = made(open_session, "Hopper-v5")
    expect_status(INVALID, s.step_continuous, np.zeros(shape), match="shape")


def test_data_does_not_match_shape(open_session):
    s = made(open_session, "Hopper-v5")
    req = pb.EnvRequest(step=pb.Step(continuous=pb.Tensor(shape=[2, 3], data=[0.0] * 5)))
    expect_status(INVALID, s.call, req, match="needs 6")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action(open_session, bad):
    s = made(open_session, "Hopper-v5")
    a = np.zeros((2, 3), np.float32)
    a[1, 2] = bad
    expect_status(INVALID, s.step_continuous, a, match="env 1: action entry 2")


@pytest.mark.parametrize("bad", [1.0001, -1.5, 3.0])
def test_action_outside_box_is_refused_not_clipped(open_session, bad):
    s = made(open_session, "Hopper-v5")
    a = np.zeros((2, 3), np.float32)
    a[1, 2] = bad
    details = expect_status(INVALID, s.step_continuous, a, match="env 1: action entry 2")
    assert "outside the action box" in details


def test_action_on_the_bound_is_accepted(open_session):
    s = made(open_session, "Hopper-v5")
    result = s.step_continuous(np.array([[1, -1, 1], [-1, 1, -1]], np.float32))
    assert len(result.reward) == 2


def test_large_message_reaches_the_server(open_session):
    """A 6 MiB request passes the transport (64 MiB limit) and gets the server's own answer."""
    s = made(open_session, "Hopper-v5")
    expect_status(INVALID, s.step_continuous, np.zeros((2, 3 * 262_144)), match="shape")


def test_oversized_message_is_resource_exhausted(server, open_session):
    """Over the 64 MiB limit the server refuses with RESOURCE_EXHAUSTED. The client here has no
    limit of its own: with the default CHANNEL_OPTIONS the client refuses first (its error says
    CLIENT), which is easy to mistake for the server's answer. Other streams carry on."""
    other = made(open_session, "CartPole-v1", n=1)
    unlimited = grpc.insecure_channel(
        server.address,
        options=[("grpc.max_send_message_length", -1), ("grpc.max_receive_message_length", -1)],
    )
    try:
        s = Session(unlimited, timeout=60)
        s.make("Hopper-v5", num_envs=1)
        s.reset(seed=0)
        n = MAX_MESSAGE_BYTES // 4 + 1024
        req = pb.EnvRequest(step=pb.Step(continuous=pb.Tensor(shape=[1, n], data=np.zeros(n))))
        details = expect_status(grpc.StatusCode.RESOURCE_EXHAUSTED, s.call, req)
        assert "SERVER" in details and "larger than max" in details, details
    finally:
        unlimited.close()
    assert len(other.step_discrete([0]).reward) == 1
    details = expect_status(
        grpc.StatusCode.RESOURCE_EXHAUSTED, made(open_session, "Hopper-v5", n=1).call, req
    )
    assert "CLIENT" in details, details


# ------------------------------------------------------------------------- SetState
def test_set_state_env_index_out_of_range(open_session):
    expect_status(INVALID, made(open_session).set_state, 2, state={0: 0.1}, match="out of range")


def test_set_state_index_out_of_range(open_session):
    expect_status(INVALID, made(open_session).set_state, 0, state={4: 0.1}, match="state index 4")


def test_qpos_on_cartpole(open_session):
    expect_status(INVALID, made(open_session).set_state, 0, qpos={0: 0.1}, match="not a MuJoCo")


def test_state_on_hopper(open_session):
    s = made(open_session, "Hopper-v5")
    expect_status(INVALID, s.set_state, 0, state={0: 0.1}, match="qpos/qvel")


def test_qpos_index_out_of_range(open_session):
    s = made(open_session, "Hopper-v5")
    expect_status(INVALID, s.set_state, 0, qpos={6: 0.1}, match="qpos index 6")


def test_qvel_not_finite(open_session):
    s = made(open_session, "Hopper-v5")
    expect_status(INVALID, s.set_state, 0, qvel={0: float("nan")}, match="not finite")


# ------------------------------------------------------------------------- resources
def test_ended_streams_free_their_envs(server, channel):
    servicer = server.servicer
    assert wait_until(lambda: servicer.active_sessions == 0)
    # half-close
    s = Session(channel)
    s.make("Hopper-v5", num_envs=4)
    assert servicer.active_envs == 4
    s.close()
    assert wait_until(lambda: servicer.active_sessions == 0 and servicer.active_envs == 0)
    # client gone (cancelled)
    s = Session(channel)
    s.make("Hopper-v5", num_envs=3)
    s.reset(seed=0)
    assert servicer.active_envs == 3
    s.cancel()
    assert wait_until(lambda: servicer.active_sessions == 0 and servicer.active_envs == 0)
    # ended by an error
    s = Session(channel)
    s.make("Hopper-v5", num_envs=2)
    expect_status(PRECONDITION, s.step_continuous, np.zeros((2, 3)))
    assert wait_until(lambda: servicer.active_sessions == 0 and servicer.active_envs == 0)
    # channel closed without a word
    ch = open_channel(server.address)
    s = Session(ch)
    s.make("CartPole-v1", num_envs=5)
    ch.close()
    assert wait_until(lambda: servicer.active_sessions == 0 and servicer.active_envs == 0)


def test_cancelled_client_sessions_leave_no_threads_behind(channel):
    """Session.cancel also ends gRPC's request-consumer thread (it waited on the queue forever:
    one thread and ~50 KiB per cancelled session in the client's process)."""
    import threading
    import time

    def cycles(n):
        for _ in range(n):
            s = Session(channel)
            s.make("CartPole-v1", num_envs=1)
            s.cancel()

    def client_threads():
        # The in-process server's Make pool grows to its size when Makes overlap (they do
        # under load: cancel does not wait for the server) and keeps its threads: not ours.
        return [t.name for t in threading.enumerate() if not t.name.startswith("envserver-")]

    cycles(2)
    time.sleep(0.2)
    before = len(client_threads())
    cycles(20)
    assert wait_until(lambda: len(client_threads()) <= before), client_threads()


def test_client_gone_during_make_frees_the_envs(server, channel):
    servicer = server.servicer
    assert wait_until(lambda: servicer.active_sessions == 0)
    s = Session(channel)
    s._requests.put(pb.EnvRequest(make=pb.Make(env_id="Walker2d-v5", num_envs=MAX_ENVS)))
    assert wait_until(lambda: servicer.active_envs == MAX_ENVS, timeout=5)
    s.cancel()
    assert wait_until(lambda: servicer.active_sessions == 0 and servicer.active_envs == 0)


def test_session_and_env_limits():
    config = ServerConfig(port=0, max_envs=8, max_sessions=2, max_total_envs=10)
    with BackgroundServer(config) as srv:
        ch = open_channel(srv.address)
        a, b = Session(ch), Session(ch)
        a.make("CartPole-v1", num_envs=8)
        expect_status(
            grpc.StatusCode.RESOURCE_EXHAUSTED, b.make, "CartPole-v1", 3, match="max-total-envs"
        )
        b = Session(ch)
        b.make("CartPole-v1", num_envs=2)
        c = Session(ch)
        expect_status(
            grpc.StatusCode.RESOURCE_EXHAUSTED, c.make, "CartPole-v1", 1, match="max-sessions"
        )
        a.close()
        assert wait_until(lambda: srv.servicer.active_sessions == 1)
        c = Session(ch)
        c.make("CartPole-v1", num_envs=8)
        b.close()
        c.close()
        assert wait_until(lambda: srv.servicer.active_envs == 0)
        ch.close()
