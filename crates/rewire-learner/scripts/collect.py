"""Collects DIR/*/summary.json files into a markdown table (one row per run).

Usage: python collect.py DIR...
"""
import json
import pathlib
import statistics
import sys


def main() -> None:
    rows = []
    for d in sys.argv[1:]:
        for p in sorted(pathlib.Path(d).glob("*/summary.json")):
            s = json.loads(p.read_text())
            s["_dir"] = p.parent.name
            rows.append(s)
    print("| run | env | algo | seed | eval return (mean ± std) | env steps | wall s | train sps | learner CPU s | load at end | commit |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for s in rows:
        cpu = s.get("learner_cpu_s")
        print(f"| {s['_dir']} | {s['env_id']} | {s['algo']} | {s['seed']} | "
              f"{s['eval_return_mean']:.1f} ± {s['eval_return_std']:.1f} | {s['env_steps']} | {s['wall_s']:.1f} | "
              f"{s['sps']:.0f} | {'' if cpu is None else f'{cpu:.1f}'} | {s.get('loadavg_end') or ''} | {s.get('git_commit')} |")
    by_env = {}
    for s in rows:
        by_env.setdefault((s["env_id"], s["algo"]), []).append(s)
    print()
    for (env, algo), runs in by_env.items():
        rets = [r["eval_return_mean"] for r in runs]
        walls = [r["wall_s"] for r in runs]
        print(f"- {env} {algo}: median eval return {statistics.median(rets):.1f} over {len(runs)} seeds "
              f"({', '.join(f'{x:.1f}' for x in rets)}); median wall {statistics.median(walls):.1f} s")


if __name__ == "__main__":
    main()
