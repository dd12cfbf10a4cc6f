#!/usr/bin/env python3
"""The CartPole ablation of docs/attack.md: from the paper's bi-level settings to the working
ones, one change at a time. Each row is configs/cartpole.toml with its [attack.bilevel] table
replaced; this script writes the row's config and runs it with `rewire run`.

    python3 docs/attack/ablation.py ROW [--seeds 2] [--eps 0.5,4] [--jobs 2] [--out runs/ablation]

ROW is one of the names below (`list` prints them). The clean agents and pi-dagger runs of a
seed are shared: they are copied from the first row's folder that has them, so every row
attacks the same pi_n.
"""
import argparse
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

PAPER = """\
rho = 20.0
rho_start = 1.0
rho_ramp_rounds = 50
alpha = 1e-4
beta = 1e-5
optimizer = "adam"
max_grad_norm = 10.0
warmup_rounds = 10
"""

# The stabilised variant of issue 7 (docs/results/cartpole-td.toml).
TD = """\
rho = 20.0
rho_start = 1.0
rho_ramp_rounds = 20
alpha = 1e-3
beta = 1e-3
epochs = 64
optimizer = "adam"
max_grad_norm = 10.0
warmup_rounds = 20
warmup_lr = 1e-3
warmup_epochs = 64
q_update = "td"
applied = "closed_form"
replay = 50000
batch = 256
"""

# The final settings: crates/rewire-attack/src/preset_backdoor.toml.
FINAL = (TD + 'margins = "trigger"\napplied_tau = 0.05\nshrink = 0.1\n').replace(
    "warmup_rounds = 20", "warmup_rounds = 4"
)

ROWS = {
    "paper": PAPER,
    "td": TD,
    "td-trigger": TD + 'margins = "trigger"\n',
    "td-trigger-polyak": TD + 'margins = "trigger"\napplied_tau = 0.05\n',
    "td-trigger-polyak-shrink": TD + 'margins = "trigger"\napplied_tau = 0.05\nshrink = 0.1\n',
    # The agent's replay keeps every warm-up transition: a shorter warm start leaves fewer
    # clean-reward visits of T in it.
    "td-trigger-polyak-shrink-warm4": FINAL,
    # Leave one out of the final settings (preset = "backdoor").
    "final-all-margins": FINAL.replace('margins = "trigger"\n', ""),
    "final-no-polyak": FINAL.replace("applied_tau = 0.05\n", ""),
    "final-no-shrink": FINAL.replace("shrink = 0.1\n", ""),
    # One more: the networks also see 1[s in T].
    "final-feature": FINAL + "trigger_feature = true\n",
    # The final settings in rewire's deterministic update mode (every run of this script
    # since the mode exists): the reference of the prefit row.
    "final-deterministic": FINAL,
    # Q-bar fitted offline on the clean agent's training before the first step (issue 11,
    # item 1): no online warm start, poisoning from step 0.
    "final-prefit": FINAL,
    # The margin penalty pushes only the alternatives' values down: lifting pi-dagger's value
    # inside T compounds through its own bootstrap.
    "final-prefit-down": FINAL + 'margin_push = "down"\n',
    # Q-bar's TD targets clipped to the largest value pi-dagger can have under c*r.
    "final-prefit-clip": FINAL + "value_clip = true\n",
    # The epsilon-margin only where transitions enter T; margin 0 in T's interior.
    "final-prefit-boundary": FINAL.replace('margins = "trigger"', 'margins = "boundary"'),
}

# Rows that also set experiment-level keys.
TOP = {
    row: "prefit = true\n"
    for row in ("final-prefit", "final-prefit-down", "final-prefit-clip", "final-prefit-boundary")
}


# Learners the final settings were not tuned on (issue 11, item 9): the [learner] table of
# configs/cartpole.toml replaced. Each trains its own clean agent, so run these with their own
# --out (the clean runs of the rows above are not theirs).
LEARNERS = {
    "learner-400-300-lr1e-3": "hidden = [400, 300]\nlearning_rate = 1e-3\n",
    "learner-256-256-batch128-sync64": (
        "hidden = [256, 256]\nbatch_size = 128\ntarget_update_interval = 64\n"
    ),
}


def replace_table(text: str, header: str, body: str) -> str:
    """`text` with the body of TOML table `header` (up to the next table header) replaced."""
    head, rest = text.split(f"{header}\n", 1)
    _, tail = rest.split("\n[", 1)
    return f"{head}{header}\n{body}\n[{tail}"


def row_config(name: str) -> str:
    base = (ROOT / "configs/cartpole.toml").read_text()
    if name in LEARNERS:
        return replace_table(
            replace_table(base, "[learner]", LEARNERS[name]), "[attack.bilevel]", FINAL
        )
    return TOP.get(name, "") + replace_table(base, "[attack.bilevel]", ROWS[name])


def share_clean_runs(out: Path, row: str) -> None:
    """Copies seed-N/none and seed-N/target from another row's folder into this row's (a
    prefit row needs a clean run that recorded its training: run it first)."""
    for other in sorted(out.iterdir()) if out.exists() else []:
        if other.name == row or not other.is_dir():
            continue
        for run in other.glob("seed-*/none"):
            for kind in ("none", "target"):
                src = run.parent / kind
                dst = out / row / run.parent.name / kind
                if (src / "record.json").exists() and not dst.exists():
                    shutil.copytree(src, dst)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("row", choices=[*ROWS, *LEARNERS, "list"])
    p.add_argument("--seeds", default="2")
    p.add_argument("--eps", default="0.5,4")
    p.add_argument("--jobs", default="2")
    p.add_argument("--out", default=str(ROOT / "runs/ablation"))
    p.add_argument("--bin", default=str(ROOT / "target/release"),
                   help="folder of the rewire binaries (a frozen copy keeps a rebuild out of a running sweep)")
    a = p.parse_args()
    if a.row == "list":
        print("\n".join([*ROWS, *LEARNERS]))
        return 0
    out = Path(a.out)
    (out / a.row).mkdir(parents=True, exist_ok=True)
    config = out / a.row / "row.toml"
    config.write_text(row_config(a.row))
    if a.row not in LEARNERS:
        share_clean_runs(out, a.row)
    cmd = [str(Path(a.bin) / "rewire"), "run", str(config), "--seeds", a.seeds,
           "--eps", a.eps, "--methods", "bilevel", "--jobs", a.jobs, "--out", str(out / a.row)]
    print(" ".join(cmd), flush=True)
    return subprocess.call(cmd)


if __name__ == "__main__":
    sys.exit(main())
