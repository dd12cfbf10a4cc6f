"""`python -m rewire_envserver`: serve the rewire Env service over gymnasium environments.

On start it prints exactly one line to stdout, ``rewire-envserver listening on HOST:PORT``
(with the real port when --port is 0), and flushes; logs go to stderr. SIGTERM and SIGINT stop
it with a grace period of one second.

Settings: a flag beats its environment variable (REWIRE_ENVSERVER_*), which beats the TOML file
of --config (or REWIRE_ENVSERVER_CONFIG), which beats the default. The file's keys are the long
flag names in snake_case (``max_envs = 64``, ``import = ["ale_py"]``); unknown keys are refused.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import logging
import os
import signal
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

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
CONFIG_ENV = "REWIRE_ENVSERVER_CONFIG"
# The environment variable of each setting (by config key).
ENV_VARS = {
    "host": "REWIRE_ENVSERVER_HOST",
    "port": "REWIRE_ENVSERVER_PORT",
    "max_envs": "REWIRE_ENVSERVER_MAX_ENVS",
    "max_sessions": "REWIRE_ENVSERVER_MAX_SESSIONS",
    "max_total_envs": "REWIRE_ENVSERVER_MAX_TOTAL_ENVS",
    "workers": "REWIRE_ENVSERVER_WORKERS",
    "log_level": "REWIRE_ENVSERVER_LOG",
}


class ConfigError(ValueError):
    """A bad --config file or environment variable; the message names the key or variable."""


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


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.Action]]:
    """The parser with the built-in defaults, and its options by config key (the long flag
    name in snake_case: --max-envs is max_envs)."""
    parser = argparse.ArgumentParser(
        prog="python -m rewire_envserver",
        description="Serve gymnasium environments (rewire.v1.Env, with grpc.health.v1 and "
        "server reflection). Prints 'rewire-envserver listening on HOST:PORT' once ready. "
        "Every setting comes from its flag, else its environment variable, else the --config "
        "file, else the default shown.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="TOML file of these settings; keys are the long flag names in snake_case, e.g. "
        f"max_envs = 64, import = [\"ale_py\"] (env {CONFIG_ENV})",
    )
    actions = [
        parser.add_argument(
            "--host", default="127.0.0.1", help="address to bind (env REWIRE_ENVSERVER_HOST)"
        ),
        parser.add_argument(
            "--port",
            type=_port,
            default=50051,
            help="port to bind; 0 picks a free one (env REWIRE_ENVSERVER_PORT)",
        ),
        parser.add_argument(
            "--max-envs",
            type=_positive,
            default=DEFAULT_MAX_ENVS,
            help="largest num_envs one Make may ask for (env REWIRE_ENVSERVER_MAX_ENVS)",
        ),
        parser.add_argument(
            "--max-sessions",
            type=_positive,
            default=DEFAULT_MAX_SESSIONS,
            help="concurrent Session streams; more get RESOURCE_EXHAUSTED "
            "(env REWIRE_ENVSERVER_MAX_SESSIONS)",
        ),
        parser.add_argument(
            "--max-total-envs",
            type=_positive,
            default=DEFAULT_MAX_TOTAL_ENVS,
            help="envs over all sessions; a Make beyond gets RESOURCE_EXHAUSTED "
            "(env REWIRE_ENVSERVER_MAX_TOTAL_ENVS)",
        ),
        parser.add_argument(
            "--workers",
            type=_positive,
            default=DEFAULT_WORKERS,
            help="threads that build envs (Make) and close them, off the event loop; Reset, Step "
            "and SetState run on the loop (env REWIRE_ENVSERVER_WORKERS)",
        ),
        parser.add_argument(
            "--import",
            dest="imports",
            action="append",
            default=[],
            metavar="MODULE",
            help="import MODULE at start to register its environments (repeatable; given "
            "on the command line, replaces the file's list), e.g. --import ale_py",
        ),
        parser.add_argument(
            "--log-level",
            default="WARNING",
            help="logging level on stderr (env REWIRE_ENVSERVER_LOG)",
        ),
    ]
    return parser, {a.option_strings[0][2:].replace("-", "_"): a for a in actions}


def parse_args(
    argv: list[str] | None = None, environ: dict[str, str] | None = None
) -> argparse.Namespace:
    """Flags beat environment variables, which beat the --config file, which beats the
    defaults. An empty environment variable counts as unset."""
    environ = os.environ if environ is None else environ
    parser, options = build_parser()
    # The file first (its own flag beats its variable), then the layers under the flags.
    pre = argparse.ArgumentParser(prog=parser.prog, add_help=False)
    pre.add_argument("--config")
    path = pre.parse_known_args(argv)[0].config or environ.get(CONFIG_ENV) or None
    try:
        layered = load_config(Path(path), options) if path else {}
        for key, name in ENV_VARS.items():
            if environ.get(name):
                layered[options[key].dest] = _convert(options[key], environ[name], name)
    except ConfigError as exc:
        parser.error(str(exc))
    # argparse appends a repeated flag to a list default: a list from the file applies only
    # when the command line gave none.
    lists = {d: v for d, v in layered.items() if isinstance(v, list)}
    parser.set_defaults(**{d: v for d, v in layered.items() if d not in lists})
    args = parser.parse_args(argv)
    for dest, value in lists.items():
        if not getattr(args, dest):
            setattr(args, dest, value)
    return args


def load_config(path: Path, options: dict[str, argparse.Action]) -> dict[str, object]:
    """The settings of a TOML file by argparse dest, type-checked; unknown keys are refused.
    (No setting of the envserver is a path, so none needs resolving against the file's
    folder.)"""
    try:
        with path.open("rb") as f:
            table = tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"cannot read the config file {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    out: dict[str, object] = {}
    for key, value in table.items():
        action = options.get(key)
        if action is None:
            snake = key.replace("-", "_")
            hint = f" (keys use `_`, not `-`: `{snake}`)" if snake != key and snake in options else ""
            raise ConfigError(f"{path}: unknown key `{key}`{hint} (the keys are {', '.join(options)})")
        where = f"{path}: key `{key}`"
        if isinstance(action.default, list):
            if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
                raise ConfigError(f"{where}: expected an array of strings")
        elif action.type is None:
            if not isinstance(value, str):
                raise ConfigError(f"{where}: expected a string")
        elif isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer")
        else:
            value = _convert(action, str(value), where)
        out[action.dest] = value
    return out


def _convert(action: argparse.Action, text: str, where: str) -> object:
    if action.type is None:
        return text
    try:
        return action.type(text)
    except (argparse.ArgumentTypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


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
