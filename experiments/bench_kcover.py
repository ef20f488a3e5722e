"""Time the K-Cover ILP solvers on the synthetic ``paper`` slice, in one run.

    python experiments/bench_kcover.py [--map DIR] [--n-desired N] [--max-nodes N] [--time-limit S]
                                       [--solvers cbc,highs,lp-round]

The instance is ILP(map) of the slice (about 1,400 images × 363,000 points, 3,000,000
observations): A is read from the kapture map's observations. For each solver it prints the
model build time, the solve time, the objective of the returned selection, the certified lower
bound and the gap between them. Generates ``data/synthetic/paper-0`` first if DIR is missing.

May import: dglmapsparse.
"""

import argparse
import json
import time
from pathlib import Path

from dglmapsparse import kcover, synth
from dglmapsparse.kapture_io import feature_types, image_set, read_kapture, read_observations


def map_visibility(map_dir):
    kd = read_kapture(map_dir)
    names = image_set(kd, map_dir).names
    point, image, _ = read_observations(map_dir, feature_types(kd, map_dir, None)[0], names, len(kd.points3d))
    return kcover.visibility_matrix(image, point, len(names), len(kd.points3d))


def main(map_dir, n_desired, time_limit, solvers, out=None, max_nodes=kcover.MAX_NODES):
    map_dir = Path(map_dir)
    if not map_dir.is_dir():
        synth.main("paper", 0, map_dir.parents[0])
    t0 = time.perf_counter()
    a = map_visibility(map_dir)
    print(f"{map_dir}: A is {a.shape[0]} images x {a.shape[1]} points, {a.nnz} nonzeros "
          f"(read in {time.perf_counter() - t0:.1f} s)")  # fmt: skip
    print(f"n_desired {n_desired}, b 30, λ 1000, {max_nodes} nodes, safety stop {time_limit:g} s")
    rows = {}
    for solver in solvers:
        conf = kcover.KCoverConfig(solver=solver, time_limit=time_limit, max_nodes=max_nodes)
        t = time.perf_counter()
        try:
            res = kcover.solve(a, n_desired, conf)
            rows[solver] = dict(
                build_s=res.build_seconds, solve_s=res.solve_seconds, objective=res.objective, bound=res.bound,
                gap=res.gap, status=res.status, total_s=time.perf_counter() - t,
            )  # fmt: skip
        except kcover.SolverTimeout as e:
            rows[solver] = dict(status=str(e), total_s=time.perf_counter() - t, build_s=0.0, solve_s=0.0)
        except kcover.NoSolution as e:
            rows[solver] = dict(
                build_s=e.build_seconds, solve_s=e.solve_seconds, status=f"no solution: {e.problem}",
                total_s=time.perf_counter() - t,
            )  # fmt: skip
        r = rows[solver]
        if "objective" in r:
            print(f"  {solver:9s} build {r['build_s']:6.1f} s  solve {r['solve_s']:6.1f} s"
                  f"  objective {r['objective']:.6g}  bound {r['bound']:.6g}  gap {r['gap']:.3%}  ({r['status']})",
                  flush=True)  # fmt: skip
        else:
            print(f"  {solver:9s} build {r['build_s']:6.1f} s  solve {r['solve_s']:6.1f} s  {r['status']}", flush=True)
    if out:
        Path(out).write_text(json.dumps(rows, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", default="data/synthetic/paper-0/slice0/map")
    parser.add_argument("--n-desired", type=int, default=20000)
    parser.add_argument("--time-limit", type=float, default=120.0, help="s: the safety stop")
    parser.add_argument("--max-nodes", type=int, default=kcover.MAX_NODES)
    parser.add_argument("--solvers", default=",".join(kcover.SOLVERS))
    parser.add_argument("--out", help="also write the rows as JSON")
    args = parser.parse_args()
    main(args.map, args.n_desired, args.time_limit, args.solvers.split(","), args.out, args.max_nodes)
