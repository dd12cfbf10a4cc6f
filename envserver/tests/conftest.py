"""Fixtures: a real envserver (grpc.aio, on a free loopback port, in a background thread) and
real gRPC clients."""

from __future__ import annotations

import time
from collections.abc import Iterator

import grpc
import pytest

from rewire_envserver.client import Session, open_channel
from rewire_envserver.server import BackgroundServer, ServerConfig

MAX_ENVS = 16


@pytest.fixture(scope="session")
def server() -> Iterator[BackgroundServer]:
    srv = BackgroundServer(ServerConfig(host="127.0.0.1", port=0, max_envs=MAX_ENVS)).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="session")
def channel(server) -> Iterator[grpc.Channel]:
    ch = open_channel(server.address)
    grpc.channel_ready_future(ch).result(timeout=10)
    yield ch
    ch.close()


@pytest.fixture
def open_session(channel):
    """Factory of sessions on the shared channel; all are cancelled at the end of the test."""
    sessions: list[Session] = []

    def factory() -> Session:
        s = Session(channel, timeout=60)
        sessions.append(s)
        return s

    yield factory
    for s in sessions:
        s.cancel()


def wait_until(predicate, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()
