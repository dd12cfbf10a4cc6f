"""Health, reflection, the command line, the bench and the stub loading."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from rewire_envserver import bench
from rewire_envserver.client import Session, open_channel

PYTHON = sys.executable
LISTENING = re.compile(r"^rewire-envserver listening on (\S+):(\d+)$")


@pytest.mark.parametrize("service", ["", "rewire.v1.Env"])
def test_health_serving(channel, service):
    stub = health_pb2_grpc.HealthStub(channel)
    response = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
    assert response.status == health_pb2.HealthCheckResponse.SERVING


def test_health_unknown_service(channel):
    stub = health_pb2_grpc.HealthStub(channel)
    with pytest.raises(grpc.RpcError) as info:
        stub.Check(health_pb2.HealthCheckRequest(service="no.such.Service"), timeout=5)
    assert info.value.code() == grpc.StatusCode.NOT_FOUND


def test_reflection_lists_services(channel):
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    responses = stub.ServerReflectionInfo(
        iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5
    )
    names = {s.name for r in responses for s in r.list_services_response.service}
    assert {"rewire.v1.Env", "grpc.health.v1.Health"} <= names


def test_reflection_describes_env(channel):
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    responses = list(
        stub.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(file_containing_symbol="rewire.v1.Env")]),
            timeout=5,
        )
    )
    assert responses[0].file_descriptor_response.file_descriptor_proto


def start_cli(*args: str, env: dict | None = None) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [PYTHON, "-m", "rewire_envserver", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
    )
    line = proc.stdout.readline().rstrip("\n")
    match = LISTENING.match(line)
    if not match:
        proc.kill()
        raise AssertionError(f"unexpected first line {line!r}; stderr: {proc.stderr.read()}")
    return proc, f"{match.group(1)}:{match.group(2)}"


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_cli_serves_and_stops_on_signal(signum):
    proc, address = start_cli("--port", "0", "--host", "127.0.0.1", "--max-envs", "4")
    try:
        assert int(address.rsplit(":", 1)[1]) > 0
        ch = open_channel(address)
        s = Session(ch, timeout=30)
        spec = s.make("CartPole-v1", num_envs=4)
        assert spec.num_envs == 4
        s.reset(seed=0)
        s.step_discrete([0, 1, 0, 1])
        with pytest.raises(grpc.RpcError) as info:
            Session(ch, timeout=30).make("CartPole-v1", num_envs=5)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        # An open session does not keep the server from stopping.
        t0 = time.monotonic()
        proc.send_signal(signum)
        assert proc.wait(timeout=10) == 0
        assert time.monotonic() - t0 < 5
        ch.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_cli_env_var_defaults():
    proc, address = start_cli(env={"REWIRE_ENVSERVER_PORT": "0", "REWIRE_ENVSERVER_HOST": "127.0.0.1"})
    try:
        assert address.startswith("127.0.0.1:")
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) == 0


def test_cli_port_in_use_fails():
    proc, address = start_cli("--port", "0")
    try:
        port = address.rsplit(":", 1)[1]
        other = subprocess.run(
            [PYTHON, "-m", "rewire_envserver", "--port", port],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert other.returncode == 2
        assert "cannot listen" in other.stderr
        assert other.stdout == ""
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_cli_help_shows_defaults():
    out = subprocess.run(
        [PYTHON, "-m", "rewire_envserver", "--help"], capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 0
    assert "--max-envs" in out.stdout and "256" in out.stdout


def test_bench_prints_one_json_line(capsys):
    assert bench.main(["--env", "CartPole-v1", "--num-envs", "4", "--steps", "400", "--seed", "1"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    result = json.loads(lines[0])
    assert result["env"] == "CartPole-v1"
    assert result["num_envs"] == 4
    assert result["steps"] == 400
    assert result["sps"] > 0


def test_bench_remote(server, capsys):
    args = ["--env", "Hopper-v5", "--num-envs", "2", "--steps", "100", "--remote", server.address]
    assert bench.main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["mode"] == "remote" and result["steps"] == 100


def _python(code: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [PYTHON, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **(env or {})},
        cwd="/",
    )


def test_stubs_come_from_the_repository_proto():
    from rewire_envserver import proto

    assert proto.PROTO_ROOT == Path(__file__).resolve().parents[2] / "proto"
    assert proto.ENV_SERVICE == "rewire.v1.Env"
    pkg = Path(proto.__file__).parent
    assert not list(pkg.rglob("*_pb2*.py")), "no generated code next to the package"


def test_proto_dir_from_environment(tmp_path):
    from rewire_envserver import proto

    target = tmp_path / "rewire" / "v1"
    target.mkdir(parents=True)
    (target / "env.proto").write_text((proto.PROTO_ROOT / proto.ENV_PROTO).read_text())
    out = _python(
        "from rewire_envserver import proto; print(proto.PROTO_ROOT)",
        env={"REWIRE_PROTO_DIR": str(tmp_path)},
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(tmp_path.resolve())
    out = _python("import rewire_envserver.proto", env={"REWIRE_PROTO_DIR": str(tmp_path / "no")})
    assert out.returncode != 0 and "REWIRE_PROTO_DIR" in out.stderr


def test_protoc_fallback():
    code = (
        "import grpc\n"
        "def broken(path): raise NotImplementedError\n"
        "grpc.protos_and_services = broken\n"
        "from rewire_envserver.proto import env_pb2, env_pb2_grpc\n"
        "import os\n"
        "assert env_pb2.Tensor(shape=[2]).shape == [2]\n"
        "assert hasattr(env_pb2_grpc, 'EnvStub')\n"
        "assert not os.path.exists(os.path.dirname(env_pb2.__file__))\n"
        "print('ok')\n"
    )
    out = _python(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
