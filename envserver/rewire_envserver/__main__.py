"""`python -m rewire_envserver`: serve the rewire Env service over gymnasium environments.

On start it prints exactly one line to stdout, ``rewire-envserver listening on HOST:PORT``
(with the real port when --port is 0), and flushes; logs go to stderr. SIGTERM and SIGINT stop
it with a grace period of one second.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import logging
import os
import signal
import sys

from .server import (
    DEFAULT_MAX_SESSIONS,
    DEFAULT_MAX_TOTAL_ENVS,
    DEFAULT_WORKERS,
    ServerConfig,
    format_host,
    start_server,
    stop_server,
)
from .session import DEFAULT_MAX_ENVS

GRACE_SECONDS = 1.0


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise SystemExit(f"rewire-envserver: {name}={value!r} is not an integer") from None


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _port(text: str) -> int:
    value = int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"not a port: {value}")
    return value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m rewire_envserver",
        description="Serve gymnasium environments (rewire.v1.Env, with grpc.health.v1 and "
        "server reflection). Prints 'rewire-envserver listening on HOST:PORT' once ready.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--host",
        default=os.environ.get("REWIRE_ENVSERVER_HOST", "127.0.0.1"),
        help="address to bind (env REWIRE_ENVSERVER_HOST)",
    )
    parser.add_argument(
        "--port",
        type=_port,
        default=_env_int("REWIRE_ENVSERVER_PORT", 50051),
        help="port to bind; 0 picks a free one (env REWIRE_ENVSERVER_PORT)",
    )
    parser.add_argument(
        "--max-envs",
        type=_positive,
        default=_env_int("REWIRE_ENVSERVER_MAX_ENVS", DEFAULT_MAX_ENVS),
        help="largest num_envs one Make may ask for (env REWIRE_ENVSERVER_MAX_ENVS)",
    )
    parser.add_argument(
        "--max-sessions",
        type=_positive,
        default=_env_int("REWIRE_ENVSERVER_MAX_SESSIONS", DEFAULT_MAX_SESSIONS),
        help="concurrent Session streams; more get RESOURCE_EXHAUSTED "
        "(env REWIRE_ENVSERVER_MAX_SESSIONS)",
    )
    parser.add_argument(
        "--max-total-envs",
        type=_positive,
        default=_env_int("REWIRE_ENVSERVER_MAX_TOTAL_ENVS", DEFAULT_MAX_TOTAL_ENVS),
        help="envs over all sessions; a Make beyond gets RESOURCE_EXHAUSTED "
        "(env REWIRE_ENVSERVER_MAX_TOTAL_ENVS)",
    )
    parser.add_argument(
        "--workers",
        type=_positive,
        default=_env_int("REWIRE_ENVSERVER_WORKERS", DEFAULT_WORKERS),
        help="threads that build envs (Make) and close them, off the event loop; Reset, Step "
        "and SetState run on the loop (env REWIRE_ENVSERVER_WORKERS)",
    )
    parser.add_argument(
        "--import",
        dest="imports",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE at start to register its environments (repeatable), "
        "e.g. --import ale_py",
    )
    parser.add_argument(
        "--log-level",
        default=os.environ.get("REWIRE_ENVSERVER_LOG", "WARNING"),
        help="logging level on stderr (env REWIRE_ENVSERVER_LOG)",
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(),
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    for module in args.imports:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            print(f"rewire-envserver: cannot import {module}: {exc}", file=sys.stderr)
            return 2

    config = ServerConfig(
        host=args.host,
        port=args.port,
        max_envs=args.max_envs,
        max_sessions=args.max_sessions,
        max_total_envs=args.max_total_envs,
        workers=args.workers,
    )
    return asyncio.run(_serve(config))


async def _serve(config: ServerConfig) -> int:
    try:
        server, port, _servicer, health_servicer, executor = await start_server(config)
    except (RuntimeError, ValueError) as exc:
        print(f"rewire-envserver: {exc}", file=sys.stderr)
        return 2
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)
    print(f"rewire-envserver listening on {format_host(config.host)}:{port}", flush=True)
    await stop.wait()
    logging.getLogger("rewire_envserver").info("stopping (grace %.1f s)", GRACE_SECONDS)
    await stop_server(server, health_servicer, executor, GRACE_SECONDS)
    return 0


if __name__ == "__main__":
    sys.exit(main())
