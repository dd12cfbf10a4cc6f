"""`python -m rewire_ray.guard ARGV…`: runs ARGV (a `rewire run-one`) so that it ends with the
Ray worker that runs the task, however that worker ends.

A dying Ray worker SIGKILLs its own child processes, which leaves their children behind (a
run's envserver and proxy). So the task's child is this guard, and the run is the guard's
child: the guard gets SIGTERM when the worker dies (PR_SET_PDEATHSIG) and passes it on; the run
gets SIGTERM when the guard dies, even by SIGKILL, and then stops its own children.
"""

from __future__ import annotations

import ctypes
import signal
import subprocess
import sys


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Have the kernel send `sig` to this process when its parent dies."""
    pr_set_pdeathsig = 1
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(pr_set_pdeathsig, sig)


def main(argv: list[str]) -> int:
    die_with_parent()
    run = subprocess.Popen(argv, preexec_fn=die_with_parent)

    def forward(signum: int, _frame: object) -> None:
        run.send_signal(signum)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, forward)
    return run.wait()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
