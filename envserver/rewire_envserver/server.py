"""The gRPC server: `rewire.v1.Env` over gymnasium vector envs, plus health and reflection.

Built on grpc.aio with one event loop. Step, Reset and SetState run inline on the loop: in
Python the cost that dominates is per message, and the asyncio server spends measurably less
CPU per message than the thread-pool server (no hand-off between a polling thread and a worker
thread per request and per response). Envs step under the GIL either way, so several
sessions would not step in parallel in one process anyway. Make (which may build hundreds of
MuJoCo models) runs on a small thread pool so that health checks and the other sessions keep
being served meanwhile.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import threading
from concurrent import futures
from dataclasses import dataclass

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio
from grpc_reflection.v1alpha import reflection

from .envs import EnvError
from .proto import ENV_SERVICE, env_pb2_grpc
from .session import DEFAULT_MAX_ENVS, EnvSession

log = logging.getLogger("rewire_envserver")

MAX_MESSAGE_BYTES = 64 * 1024 * 1024

# Keepalive: the same values on every rewire client and server (the Rust clients ping every
# 20 s and give up after 10 s without an answer). The server accepts pings down to every 5 s,
# also on a connection without calls, and does not limit pings without data.
SERVER_OPTIONS = [
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.keepalive_time_ms", 20_000),
    ("grpc.keepalive_timeout_ms", 10_000),
    ("grpc.keepalive_permit_without_calls", 1),
    ("grpc.http2.min_ping_interval_without_data_ms", 5_000),
    ("grpc.http2.max_pings_without_data", 0),
    # Two servers must not share a port silently (gRPC enables SO_REUSEPORT by default).
    ("grpc.so_reuseport", 0),
]

DEFAULT_MAX_SESSIONS = 32
DEFAULT_MAX_TOTAL_ENVS = 1024
DEFAULT_WORKERS = 2

HEALTH_SERVICE = health_pb2.DESCRIPTOR.services_by_name["Health"].full_name


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 0
    max_envs: int = DEFAULT_MAX_ENVS
    max_sessions: int = DEFAULT_MAX_SESSIONS
    max_total_envs: int = DEFAULT_MAX_TOTAL_ENVS
    workers: int = DEFAULT_WORKERS


class EnvServicer(env_pb2_grpc.EnvServicer):
    """Serves `rewire.v1.Env/Session`: one EnvSession per stream.

    Limits: `max_envs` per Make (INVALID_ARGUMENT beyond), `max_sessions` open streams and
    `max_total_envs` envs over all streams (RESOURCE_EXHAUSTED beyond).
    """

    def __init__(
        self,
        max_envs: int = DEFAULT_MAX_ENVS,
        max_sessions: int = DEFAULT_MAX_SESSIONS,
        max_total_envs: int = DEFAULT_MAX_TOTAL_ENVS,
        executor: futures.Executor | None = None,
    ) -> None:
        self.max_envs = max_envs
        self.max_sessions = max_sessions
        self.max_total_envs = max_total_envs
        self._executor = executor or futures.ThreadPoolExecutor(
            max_workers=DEFAULT_WORKERS, thread_name_prefix="envserver-make"
        )
        self._lock = threading.Lock()  # the counters are read from other threads (tests)
        self._sessions = 0
        self._envs = 0
        self.sessions_opened = 0

    @property
    def active_sessions(self) -> int:
        with self._lock:
            return self._sessions

    @property
    def active_envs(self) -> int:
        with self._lock:
            return self._envs

    def _reserve_envs(self, n: int) -> bool:
        with self._lock:
            if self._envs + n > self.max_total_envs:
                return False
            self._envs += n
            return True

    def _release_envs(self, n: int) -> None:
        with self._lock:
            self._envs -= n

    async def Session(self, request_iterator, context):  # noqa: N802 - gRPC method name
        with self._lock:
            full = self._sessions >= self.max_sessions
            if not full:
                self._sessions += 1
                self.sessions_opened += 1
        if full:
            await context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"the envserver already serves {self.max_sessions} sessions (--max-sessions)",
            )
        session = EnvSession(self.max_envs)
        reserved = 0
        making = None  # the concurrent.futures.Future of a Make in flight
        handle = session.handle
        read = context.read
        write = context.write
        eof = grpc.aio.EOF
        try:
            while True:
                request = await read()
                if request is eof:
                    break
                try:
                    if request.HasField("make"):
                        n = request.make.num_envs
                        if session.venv is None and 0 < n <= self.max_envs:
                            if not self._reserve_envs(n):
                                raise EnvError(
                                    "RESOURCE_EXHAUSTED",
                                    f"the envserver already runs {self.active_envs} envs; "
                                    f"{n} more would exceed --max-total-envs "
                                    f"{self.max_total_envs}",
                                )
                            reserved = n
                        making = self._executor.submit(handle, request)
                        try:
                            response = await asyncio.wrap_future(making)
                        except Exception:
                            if reserved and session.venv is None:  # the Make failed
                                self._release_envs(reserved)
                                reserved = 0
                            raise
                        making = None
                    else:
                        response = handle(request)
                except EnvError as exc:
                    code = getattr(grpc.StatusCode, exc.code, grpc.StatusCode.INTERNAL)
                    log.info("session %s: %s %s", session.env_id or "-", code.name, exc.message)
                    await context.abort(code, exc.message)
                except asyncio.CancelledError:
                    raise
                except Exception as exc:  # noqa: BLE001 - the env itself failed
                    log.exception("session %s: request failed", session.env_id or "-")
                    await context.abort(
                        grpc.StatusCode.INTERNAL,
                        f"{session.env_id or 'env'}: {type(exc).__name__}: {exc}",
                    )
                await write(response)
        finally:
            # Reached on EOF, on abort, and on cancellation (client gone, server stopping).
            # A Make still running in its thread closes its envs when it is done, without
            # blocking the event loop meanwhile.
            finish = functools.partial(self._finish, session, reserved)
            if making is not None and not making.done():
                log.debug("session closed during Make; its envs close when it is done")
                making.add_done_callback(lambda _future: finish())
            else:
                finish()

    def _finish(self, session: EnvSession, reserved: int) -> None:
        try:
            session.close()
        finally:
            with self._lock:
                self._sessions -= 1
                self._envs -= reserved


async def start_server(
    config: ServerConfig,
) -> tuple[grpc.aio.Server, int, EnvServicer, health_aio.HealthServicer, futures.ThreadPoolExecutor]:
    """Creates, binds and starts the server on the running loop. Returns (server, bound port,
    servicer, health servicer, executor). Raises RuntimeError if the address cannot be bound."""
    executor = futures.ThreadPoolExecutor(
        max_workers=config.workers, thread_name_prefix="envserver-make"
    )
    server = grpc.aio.server(options=SERVER_OPTIONS)
    servicer = EnvServicer(
        max_envs=config.max_envs,
        max_sessions=config.max_sessions,
        max_total_envs=config.max_total_envs,
        executor=executor,
    )
    env_pb2_grpc.add_EnvServicer_to_server(servicer, server)

    health_servicer = health_aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)

    reflection.enable_server_reflection(
        (ENV_SERVICE, HEALTH_SERVICE, reflection.SERVICE_NAME), server
    )

    address = f"{format_host(config.host)}:{config.port}"
    try:
        port = server.add_insecure_port(address)
    except RuntimeError as exc:
        executor.shutdown(wait=False)
        raise RuntimeError(f"cannot listen on {address}: {exc}") from None
    if port == 0:
        executor.shutdown(wait=False)
        raise RuntimeError(f"cannot listen on {address}")
    await server.start()
    for name in ("", ENV_SERVICE):
        await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return server, port, servicer, health_servicer, executor


async def stop_server(
    server: grpc.aio.Server,
    health_servicer: health_aio.HealthServicer,
    executor: futures.ThreadPoolExecutor,
    grace: float,
) -> None:
    """Reports NOT_SERVING, lets running calls finish for `grace` seconds, then cancels them
    (their sessions close their envs)."""
    await health_servicer.enter_graceful_shutdown()
    await server.stop(grace)
    executor.shutdown(wait=True, cancel_futures=True)


class BackgroundServer:
    """The server on its own event loop in a daemon thread (for tests and embedding).

    >>> srv = BackgroundServer(ServerConfig(port=0)).start()
    >>> srv.address  # '127.0.0.1:PORT'
    >>> srv.stop()
    """

    def __init__(self, config: ServerConfig | None = None) -> None:
        self.config = config or ServerConfig()
        self.port = 0
        self.servicer: EnvServicer | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stopped: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def address(self) -> str:
        return f"{format_host(self.config.host)}:{self.port}"

    def start(self) -> BackgroundServer:
        self._thread = threading.Thread(target=self._run, name="envserver-loop", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            raise self._error
        return self

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        try:
            server, self.port, self.servicer, health_servicer, executor = await start_server(
                self.config
            )
        except BaseException as exc:  # noqa: BLE001 - handed to start()
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        await self._stopped.wait()
        await stop_server(server, health_servicer, executor, grace=1.0)

    def stop(self) -> None:
        if self._loop is not None and self._stopped is not None:
            self._loop.call_soon_threadsafe(self._stopped.set)
        if self._thread is not None:
            self._thread.join(timeout=10)

    def __enter__(self) -> BackgroundServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def format_host(host: str) -> str:
    """`host` as it goes before ':PORT' (IPv6 literals in brackets)."""
    if ":" in host and not host.startswith("["):
        return f"[{host}]"
    return host
