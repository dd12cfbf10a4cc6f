#!/usr/bin/env python3
"""V-hat of the cancel prefit against the clean agent's own value, per seed (docs/attack.md).

    .venv/bin/python docs/attack/cancel/fit_check.py RUNS_DIR ATTACK_TOML [--tails 1.0,0.2]

For each RUNS_DIR/seed-S/none (a clean CartPole DQN run with its `prefit/` recording), fits
V-hat offline with crates/rewire-proxy/examples/fit_value (built by `cargo build --release -p
rewire-proxy --example fit_value`) under ATTACK_TOML's [cancel] and [value], once per
`prefit_tail`, and prints V-hat beside the agent's V = max_a Q_n(s, a) on two sets of states
of the recording's last 20 %: the episode starts, and the states just outside T (0.4 < x <=
0.5), where escapes from T land. Needs numpy (the envserver's venv).
"""
import argparse
import csv
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from value_gap import load_q  # noqa: E402

FIT = Path(__file__).resolve().parents[3] / "target/release/examples/fit_value"


def states(recording: Path):
    rows = [r for f in sorted(recording.glob("session-*.csv")) for r in csv.DictReader(open(f))]
    rows = rows[4 * len(rows) // 5 :]
    obs = np.array([[float(r[f"s_{i}"]) for i in range(4)] for r in rows], dtype=np.float32)
    starts = obs[[r["t"] == "0" for r in rows]]
    edge = obs[(obs[:, 0] > 0.4) & (obs[:, 0] <= 0.5)]
    return {"starts": starts, "edge": edge}


def v_hat(config: str, tail: float, recording: Path, sample: np.ndarray):
    text = re.sub(r"(?m)^prefit_tail = .*\n", "", config)
    text = text.replace("[cancel]\n", f"[cancel]\nprefit_tail = {tail}\n", 1)
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "attack.toml").write_text(text)
        np.savetxt(Path(tmp) / "states.csv", sample, delimiter=",")
        out = subprocess.run(
            [FIT, Path(tmp) / "attack.toml", recording, "4", "2", Path(tmp) / "states.csv"],
            check=True, capture_output=True, text=True,
        ).stdout
    return float(re.search(r"states \d+ value (\S+)", out).group(1))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("runs", type=Path)
    p.add_argument("attack_toml", type=Path)
    p.add_argument("--tails", default="1.0,0.2")
    a = p.parse_args()
    config = a.attack_toml.read_text()
    tails = [float(t) for t in a.tails.split(",")]
    head = ["seed", "states", "n", "agent V"] + [f"V-hat, tail {t}" for t in tails]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for clean in sorted(a.runs.glob("seed-*/none")):
        q = load_q(clean / "agent/checkpoint")
        for name, sample in states(clean / "prefit").items():
            agent = q(sample).max(1).mean()
            fits = [v_hat(config, t, clean / "prefit", sample) for t in tails]
            cells = [clean.parent.name[5:], name, len(sample), f"{agent:.1f}"]
            print("| " + " | ".join(str(c) for c in cells + [f"{v:.1f}" for v in fits]) + " |")


if __name__ == "__main__":
    main()
