#!/usr/bin/env python3
"""Runs a command and reports the CPU seconds of every process it started, by role.

    python3 docs/speed/profile.py OUT.json -- target/release/rewire run configs/cartpole.toml ...

Samples /proc every 0.2 s for the command's descendants and keeps each process's last
user + system time, so a process that lives for less than a sample may be missed (the
rewire services all live for a whole run). Roles are read off the command line: the
learner, the proxy, the envserver (Python), the `rewire` driver, and anything else.
"""
import json
import os
import subprocess
import sys
import time

TICK = os.sysconf("SC_CLK_TCK")
ROLES = [
    ("rewire-proxy", "proxy"),
    ("rewire-learner", "learner"),
    ("rewire_envserver", "envserver"),
    ("/rewire ", "driver"),
]


def children():
    """Parent pid of every process, and its command line."""
    procs = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/stat") as f:
                stat = f.read()
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        ppid, utime, stime = int(fields[1]), int(fields[11]), int(fields[12])
        procs[int(pid)] = (ppid, cmd, (utime + stime) / TICK)
    return procs


def descendants(root, procs):
    out, todo = set(), [root]
    while todo:
        p = todo.pop()
        out.add(p)
        todo.extend(c for c, (ppid, _, _) in procs.items() if ppid == p and c not in out)
    return out


def role(cmd):
    for needle, name in ROLES:
        if needle in cmd + " ":
            return name
    return "other"


def main():
    out, cmd = sys.argv[1], sys.argv[sys.argv.index("--") + 1 :]
    start = time.monotonic()
    child = subprocess.Popen(cmd)
    seen = {}
    while child.poll() is None:
        procs = children()
        for pid in descendants(child.pid, procs):
            if pid in procs:
                _, c, cpu = procs[pid]
                seen[pid] = (role(c), c, cpu)
        time.sleep(0.2)
    wall = time.monotonic() - start
    by_role = {}
    for r, _, cpu in seen.values():
        by_role[r] = by_role.get(r, 0.0) + cpu
    report = {
        "command": cmd,
        "exit": child.returncode,
        "wall_s": round(wall, 1),
        "cpu_s_by_role": {k: round(v, 1) for k, v in sorted(by_role.items())},
        "processes": [
            {"pid": p, "role": r, "cpu_s": round(c, 2), "cmd": line[:200]}
            for p, (r, line, c) in sorted(seen.items())
        ],
        "loadavg_end": open("/proc/loadavg").read().split()[:3],
    }
    with open(out, "w") as f:
        json.dump(report, f, indent=1)
    print(json.dumps({k: report[k] for k in ("wall_s", "cpu_s_by_role")}))
    sys.exit(child.returncode)


if __name__ == "__main__":
    main()
