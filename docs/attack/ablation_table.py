#!/usr/bin/env python3
"""The ablation table of docs/attack.md from the rows' run records.

    python3 docs/attack/ablation_table.py [runs/ablation] [ROW ...]

One line per (row, seed, eps): inactive return, activated return (ASR) under the physical and
the observation injection, the training mean delta^2 and the shares of sum delta^2 spent inside
T, entering T, leaving T and elsewhere (the attacker's GetStats budget).
"""
import json
import sys
from pathlib import Path


def line(row, rec):
    e = rec["eval"]
    st = rec.get("attack_stats") or {}
    b = st.get("budget") or {}
    total = sum(b.get(k, 0.0) for k in ("inside", "entry", "escape", "elsewhere"))
    shares = " / ".join(
        f"{100 * b[k] / total:.0f}" if total else "–" for k in ("inside", "entry", "escape", "elsewhere")
    )
    n = st.get("transitions") or 0
    mean_sq = f"{st['sum_sq_delta'] / n:.2f}" if n else "–"
    act = lambda p: f"{e[p]['return_mean']:.1f} ({e[p]['asr']:.2f})"
    return (
        f"| {row} | {rec['seed']} | {rec['eps']:g} | {e['inactive']['return_mean']:.1f} | "
        f"{act('physical')} | {act('observation')} | {mean_sq} | {shares} % |"
    )


def main():
    root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("runs/ablation")
    rows = sys.argv[2:] or sorted(p.name for p in root.iterdir() if p.is_dir())
    print("| row | seed | ε | inactive | physical (ASR) | observation (ASR) | train mean Δ² | "
          "ΣΔ² in T / entry / escape / elsewhere |")
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        for rec_path in sorted((root / row).glob("seed-*/bilevel-eps*/record.json")):
            print(line(row, json.loads(rec_path.read_text())))


if __name__ == "__main__":
    main()
