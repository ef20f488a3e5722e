"""Time one full evaluation of a sparsified synthetic test slice with each localizer, in one run.

    python experiments/bench_localize.py [--world DIR] [--slice slice1] [--fraction 0.3] [--out DIR]

Generates the ``small`` world (seed 0) if DIR does not hold one, sparsifies the slice's map with a
uniformly random selection of ``fraction`` of its points, then runs ``dglmapsparse evaluate`` on
the slice's test queries (camera cam1) with ``--localizer fast`` and ``--localizer kapture`` and
prints wall times (whole command, loading included), their ratio and both recalls. A third row,
``fast-10k``, caps RANSAC at 10,000 trials (``--max-trials``) instead of kapture's 100,000: RANSAC
is most of both localizers' time, so this shows what the cap buys and what it costs in recall.
"""

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dglmapsparse import evaluate, kapture_io, sparsify, synth
from dglmapsparse.localize import LocalizeConfig


def main(world, slice_name, fraction, out, seed=0):
    world = Path(world)
    if not (world / slice_name / "map").is_dir():
        synth.main("small", 0, world)
    sl = world / slice_name
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = len(kapture_io.read_kapture(sl / "map").points3d)
    rng = np.random.default_rng(seed)
    budget = int(round(fraction * n))
    sel = sparsify.Selection(rng.choice(n, budget, replace=False), "random", budget, seed, n)
    sparsify.write_selection(out / "selection.json", sel)
    sparsify.main(sl / "map", out / "selection.json", out / "map")
    results = {}
    runs = {"fast": ("fast", LocalizeConfig()), "kapture": ("kapture", LocalizeConfig())}
    runs["fast-10k"] = ("fast", LocalizeConfig(max_num_trials=10000))
    for name, (localizer, conf) in runs.items():
        t0 = time.time()
        rec = evaluate.main(
            out / "map", sl / "query", sl / "pairs_query_map.txt", out / f"eval_{name}", localizer, conf=conf,
            sensors=["cam1"],
        )  # fmt: skip
        results[name] = dict(seconds=time.time() - t0, recall=rec["recall"], n_queries=rec["n_queries"])
    fast, ref = results["fast"], results["kapture"]
    ratio = ref["seconds"] / fast["seconds"]
    print(f"map: {budget} of {n} points ({fraction:.0%}, random), {fast['n_queries']} test queries (cam1)")
    for name, r in results.items():
        print(
            f"  {name:8s} {r['seconds']:7.1f} s   recall " + ", ".join(f"{k} {v:.3f}" for k, v in r["recall"].items())
        )
    print(
        f"  kapture / fast = {ratio:.1f}x, kapture / fast-10k = {ref['seconds'] / results['fast-10k']['seconds']:.1f}x"
    )
    (out / "bench_localize.json").write_text(json.dumps(dict(results, ratio=ratio), indent=1) + "\n")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", default="data/synthetic/small-0")
    parser.add_argument("--slice", default="slice1")
    parser.add_argument("--fraction", type=float, default=0.3)
    parser.add_argument("--out", help="work folder (default: a temporary one, removed afterwards)")
    args = parser.parse_args()
    tmp = None if args.out else tempfile.mkdtemp(prefix="bench_localize-")
    try:
        main(args.world, args.slice, args.fraction, args.out or tmp)
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    sys.exit(0)
