"""Settings of the real envserver process: a --config file value applies, an environment
variable beats the file, a flag beats both, unknown keys and bad values are refused by name.

Each layer names its own host, 127.0.0.N (Linux routes all of 127/8 to loopback), and the
server prints the address it bound."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import grpc
import pytest

from rewire_envserver.__main__ import parse_args
from rewire_envserver.client import Session, open_channel

LISTENING = re.compile(r"^rewire-envserver listening on (\S+):(\d+)$")


def run_server(*args: str, env: dict[str, str] | None = None, cwd: Path | None = None):
    """Starts the envserver (without the test's REWIRE_* variables); (process, host, port) once
    it listens, or (process, None, None) after it exited."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("REWIRE_")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "rewire_envserver", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**base, **(env or {})},
        cwd=cwd,
    )
    match = LISTENING.match(proc.stdout.readline().rstrip("\n"))
    if not match:
        proc.wait(timeout=30)
        return proc, None, None
    return proc, match.group(1), int(match.group(2))


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def config(tmp_path):
    def write(text: str) -> Path:
        path = tmp_path / "envserver.toml"
        path.write_text(text)
        return path

    return write


def test_file_values_apply(config, tmp_path):
    path = config('host = "127.0.0.2"\nport = 0\nmax_envs = 3\n')
    proc, host, port = run_server("--config", str(path))
    try:
        assert host == "127.0.0.2", proc.stderr.read() if host is None else host
        channel = open_channel(f"{host}:{port}")
        assert Session(channel, timeout=30).make("CartPole-v1", num_envs=3).num_envs == 3
        with pytest.raises(grpc.RpcError) as info:
            Session(channel, timeout=30).make("CartPole-v1", num_envs=4)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        channel.close()
    finally:
        stop(proc)


def test_environment_beats_the_file_and_a_flag_beats_both(config):
    path = config('host = "127.0.0.2"\nport = 0\n')
    # The file found through REWIRE_ENVSERVER_CONFIG.
    proc, host, _ = run_server(env={"REWIRE_ENVSERVER_CONFIG": str(path)})
    stop(proc)
    assert host == "127.0.0.2"
    env = {"REWIRE_ENVSERVER_CONFIG": str(path), "REWIRE_ENVSERVER_HOST": "127.0.0.3"}
    proc, host, port = run_server(env=env)
    stop(proc)
    assert host == "127.0.0.3"
    assert port != 50051, "port = 0 of the file still applies"
    proc, host, _ = run_server("--host", "127.0.0.4", env=env)
    stop(proc)
    assert host == "127.0.0.4"


def test_repeatable_flag_replaces_the_files_list(config):
    path = config('port = 0\nimport = ["no_such_module_for_rewire"]\n')
    proc, host, _ = run_server("--config", str(path))
    assert host is None and proc.returncode == 2
    assert "cannot import no_such_module_for_rewire" in proc.stderr.read()
    proc, host, _ = run_server("--config", str(path), "--import", "json")
    stop(proc)
    assert host == "127.0.0.1"


@pytest.mark.parametrize(
    "text, reason",
    [
        ("bogus_key = 1\n", "unknown key `bogus_key`"),
        ("max-envs = 1\n", "(keys use `_`, not `-`: `max_envs`)"),
        ("config = 'other.toml'\n", "unknown key `config`"),
        ('port = "50051"\n', "key `port`: expected an integer"),
        ("port = 70000\n", "key `port`: not a port: 70000"),
        ("workers = 0\n", "key `workers`: must be at least 1"),
        ("host = 1\n", "key `host`: expected a string"),
        ('import = "ale_py"\n', "key `import`: expected an array of strings"),
        ("port = = 1\n", "line 1"),
    ],
)
def test_bad_files_are_refused_naming_the_key(config, text, reason):
    path = config(text)
    proc, host, _ = run_server("--config", str(path), "--port", "0")
    assert host is None, f"accepted {text!r}"
    stderr = proc.stderr.read()
    assert proc.returncode == 2
    assert reason in stderr and str(path) in stderr, stderr


def test_bad_environment_variable_is_named():
    proc, host, _ = run_server(env={"REWIRE_ENVSERVER_PORT": "not-a-port"})
    assert host is None and proc.returncode == 2
    assert "REWIRE_ENVSERVER_PORT" in proc.stderr.read()


def test_missing_file_is_named(tmp_path):
    proc, host, _ = run_server("--config", str(tmp_path / "missing.toml"))
    assert host is None and proc.returncode == 2
    assert "missing.toml" in proc.stderr.read()


def test_layers_in_process(tmp_path):
    """The same order without a process: flag > environment > file > default."""
    path = tmp_path / "s.toml"
    path.write_text('workers = 5\nmax_sessions = 7\nlog_level = "INFO"\nimport = ["a"]\n')
    args = parse_args(["--config", str(path)], environ={})
    assert (args.workers, args.max_sessions, args.log_level, args.imports) == (5, 7, "INFO", ["a"])
    assert args.max_envs == 256 and args.port == 50051  # defaults
    env = {"REWIRE_ENVSERVER_WORKERS": "6", "REWIRE_ENVSERVER_LOG": "", "REWIRE_ENVSERVER_CONFIG": "/nope"}
    args = parse_args(["--config", str(path), "--max-sessions", "8", "--import", "b"], environ=env)
    assert (args.workers, args.max_sessions, args.log_level, args.imports) == (6, 8, "INFO", ["b"])
