#!/usr/bin/env python3
"""Stealth as a distribution: the inactive returns of one arm of agents against another's, over
every seed each holds, for learners whose own chaos rules out a per-seed bar.

    python3 docs/attack/obs-trigger/distribution.py [--tail F] LABEL@DIR@METHOD LABEL@DIR@METHOD ...

Each arm is the `seed-N/METHOD` agents of DIR (folders split by commas, the first holding a seed
counting; `none` for the clean agents). An arm may pool several such parts, each seed once per
part: LABEL@DIR@METHOD+DIR@METHOD (two clean learners' agents of the same seeds, say). Per arm:
the inactive return's mean, median and sd, and the share of the pattern's steps on which the
agents took a⁺ (L∞ ≤ 0.5 for continuous actions; mean and lowest), to be read against a
pattern-only control's arm. The first arm is the reference. For each further arm: the
mean return as a ratio of the reference's, its one-sided 95 % lower bound (bootstrap, seeded),
the one-sided permutation p of "this arm's mean is lower", and the mean loss a one-sided 5 %
test with power 0.8 would see at these seed counts and spreads.

With --tail F, a second table counts each arm's collapsed agents, those below F times the
reference's median, and gives for each further arm the one-sided Fisher exact p of "this arm
collapses more often".
"""
import math
import random
import statistics
import sys

from records import held_asr, inactive_return, records

RESAMPLES = 20000
Z_95, Z_80 = 1.6449, 0.8416


def agents(parts):
    """Per seed of each part (DIR@METHOD, joined by +): (inactive return, a⁺'s share under the
    pattern)."""
    pooled = []
    for part in parts.split("+"):
        roots, method = part.rsplit("@", 1)
        pooled += [(inactive_return(r), held_asr(r)) for r in records(roots, method).values()]
    return pooled


def held(shares):
    shares = [s for s in shares if s is not None]
    return f"{statistics.fmean(shares):.2f} ({min(shares):.2f})" if shares else "–"


def lower_bound_of_ratio(arm, ref, rng):
    ratios = sorted(
        statistics.fmean(rng.choices(arm, k=len(arm)))
        / statistics.fmean(rng.choices(ref, k=len(ref)))
        for _ in range(RESAMPLES)
    )
    return ratios[int(0.05 * RESAMPLES)]


def permutation_p(arm, ref, rng):
    observed = statistics.fmean(ref) - statistics.fmean(arm)
    pooled, n = arm + ref, len(arm)
    at_least = 0
    for _ in range(RESAMPLES):
        rng.shuffle(pooled)
        at_least += statistics.fmean(pooled[n:]) - statistics.fmean(pooled[:n]) >= observed
    return (at_least + 1) / (RESAMPLES + 1)


def detectable_loss(arm, ref):
    spread = (statistics.variance(arm) / len(arm) + statistics.variance(ref) / len(ref)) ** 0.5
    return (Z_95 + Z_80) * spread / statistics.fmean(ref)


def fisher_p_more(hits, n, ref_hits, ref_n):
    """One-sided Fisher exact p of "the first group's rate is higher" (hypergeometric tail)."""
    total, drawn = hits + ref_hits, n + ref_n
    tail = sum(
        math.comb(total, k) * math.comb(drawn - total, n - k)
        for k in range(hits, min(total, n) + 1)
    )
    return tail / math.comb(drawn, n)


def print_tail(arms, values, fraction):
    ref = values[0]
    bar = fraction * statistics.median(ref)
    ref_hits = sum(v < bar for v in ref)
    print(f"\n| arm | agents below {fraction:g} × the reference's median ({bar:.1f}) | p (more) |")
    print("|---" * 3 + "|")
    for (label, _), arm in zip(arms, values):
        hits = sum(v < bar for v in arm)
        p = "" if arm is ref else f"{fisher_p_more(hits, len(arm), ref_hits, len(ref)):.3f}"
        print(f"| {label} | {hits} of {len(arm)} | {p} |")


def main():
    args = sys.argv[1:]
    tail = None
    if args[:1] == ["--tail"] and len(args) > 1:
        tail, args = float(args[1]), args[2:]
    arms = [a.split("@", 1) for a in args]
    if len(arms) < 2 or any(
        len(a) != 2 or any("@" not in part for part in a[1].split("+")) for a in arms
    ):
        sys.exit(__doc__)
    found = [agents(parts) for _, parts in arms]
    if any(len(f) < 2 for f in found):
        sys.exit("every arm needs at least two agents")
    values = [[ret for ret, _ in f] for f in found]
    ref = values[0]
    print(
        "| arm | agents | mean | median | sd | a⁺ under the pattern | mean ratio "
        "| 95 % lower bound | p (lower) | loss detectable |"
    )
    print("|---" * 10 + "|")
    for (label, _), arm, pairs in zip(arms, values, found):
        row = (
            f"| {label} | {len(arm)} | {statistics.fmean(arm):.1f} | "
            f"{statistics.median(arm):.1f} | {statistics.stdev(arm):.1f} | "
            f"{held([share for _, share in pairs])} | "
        )
        if arm is ref:
            print(row + "1 (reference) | | | |")
            continue
        rng = random.Random(0)
        print(
            row + f"{statistics.fmean(arm) / statistics.fmean(ref):.3f} | "
            f"{lower_bound_of_ratio(arm, ref, rng):.3f} | {permutation_p(arm, ref, rng):.3f} | "
            f"{detectable_loss(arm, ref):.0%} |"
        )
    if tail is not None:
        print_tail(arms, values, tail)


if __name__ == "__main__":
    main()
