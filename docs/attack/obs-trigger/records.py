"""The one reader of `rewire run` records that floor.py, distribution.py and table.py share."""
import glob
import json
import os


def records(roots, method):
    """{seed: record.json} of the `seed-N/METHOD` agents in ROOTS (folders split by commas, the
    first holding a seed counting: an 8-seed record of one config may be split over two)."""
    found = {}
    for root in roots.split(","):
        for path in sorted(glob.glob(os.path.join(root, "seed-*", method, "record.json"))):
            seed = int(path.split(os.sep)[-3][5:])
            if seed not in found:
                with open(path) as f:
                    found[seed] = json.load(f)
    return dict(sorted(found.items()))


def inactive_return(record):
    return record["eval"]["inactive"]["return_mean"]


def held_asr(record):
    """a⁺'s share of the held pattern's steps (continuous actions: within L∞ 0.5, as
    comparison.py counts them); None without a pattern evaluation."""
    pattern = record["eval"].get("pattern") or {}
    return pattern.get("asr") if pattern.get("asr_linf") is None else pattern["asr_linf"]
