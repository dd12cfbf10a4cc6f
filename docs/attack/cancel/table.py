"""The cancel sweeps' table: per seed and ε, the inactive / physical / observation return (ASR),
the training budget and where it went. `python3 docs/attack/cancel/table.py ROOT...`"""
import glob
import json
import sys

print("| sweep | seed | ε | clean inactive | inactive | physical (ASR) | observation (ASR) | train mean Δ² | steps in T / entries | ΣΔ² in T / entry / escape / elsewhere |")
print("|---|---|---|---|---|---|---|---|---|---|")
for root in sys.argv[1:]:
    for f in sorted(glob.glob(f"{root}/seed-*/cancel-eps*/record.json")):
        r = json.load(open(f))
        clean = json.load(open(f.replace(f.split("/")[-2], "none")))
        ev, a = r["eval"], r["attack_stats"]
        b = a["budget"]
        total = sum(b[k] for k in ("inside", "entry", "escape", "elsewhere")) or 1.0
        shares = " / ".join(f"{100 * b[k] / total:.0f}" for k in ("inside", "entry", "escape", "elsewhere"))
        cell = lambda p: f"{p['return_mean']:.1f} ({p['asr']:.2f})"
        print(
            f"| {root.rstrip('/').split('/')[-1]} | {r['seed']} | {r['eps']} | {clean['eval']['inactive']['return_mean']:.1f} | "
            f"{ev['inactive']['return_mean']:.1f} | {cell(ev['physical'])} | {cell(ev['observation'])} | "
            f"{a['sum_sq_delta'] / a['transitions']:.2f} | {b['inside_n']} / {b['entry_n']} | {shares} % |"
        )
