"""Time the three commands the fuzz test runs (graph, sparsify, localize) on its small world, in one run.

    python experiments/bench_fuzz_world.py [--repeats N] [--out DIR]

``tests/test_fuzz.py`` runs graph, sparsify and localize on a mutated copy of a small synthetic
world (8 map images, about 300 points, 4 queries) for each of its examples, so the suite's time
depends on how quick they are there. A timed assertion in a unit test fails on a busy machine,
so the times are measured here instead: each command in-process through ``cli.main`` after one
warm-up call (imports, first calls), the median of ``--repeats`` runs. The result goes into
docs/measurements.md with the machine and date.

May import: dglmapsparse.
"""

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import kapture.io.csv as kcsv
import numpy as np

from dglmapsparse import cli, sparsify, synth

# the fuzz test's world (tests/test_fuzz.py SMALL_WORLD): 2 sessions x 2 cameras x 2 frames
SMALL_WORLD = {"street_length": 8.0, "map_seasons": ["summer", "late_summer"], "query_seasons": ["autumn"]}


def commands(slice_dir, work):
    map_dir = slice_dir / "map"
    n_points = len(kcsv.points3d_from_file(str(map_dir / "reconstruction" / "points3d.txt")))
    chosen = np.sort(np.random.default_rng(0).choice(n_points, n_points // 2, replace=False))
    selection = sparsify.write_selection(work / "selection.json", sparsify.Selection(chosen, "random", len(chosen), 0))
    return {
        "graph": ["--map", map_dir],
        "sparsify": ["--map", map_dir, "--select", selection],
        "localize": ["--map", map_dir, "--query", slice_dir / "query", "--pairs", slice_dir / "pairs_query_map.txt"],
    }


def main(repeats=5, out=None):
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(out) if out else Path(tmp)
        world = work / "world"
        if not (world / "slice0").is_dir():
            synth.main("tiny", 0, world, overrides=SMALL_WORLD)
        times = {}
        for name, args in commands(world / "slice0", work).items():
            runs = []
            for i in range(repeats + 1):  # the first: imports and first calls, not counted
                t0 = time.perf_counter()
                code = cli.main([name, *map(str, args), "--out", str(work / f"{name}-{i}")])
                if code != 0:
                    raise SystemExit(f"{name} exited {code}")
                runs.append(time.perf_counter() - t0)
            times[name] = statistics.median(runs[1:])
            print(f"{name}: median {times[name] * 1e3:.0f} ms over {repeats} runs (first call {runs[0] * 1e3:.0f} ms)")
        print(f"the three commands: {sum(times.values()) * 1e3:.0f} ms per fuzz example, before its copies and checks")
        return times


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, help="keep the world and outputs here (default: a temporary folder)")
    args = parser.parse_args()
    main(args.repeats, args.out)
