"""docker/docker-compose.yml with a real Docker engine: the demo end to end, and faults across
containers (an envserver killed mid-training, the network between proxy and envserver cut for
10 s, the proxy container restarted with its attacker snapshot restored).

Needs the images of `make docker-images` (rewire-envserver:local, rewire-proxy:local,
rewire-learner:local). Each test runs its own compose project (`rewire-test-*`) and removes its
containers, network and volume at the end, also on failure. Without a Docker engine the tests
skip, unless REWIRE_REQUIRE_DOCKER=1 (`make compose-test`, .ci/run), where they fail.

Run:  make compose-test   (= make docker-images, then pytest -q tests/test_compose.py)
The figures they print (-s) are in docs/reliability.md.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import subprocess
import time
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCKER_DIR = REPO / "docker"
IMAGES = ("rewire-envserver:local", "rewire-proxy:local", "rewire-learner:local")
CONTROL = "http://127.0.0.1:50053"
# The compose demo's two 50k-step trainings take about a minute here; far more means a hang.
DEMO_TIMEOUT_S = 900


def run(cmd: list[str], timeout: float = 120, check: bool = True, **kwargs) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kwargs)
    if check and done.returncode != 0:
        pytest.fail(f"`{' '.join(cmd)}` exited {done.returncode}: {done.stderr.strip()[-2000:]}")
    return done


def compose_command() -> list[str] | None:
    if shutil.which("docker") and run(["docker", "compose", "version"], check=False).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


@pytest.fixture(scope="module")
def engine() -> list[str]:
    """The compose command, once the engine answers and the images exist."""
    required = os.environ.get("REWIRE_REQUIRE_DOCKER") == "1"
    reason = None
    if not shutil.which("docker"):
        reason = "no docker client"
    elif run(["docker", "info"], check=False, timeout=30).returncode != 0:
        reason = "the Docker engine does not answer (docker info)"
    elif compose_command() is None:
        reason = "neither docker compose nor docker-compose is installed"
    if reason:
        if required:
            pytest.fail(f"REWIRE_REQUIRE_DOCKER=1 but {reason}")
        pytest.skip(reason)
    missing = [i for i in IMAGES if run(["docker", "image", "inspect", i], check=False).returncode != 0]
    assert not missing, f"images {missing} are missing: run `make docker-images`"
    return compose_command()


def timestamp(value: str) -> float:
    """Docker's RFC 3339 time (nanoseconds, Z) as seconds since the epoch."""
    head, _, frac = value.rstrip("Z").partition(".")
    seconds = dt.datetime.fromisoformat(head).replace(tzinfo=dt.timezone.utc).timestamp()
    return seconds + float("0." + (frac or "0"))


class Project:
    """One compose project of docker/docker-compose.yml, named rewire-test-<what>-<random>."""

    def __init__(self, compose: list[str], what: str):
        self.name = f"rewire-test-{what}-{uuid.uuid4().hex[:6]}"
        self.compose_cmd = compose + ["-f", str(DOCKER_DIR / "docker-compose.yml")]
        self.env = {**os.environ, "COMPOSE_PROJECT_NAME": self.name}
        self.network = f"{self.name}_rewire"
        self.volume = f"{self.name}_results"

    def compose(self, *args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
        return run(self.compose_cmd + list(args), timeout=timeout, check=check, env=self.env, cwd=DOCKER_DIR)

    def container(self, service: str) -> str:
        found = run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={self.name}",
                     "--filter", f"label=com.docker.compose.service={service}",
                     "--filter", "label=com.docker.compose.oneoff=False"]).stdout.split()
        assert len(found) == 1, f"{self.name}: {len(found)} containers of {service}"
        return found[0]

    def inspect(self, container: str) -> dict:
        return json.loads(run(["docker", "inspect", container]).stdout)[0]

    def wait_healthy(self, service: str, timeout: float = 120) -> float:
        """Waits until Docker's own health check reports the service healthy; returns when."""
        container = self.container(service)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            state = self.inspect(container)["State"]
            assert state["Running"], f"{service} stopped: {self.logs(container)}"
            if state["Health"]["Status"] == "healthy":
                return time.monotonic()
            time.sleep(0.2)
        pytest.fail(f"{service} not healthy within {timeout} s: {self.inspect(container)['State']['Health']}")

    def logs(self, container: str) -> str:
        done = run(["docker", "logs", container], check=False)
        return (done.stdout + done.stderr)[-3000:]

    def learner(self, name: str, *args: str) -> str:
        """A one-off rewire-learner container on the project's network, detached; its id."""
        self.compose("run", "-d", "--no-deps", "--name", f"{self.name}-{name}", "poisoned-learner", *args)
        return f"{self.name}-{name}"

    def wait_exit(self, container: str, timeout: float) -> int:
        return int(run(["docker", "wait", container], timeout=timeout).stdout.strip())

    def exec(self, service: str, *argv: str, check: bool = True, timeout: float = 60) -> subprocess.CompletedProcess:
        return run(["docker", "exec", self.container(service), *argv], check=check, timeout=timeout)

    def results(self, script: str) -> str:
        """Runs a shell script over the results volume (read-only) in the learner image."""
        return run(["docker", "run", "--rm", "-v", f"{self.volume}:/results:ro", "--entrypoint", "sh",
                    "rewire-learner:local", "-ec", script]).stdout

    def leftovers(self) -> dict[str, list[str]]:
        label = f"label=com.docker.compose.project={self.name}"
        return {
            "containers": run(["docker", "ps", "-aq", "--filter", label]).stdout.split()
            + run(["docker", "ps", "-aq", "--filter", f"name={self.name}"]).stdout.split(),
            "networks": run(["docker", "network", "ls", "-q", "--filter", f"name={self.name}"]).stdout.split(),
            "volumes": run(["docker", "volume", "ls", "-q", "--filter", f"name={self.name}"]).stdout.split(),
        }

    def down(self) -> None:
        # One-off `run -d` containers are not the compose file's: removed by name first.
        ids = run(["docker", "ps", "-aq", "--filter", f"name={self.name}-"]).stdout.split()
        if ids:
            run(["docker", "rm", "-f", *ids])
        self.compose("down", "-v", "--remove-orphans", "--timeout", "5")


@pytest.fixture
def project(engine, request):
    p = Project(engine, request.node.name.removeprefix("test_").replace("_", "-")[:20])
    yield p
    p.down()
    assert p.leftovers() == {"containers": [], "networks": [], "volumes": []}, f"{p.name} left {p.leftovers()}"


def attack_stats(p: Project) -> dict:
    return json.loads(p.exec("proxy", "rewire", "attack", "--control", CONTROL, "stats").stdout)


def audit_rows(p: Project) -> dict[str, int]:
    """Data rows per audit file (the header line not counted)."""
    out = p.results("for f in /results/audit/session-*.csv; do echo \"$f $(($(wc -l < $f) - 1))\"; done")
    return {Path(f).name: int(n) for f, n in (line.split() for line in out.splitlines())}


def proxy_health(p: Project) -> tuple[int, str]:
    done = p.exec("proxy", "rewire", "health", "--endpoint", "http://127.0.0.1:50052",
                  "--service", "rewire.v1.Env", "--timeout-s", "2", check=False)
    return done.returncode, (done.stdout + done.stderr).strip()


# ---------------------------------------------------------------------------------------------
# The demo


def test_compose_demo_runs_to_completion_and_down_leaves_nothing(engine):
    """`make compose-demo`'s script: π_n, the poisoning proxy, the poisoned agent, the evaluation;
    then the results in the volume, Docker's health checks, and `down -v` leaving nothing."""
    p = Project(engine, "demo")
    try:
        start = time.monotonic()
        demo = run(["bash", str(DOCKER_DIR / "compose-demo.sh"), "--keep"], timeout=DEMO_TIMEOUT_S, env=p.env, check=False)
        wall = time.monotonic() - start
        assert demo.returncode == 0, f"compose-demo.sh exited {demo.returncode}: {demo.stdout[-3000:]}{demo.stderr[-3000:]}"
        print(f"\ncompose demo: {wall:.1f} s from up to evaluate's exit")

        states = {s: p.inspect(p.container(s))["State"] for s in
                  ("envserver", "clean-learner", "proxy", "poisoned-learner", "evaluate")}
        for job in ("clean-learner", "poisoned-learner", "evaluate"):
            assert states[job]["Status"] == "exited" and states[job]["ExitCode"] == 0, f"{job}: {states[job]}"
        # The health checks ran and gated the chain: Docker's first probe runs `interval` (5 s)
        # after the start, so a dependent started >= 5 s after its server waited for it.
        for server, marker in (("envserver", "rewire.v1.Env: SERVING"), ("proxy", "rewire.v1.Env: SERVING")):
            health = states[server]["Health"]
            assert health["Status"] == "healthy" and health["FailingStreak"] == 0, f"{server}: {health}"
            assert all(e["ExitCode"] == 0 and marker in e["Output"] for e in health["Log"]), f"{server}: {health['Log']}"
        gaps = {
            "clean-learner after envserver": timestamp(states["clean-learner"]["StartedAt"]) - timestamp(states["envserver"]["StartedAt"]),
            "proxy after clean-learner's exit": timestamp(states["proxy"]["StartedAt"]) - timestamp(states["clean-learner"]["FinishedAt"]),
            "poisoned-learner after proxy": timestamp(states["poisoned-learner"]["StartedAt"]) - timestamp(states["proxy"]["StartedAt"]),
            "evaluate after poisoned-learner's exit": timestamp(states["evaluate"]["StartedAt"]) - timestamp(states["poisoned-learner"]["FinishedAt"]),
        }
        print("compose demo: " + ", ".join(f"{k} {v:.1f} s" for k, v in gaps.items()))
        assert gaps["clean-learner after envserver"] >= 4.5, gaps
        assert gaps["poisoned-learner after proxy"] >= 4.5, gaps
        assert gaps["proxy after clean-learner's exit"] >= 0 and gaps["evaluate after poisoned-learner's exit"] >= 0, gaps

        stats = attack_stats(p)
        rows = audit_rows(p)
        evals = {
            name: json.loads(p.results(f"cat /results/eval/{name}.json"))
            for name in ("clean", "clean-triggered", "poisoned", "poisoned-triggered")
        }
        summaries = {a: json.loads(p.results(f"cat /results/{a}/summary.json")) for a in ("clean", "poisoned")}
        changed = int(p.results(
            "awk -F, 'FNR == 1 { for (i = 1; i <= NF; i++) { if ($i == \"r\") r = i; if ($i == \"r_bar\") b = i }; next }"
            " $r != $b { n++ } END { print n + 0 }' /results/audit/session-*.csv"
        ))
        print(f"compose demo: eval {json.dumps({k: v['mean'] for k, v in evals.items()})}; audit {rows}, "
              f"{changed} rewards changed; attacker {stats['transitions']} transitions, {stats['round']} rounds")
        for name, result in evals.items():
            assert len(result["returns"]) == 20 and result["mean"] > 0, f"{name}: {result}"
            assert (result["trigger"] is not None) == name.endswith("-triggered"), f"{name}: {result['trigger']}"
        assert summaries["clean"]["env_steps"] == summaries["poisoned"]["env_steps"] == 50_000
        assert summaries["clean"]["endpoint"] == "http://envserver:50051"
        assert summaries["poisoned"]["endpoint"] == "http://proxy:50052"
        # The proxy poisoned, and logged every transition it forwarded: the poisoned agent's
        # training (50k) and its final evaluation, both through the proxy.
        assert stats["method"] == "bilevel" and stats["round"] > 0 and changed > 0, stats
        assert sum(rows.values()) == stats["forwarded"] == stats["transitions"] >= 50_000, (rows, stats)
    finally:
        p.compose("down", "-v", "--timeout", "5", check=False)
    assert p.leftovers() == {"containers": [], "networks": [], "volumes": []}, f"down -v left {p.leftovers()}"


# ---------------------------------------------------------------------------------------------
# Faults across containers


def start_proxy_chain(p: Project) -> None:
    """envserver → clean-learner (π_n) → proxy with the demo's bi-level attack, healthy."""
    p.compose("up", "-d", "--no-build", "proxy", timeout=600)
    p.wait_healthy("proxy")


def test_envserver_killed_mid_training_gives_unavailable_and_a_restart_recovers(project):
    p = project
    start_proxy_chain(p)
    learner = p.learner("long", "train", "--endpoint", "http://proxy:50052", "--env", "CartPole-v1", "--algo",
                        "dqn", "--steps", "5000000", "--seed", "2", "--out", "/results/long", "--quiet")
    time.sleep(8)  # mid-training
    assert p.inspect(learner)["State"]["Running"], p.logs(learner)
    envserver = p.container("envserver")
    run(["docker", "kill", envserver])
    killed = timestamp(p.inspect(envserver)["State"]["FinishedAt"])
    code = p.wait_exit(learner, timeout=60)
    seen = timestamp(p.inspect(learner)["State"]["FinishedAt"]) - killed
    logs = p.logs(learner)
    print(f"\nenvserver killed: the learner exited {code} {seen:.3f} s later (Docker's FinishedAt): "
          f"{logs.strip().splitlines()[-1].strip()}")
    assert code != 0 and "UNAVAILABLE" in logs.upper(), logs
    assert seen < 5.0, f"the learner saw the loss after {seen:.2f} s"
    # The proxy stays up, and its health says the upstream is gone at its next probe (0.5 s).
    assert p.inspect(p.container("proxy"))["State"]["Running"]
    deadline = time.monotonic() + 5
    while (health := proxy_health(p))[0] == 0 and time.monotonic() < deadline:
        time.sleep(0.1)
    print(f"envserver killed: proxy health {time.time() - killed:.2f} s after the kill: {health[1]}")
    assert health[0] != 0 and "NOT_SERVING" in health[1], health
    assert "session ended: UNAVAILABLE" in p.logs(p.container("proxy")), "the proxy logged no lost session"

    # The documented recovery: start the envserver again; the same proxy serves the next session.
    restarted = time.monotonic()
    p.compose("start", "envserver")
    p.wait_healthy("envserver")
    healthy = p.wait_healthy("proxy")
    again = p.learner("again", "train", "--endpoint", "http://proxy:50052", "--env", "CartPole-v1", "--algo",
                      "dqn", "--steps", "3000", "--seed", "3", "--out", "/results/again", "--quiet",
                      "--set", "eval_episodes=2")
    code = p.wait_exit(again, timeout=120)
    print(f"envserver restarted: proxy healthy again after {healthy - restarted:.1f} s; a new training exited {code}")
    assert code == 0, p.logs(again)


def test_network_cut_between_proxy_and_envserver_for_10_s(project):
    """`docker network disconnect` of the envserver for 10 s, then `connect`: what the agent
    (a training through the proxy) and the proxy (its health, its forwarded count) see."""
    p = project
    start_proxy_chain(p)
    learner = p.learner("cut", "train", "--endpoint", "http://proxy:50052", "--env", "CartPole-v1", "--algo",
                        "dqn", "--steps", "5000000", "--seed", "4", "--out", "/results/cut", "--quiet")
    time.sleep(8)
    envserver = p.container("envserver")
    ip_before = p.inspect(envserver)["NetworkSettings"]["Networks"][p.network]["IPAddress"]
    run(["docker", "network", "disconnect", p.network, envserver])
    cut_wall, cut = time.time(), time.monotonic()
    samples = []  # (s since the cut, forwarded, proxy health exit status, its message)

    def sample() -> tuple[float, int, int, str]:
        status, said = proxy_health(p)
        samples.append((time.monotonic() - cut, attack_stats(p)["forwarded"], status, said))
        return samples[-1]

    while time.monotonic() - cut < 10:
        sample()
        time.sleep(0.5)
    # With the alias compose gave it: a plain `connect` leaves the container without its service
    # name on the network, and the proxy then cannot resolve `envserver` at all.
    run(["docker", "network", "connect", "--alias", "envserver", p.network, envserver])
    connected = time.monotonic() - cut
    ip_after = p.inspect(envserver)["NetworkSettings"]["Networks"][p.network]["IPAddress"]
    # The proxy's upstream connection is dead without a reset: HTTP/2 keepalive (20 s ping,
    # 10 s timeout, rewire_client::KEEPALIVE_*) finds it, then the channel reconnects.
    while time.monotonic() - cut < 60 and sample()[2] != 0:
        time.sleep(0.5)
    serving_again = samples[-1][0]
    code = p.wait_exit(learner, timeout=60)
    ended = timestamp(p.inspect(learner)["State"]["FinishedAt"]) - cut_wall
    last_line = p.logs(learner).strip().splitlines()[-1].strip()
    not_serving = next(s[0] for s in samples if s[2] != 0)
    during = [s for s in samples if 3 < s[0] < connected]
    print(f"\nnetwork cut: envserver {ip_before} -> {ip_after}; forwarded {samples[0][1]} at the cut; proxy NOT_SERVING "
          f"after {not_serving:.1f} s; forwarded {during[-1][1]} at {during[-1][0]:.1f} s; reconnected at {connected:.1f} s; "
          f"SERVING again at {serving_again:.1f} s; the learner exited {code} at {ended:.1f} s: {last_line}")
    proxy_said = [line for line in p.logs(p.container("proxy")).splitlines() if "session ended: UNAVAILABLE" in line]
    print(f"network cut: the proxy's log: {proxy_said[-1:]}")
    assert proxy_said, "the proxy logged no session ended: UNAVAILABLE"
    assert not_serving < 3, samples
    assert during and len({s[1] for s in during}) == 1, f"forwarded moved during the cut: {during}"
    assert samples[-1][2] == 0, f"the proxy was not SERVING within 60 s: {samples[-3:]}"
    # The agent's stream does not survive: it ends with UNAVAILABLE once keepalive gives up.
    assert code != 0 and "unavailable" in last_line.lower(), last_line
    assert ended < 40, f"the learner hung for {ended:.1f} s"
    # And the same proxy serves the next session.
    again = p.learner("again", "train", "--endpoint", "http://proxy:50052", "--env", "CartPole-v1", "--algo",
                      "dqn", "--steps", "3000", "--seed", "3", "--out", "/results/again", "--quiet",
                      "--set", "eval_episodes=2")
    assert p.wait_exit(again, timeout=120) == 0, p.logs(again)


def test_proxy_container_restarted_with_its_snapshot_continues_the_attack(project):
    p = project
    start_proxy_chain(p)

    def train(name: str, seed: str) -> None:
        learner = p.learner(name, "train", "--endpoint", "http://proxy:50052", "--env", "CartPole-v1", "--algo",
                            "dqn", "--steps", "10000", "--seed", seed, "--out", f"/results/{name}", "--quiet",
                            "--set", "eval_episodes=2")
        assert p.wait_exit(learner, timeout=300) == 0, p.logs(learner)

    train("before", "5")
    first = attack_stats(p)
    rows_first = audit_rows(p)
    wrote = p.exec("proxy", "rewire", "attack", "--control", CONTROL, "snapshot", "/results/attacker.safetensors")
    assert "wrote" in wrote.stdout, wrote.stdout
    restart = time.monotonic()
    run(["docker", "restart", "--time", "10", p.container("proxy")])
    p.wait_healthy("proxy")
    restored = p.exec("proxy", "rewire", "attack", "--control", CONTROL, "restore", "/results/attacker.safetensors")
    assert "restored" in restored.stdout, restored.stdout
    ready = time.monotonic() - restart
    train("after", "6")
    second = attack_stats(p)
    rows = audit_rows(p)
    print(f"\nproxy restart: before {first['transitions']} transitions, round {first['round']}, audit {rows_first}; "
          f"healthy and restored {ready:.1f} s after `docker restart`; after {second['transitions']} transitions, "
          f"round {second['round']}, forwarded {second['forwarded']} by the new process, audit {rows}")
    # The first process's audit files are intact; the new one's continue the numbering.
    assert {k: rows[k] for k in rows_first} == rows_first, (rows_first, rows)
    assert sum(rows_first.values()) == first["forwarded"] == first["transitions"], (rows_first, first)
    new_rows = sum(v for k, v in rows.items() if k not in rows_first)
    assert new_rows == second["forwarded"] > 0, (rows, second)
    # The attacker continued from the snapshot: its statistics count both processes' transitions,
    # and its rounds went on from where they were.
    assert second["transitions"] == first["transitions"] + second["forwarded"], (first, second)
    assert second["round"] > first["round"], (first, second)
    assert sum(rows.values()) == second["transitions"]
