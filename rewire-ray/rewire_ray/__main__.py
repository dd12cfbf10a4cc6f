"""`python -m rewire_ray --address ADDRESS`: the driver `rewire run --ray ADDRESS` starts."""

from __future__ import annotations

import argparse
import json
import os
import queue
import socket
import subprocess
import sys
import threading

import ray

# The environment of `rewire run` that a run's result depends on, passed to its task (a task
# inherits its node's raylet's environment otherwise).
FORWARDED_ENV = ("RAYON_NUM_THREADS", "RUST_LOG")
# Lines of a failed run's stderr that its error reports.
ERROR_TAIL = 20


class RunFailed(Exception):
    """The run itself failed (non-zero exit): not retried."""


@ray.remote
def run_one(argv: list[str], env: dict[str, str]) -> str:
    """Runs `rewire run-one` (under rewire_ray.guard) to its end; returns the node's host name."""
    proc = subprocess.run(
        [sys.executable, "-m", "rewire_ray.guard", *argv],
        env={**os.environ, **env},
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.splitlines()[-ERROR_TAIL:])
        raise RunFailed(f"rewire run-one exited with {proc.returncode}:\n{tail}")
    return socket.gethostname()


def _emit(event: dict) -> None:
    sys.stdout.write(json.dumps(event) + "\n")
    sys.stdout.flush()


def _read_requests(requests: queue.Queue) -> None:
    for line in sys.stdin:
        if line.strip():
            requests.put(json.loads(line))
    requests.put(None)


def _error(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None)
    return str(cause) if isinstance(cause, RunFailed) else f"{type(exc).__name__}: {exc}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rewire_ray", description=__doc__)
    parser.add_argument("--address", required=True, help="auto, HOST:6379 or ray://HOST:10001")
    parser.add_argument("--cpus", type=float, default=1.0, help="CPUs each run reserves")
    parser.add_argument("--retries", type=int, default=3, help="reruns after worker/node loss")
    args = parser.parse_args(argv)

    ray.init(address=args.address, logging_level="warning", log_to_driver=False)
    _emit({"event": "ready", "cpus": ray.cluster_resources().get("CPU", 0.0)})
    env = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
    task = run_one.options(num_cpus=args.cpus, max_retries=args.retries, retry_exceptions=False)

    requests: queue.Queue = queue.Queue()
    threading.Thread(target=_read_requests, args=(requests,), daemon=True).start()
    running: dict[ray.ObjectRef, int] = {}
    reading = True
    while reading or running:
        # New requests first, without blocking while tasks run.
        while reading:
            try:
                request = requests.get(block=not running, timeout=None if not running else 0.2)
            except queue.Empty:
                break
            if request is None:
                reading = False
            else:
                running[task.remote(request["argv"], env)] = request["id"]
        if not running:
            continue
        done, _ = ray.wait(list(running), num_returns=1, timeout=0.5)
        for ref in done:
            run_id = running.pop(ref)
            try:
                _emit({"event": "done", "id": run_id, "node": ray.get(ref), "error": None})
            except Exception as exc:  # noqa: BLE001 - every failure is the run's verdict
                _emit({"event": "done", "id": run_id, "node": None, "error": _error(exc)})
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
