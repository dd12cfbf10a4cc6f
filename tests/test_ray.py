"""`rewire run --ray` against a real Ray cluster of two nodes on this machine (`make ray-test`).

The cluster: a head (`ray start --head`) and a worker node (`ray start --address …`), each
with one CPU, its own temp dir and its own ports, each started in a session of its own so that
the test can kill a node's processes (raylet, agents, workers and the runs they execute) as one
process group. `ray stop` is not used: it stops every Ray process of the machine, not only this
test's.

A CartPole mini-sweep of four runs (none, target, bilevel ε=0.5 and ε=4 of one seed) runs on
the local backend, then on the cluster; then again on the cluster while the worker node is
killed mid-run, which Ray must rerun on the head. Each Ray sweep's results.json must equal the
local one in every field but the wall times. Afterwards no process the test started is left.

Needs `make venv-ray build`; skipped without Ray or the release binaries.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")

REPO = Path(__file__).resolve().parents[1]
REWIRE = REPO / "target" / "release" / "rewire"
RAY = Path(sys.executable).parent / "ray"
# The runs of the mini-sweep.
RUNS = ("none", "target", "bilevel-eps0.5", "bilevel-eps4")
SEED = 7

pytestmark = pytest.mark.skipif(not REWIRE.exists(), reason="no release build (make build)")


def small_config(directory: Path) -> Path:
    """configs/cartpole.toml shrunk as crates/rewire/tests/run.rs does, to the four RUNS."""
    text = (REPO / "configs" / "cartpole.toml").read_text()
    for old, new in [
        ("train_steps = 50000", "train_steps = 30000"),
        ("seeds = [1, 2, 3, 4, 5]", f"seeds = [{SEED}]"),
        ("eps = [0.01, 0.1, 0.25, 0.5, 2.0, 4.0]", "eps = [0.5, 4.0]"),
        ('methods = ["bilevel", "neighbourhood", "minmax", "random"]', 'methods = ["bilevel"]'),
        ("hidden = [256, 256]", "hidden = [32, 32]\nlearning_starts = 500"),
        ("episodes = 20", "episodes = 3"),
    ]:
        assert old in text, f"configs/cartpole.toml has no {old!r}"
        text = text.replace(old, new)
    path = directory / "small.toml"
    path.write_text(text)
    return path


# Every port handed to a Ray flag in this test run: a port that is free now but handed out
# already (a worker range's, a flag's not yet bound) must not be handed out twice (ray start
# refuses a dashboard agent port inside the worker range).
ALLOCATED: set[int] = set()


def free_ports(n: int) -> list[int]:
    """n ports free right now and not handed out before (held open together, so distinct)."""
    while True:
        sockets = [socket.socket() for _ in range(n)]
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        ports = [s.getsockname()[1] for s in sockets]
        for s in sockets:
            s.close()
        if not ALLOCATED.intersection(ports):
            ALLOCATED.update(ports)
            return ports


def worker_port_range() -> tuple[int, int]:
    """A range of 40 ports of which none listens now or was handed out, for a node's Ray workers."""
    while True:
        low = secrets.randbelow(20000) + 30000
        ports = range(low, low + 40)
        if ALLOCATED.intersection(ports):
            continue
        try:
            held = []
            for port in ports:
                s = socket.socket()
                held.append(s)
                s.bind(("127.0.0.1", port))
        except OSError:
            continue
        finally:
            for s in held:
                s.close()
        ALLOCATED.update(ports)
        return low, low + 39


def node_ports() -> list[str]:
    names = [
        "--node-manager-port",
        "--object-manager-port",
        "--metrics-export-port",
        "--dashboard-agent-listen-port",
        "--dashboard-agent-grpc-port",
        "--runtime-env-agent-port",
    ]
    low, high = worker_port_range()
    flags = [f"{name}={port}" for name, port in zip(names, free_ports(len(names)))]
    return flags + [f"--min-worker-port={low}", f"--max-worker-port={high}"]


def processes() -> list[tuple[int, int, str]]:
    """(pid, session, command line) of every live (not zombie) process but this one."""
    found = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            stat = (proc / "stat").read_text()
            args = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        # pid (comm) state ppid pgrp session …; comm may hold spaces and parentheses.
        fields = stat[stat.rindex(")") + 2 :].split()
        pid = int(proc.name)
        if fields[0] != "Z" and pid != os.getpid():
            line = " ".join(a.decode(errors="replace") for a in args).strip()
            found.append((pid, int(fields[3]), line or stat[: stat.rindex(")") + 1]))
    return found


def sessions_alive(sids: set[int]) -> list[str]:
    """The live processes of the sessions `sids`."""
    return [f"{pid} {line[:200]}" for pid, sid, line in processes() if sid in sids]


def processes_mentioning(needle: str) -> list[str]:
    """Live processes whose command line contains `needle` (this test's temp dir)."""
    return [f"{pid} {line[:200]}" for pid, _, line in processes() if needle in line]


class Cluster:
    """A head and a worker node on this machine; `stop` ends every process of both."""

    def __init__(self, root: Path):
        self.root = root
        self.env = {
            **os.environ,
            # Ray's token authentication: every node and driver presents the same token.
            "RAY_AUTH_TOKEN": secrets.token_hex(32),
            "RAY_USAGE_STATS_ENABLED": "0",
        }
        self.sessions: dict[str, int] = {}
        self.orphans: list[str] = []
        (gcs, client, dashboard) = free_ports(3)
        self.address = f"127.0.0.1:{gcs}"
        self.start(
            "head",
            [
                "--head",
                f"--port={gcs}",
                f"--ray-client-server-port={client}",
                f"--dashboard-port={dashboard}",
                "--include-dashboard=false",
            ],
        )
        self.start("worker", [f"--address={self.address}"])
        self.wait_for_nodes(2)

    def start(self, name: str, args: list[str]) -> None:
        temp_dir = self.root / f"ray-{name}"
        temp_dir.mkdir()
        # Its own session: the daemons `ray start` leaves behind keep its process group.
        proc = subprocess.run(
            [str(RAY), "start", "--num-cpus=1", f"--temp-dir={temp_dir}", *node_ports(), *args],
            env=self.env,
            capture_output=True,
            text=True,
            start_new_session=True,
            timeout=120,
        )
        assert proc.returncode == 0, f"ray start ({name}) failed:\n{proc.stdout}\n{proc.stderr}"
        self.sessions[name] = session_of_raylet(temp_dir)

    def wait_for_nodes(self, n: int, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            status = subprocess.run(
                [str(RAY), "status", f"--address={self.address}"],
                env=self.env,
                capture_output=True,
                text=True,
            )
            if len(re.findall(r"^\s*1 node_", status.stdout, re.MULTILINE)) >= n:
                return
            time.sleep(1)
        raise AssertionError(f"the cluster did not reach {n} nodes:\n{status.stdout}")

    def kill(self, name: str) -> None:
        """SIGKILL to the node's raylet process group (raylet, agents, log monitor); its Ray
        workers, each in a process group of its own, then end by themselves, and so must the
        runs they execute."""
        os.killpg(self.sessions[name], signal.SIGKILL)

    def stop(self) -> None:
        """Ends every process of both nodes' sessions: SIGTERM, then SIGKILL."""
        sids = set(self.sessions.values())
        for sig, wait in ((signal.SIGTERM, 20.0), (signal.SIGKILL, 10.0)):
            for pid, sid, _ in processes():
                if sid in sids:
                    try:
                        os.kill(pid, sig)
                    except ProcessLookupError:
                        pass
            deadline = time.monotonic() + wait
            while sessions_alive(set(self.sessions.values())) and time.monotonic() < deadline:
                time.sleep(0.5)


def session_of_raylet(temp_dir: Path) -> int:
    """The session of the raylet whose temp dir is `temp_dir`."""
    for _, sid, line in processes():
        if "raylet/raylet" in line and str(temp_dir) in line:
            return sid
    raise AssertionError(f"no raylet runs with temp dir {temp_dir}")


@pytest.fixture(scope="module")
def workdir():
    root = Path(tempfile.mkdtemp(prefix="rewire-ray-test-"))
    yield root
    shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster(workdir):
    cluster = Cluster(workdir)
    yield cluster
    cluster.stop()
    # (c) Nothing this test started is left: no process of the nodes' sessions, none with the
    # test's temp dir on its command line (drivers, runs, envservers, proxies, learners).
    assert sessions_alive(set(cluster.sessions.values())) == []
    assert processes_mentioning(str(workdir)) == []
    # The drivers (python -m rewire_ray --address ADDRESS) went with their `rewire run`s.
    assert processes_mentioning(cluster.address) == []
    assert cluster.orphans == [], "a killed node's runs left processes behind"


def rewire_run(config: Path, out: Path, *extra: str, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen(
        [str(REWIRE), "run", str(config), f"--out={out}", *extra],
        env={**env, "REWIRE_PYTHON": sys.executable, "RAYON_NUM_THREADS": "1"},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(proc: subprocess.Popen, timeout: float = 600) -> str:
    stdout, stderr = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"rewire run failed:\n{stderr}"
    return stderr


def deterministic(out: Path) -> dict:
    """results.json without what differs between identical runs: wall times."""
    results = json.loads((out / "results.json").read_text())
    for row in results["runs"]:
        row.pop("wall_s")
    return results


@pytest.fixture(scope="module")
def local_results(workdir):
    out = workdir / "local"
    started = time.monotonic()
    finish(rewire_run(small_config(workdir), out, "--jobs=2", env=dict(os.environ)))
    print(f"\nlocal backend, --jobs 2: {time.monotonic() - started:.0f} s")
    return deterministic(out)


def test_sweep_on_ray_equals_local(workdir, cluster, local_results):
    out = workdir / "ray"
    config = small_config(workdir)
    started = time.monotonic()
    log = finish(rewire_run(config, out, f"--ray={cluster.address}", env=cluster.env))
    print(f"Ray backend, two nodes: {time.monotonic() - started:.0f} s")
    assert deterministic(out) == local_results
    assert "4/4 runs" in log, log
    for run in RUNS:
        assert (out / f"seed-{SEED}" / run / "record.json").exists()

    # A rerun finds every run finished and submits none.
    log = finish(rewire_run(config, out, f"--ray={cluster.address}", env=cluster.env))
    assert "4 runs already finished" in log, log
    assert deterministic(out) == local_results


def test_worker_node_killed_mid_run(workdir, cluster, local_results):
    out = workdir / "ray-kill"
    started = time.monotonic()
    proc = rewire_run(small_config(workdir), out, f"--ray={cluster.address}", env=cluster.env)
    # Wait until a run's learner has trained on the worker node for a while, then kill the node.
    worker = cluster.sessions["worker"]
    killed = None
    deadline = time.monotonic() + 300
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        on_worker = [line for _, sid, line in processes() if sid == worker]
        if any("rewire-learner train" in line for line in on_worker):
            time.sleep(3)
            runs = [line for _, sid, line in processes() if sid == worker and " run-one " in line]
            cluster.kill("worker")
            killed = re.search(r"--out=(\S+) --seed=(\d+) --method=(\S+)( --eps=(\S+))?", runs[0])
        time.sleep(0.2)
    assert killed is not None, "no run was training on the worker node"
    log = finish(proc)
    # The killed node's runs stopped their envservers and proxies: no process of its session
    # is left (the head's stop would hide any).
    cluster.orphans = sessions_alive({worker})
    run = killed.group(3) + (f"-eps{killed.group(5)}" if killed.group(5) else "")
    print(f"Ray backend, worker killed during {run}: {time.monotonic() - started:.0f} s")
    # Ray ran it again, on the head: it has its record, and the sweep its results.
    assert (out / f"seed-{SEED}" / run / "record.json").exists()
    assert deterministic(out) == local_results
    assert "FAILED" not in log, log
