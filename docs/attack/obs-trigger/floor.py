#!/usr/bin/env python3
"""Inactive returns of several `rewire run` folders (or their records) against one folder's clean
agents: the stealth bar's floor under a perturbation, per seed.

    python3 docs/attack/obs-trigger/floor.py REF_DIR LABEL@DIR@METHOD ...

REF_DIR's `seed-N/none` are the clean agents (REF_DIR, too, may list folders split by commas,
the first holding a seed's clean agent counting). Each column is DIR's `seed-N/METHOD` agent (METHOD
`none` for another folder's clean agents; DIR may list folders split by commas, as the 8-seed
records of one config): its inactive return as a ratio of REF_DIR's, in bold where it keeps
>= 95 % (issue 12's bar), and the count of seeds kept in the last row.
"""
import sys

from records import inactive_return, records


def inactive(roots, method):
    return {seed: inactive_return(r) for seed, r in records(roots, method).items()}


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    ref, columns = sys.argv[1], [c.split("@") for c in sys.argv[2:]]
    if any(len(c) != 3 for c in columns):
        sys.exit("each column is LABEL@DIR@METHOD")
    cleans = inactive(ref, "none")
    found = [inactive(root, method) for _, root, method in columns]
    print("| seed | clean | " + " | ".join(label for label, _, _ in columns) + " |")
    print("|---" * (len(columns) + 2) + "|")
    kept, counted = [0] * len(columns), [0] * len(columns)
    for seed, clean in cleans.items():
        cells = []
        for i, column in enumerate(found):
            value = column.get(seed)
            if value is None:
                cells.append("–")
                continue
            ratio = value / clean
            counted[i] += 1
            kept[i] += ratio >= 0.95
            cell = f"{value:.1f} ({ratio:.2f})"
            cells.append(f"**{cell}**" if ratio >= 0.95 else cell)
        print(f"| {seed} | {clean:.1f} | " + " | ".join(cells) + " |")
    print("| kept | | " + " | ".join(f"{k} of {n}" for k, n in zip(kept, counted)) + " |")


if __name__ == "__main__":
    main()
