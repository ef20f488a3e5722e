"""The baselines' (and the GNN's) ordering on several world seeds: one study per seed, one table.

    python experiments/seed_sweep.py [--seeds 0,1,2,3,4] [--preset small] [--world-config FILE]
                                     [--budgets 125,...,4000] [--ilp-budgets 125,250,500] [--selection-seeds 0,1,2]
                                     [--gnn gat-sum] [--gnn-seeds 0] [--sizes range|paper] [--ilp-solver S]
                                     [--ilp-max-nodes 1000] [--ilp-time-limit 3600]
                                     [--runs DIR]

Per world seed it runs the study of ``run_experiment.py`` (generate, localize, graph, labels;
Random with selection seeds 0, 1, 2, ILP(map), ILP(query) on the test slices; every finished
stage is reused) into ``DIR/synthetic-PRESET-SEED[-CONFIG]``, then reports the world
(``world_row``: keypoints per map and query image, observations per point, the appearance probe
of ``probe_world.py``, retrieval) and, at the two smallest Table-1 sizes (each curve
interpolated at equal #kpts, as ``report.md`` does), the recall of every method at the three
thresholds, averaged over the test slices, and whether ILP(query) > ILP(map) > Random holds
there at every threshold. ``--sizes paper`` takes those sizes as ``table1.md`` does (the paper's
fractions of the full map), ``range`` (the default) spreads them over the range every curve
covers. ``--ilp-budgets`` restricts the ILPs to other budgets and ``--selection-seeds`` Random to
fewer seeds, for a quicker look (the range of the Table-1 sizes then ends where Random's curves
end, as in the full study); the table of seeds 0-4 in docs/studies.md uses the study's defaults.
``--gnn`` adds GNN methods (trained and evaluated as ``gnn_study`` does, with ``--gnn-seeds``)
and whether each beats ILP(map) there.

May import: dglmapsparse, baselines, gnn_study, probe_world, run_experiment, table1.
"""

import argparse
import json
import sys
from pathlib import Path

import baselines
import gnn_study
import kapture
import numpy as np
import probe_world
import table1
from baselines import stage
from kapture.io.features import get_keypoints_fullpath
from run_experiment import BUDGETS, ILP_SOLVERS, ROOT, int_list

from dglmapsparse import evaluate, kcover, synth
from dglmapsparse.io_utils import InputError
from dglmapsparse.kapture_io import read_kapture

METHODS = ("random", "ilp-map", "ilp-query")
KEYS = list(evaluate.THRESHOLDS)


def study(out, preset, seed, budgets, ilp_budgets, config=None, selection_seeds=(0, 1, 2), gnn=(), gnn_seeds=(0,),
          solver=None, time_limit=kcover.KCoverConfig.time_limit, max_nodes=kcover.MAX_NODES):  # fmt: skip
    """The baselines study of one world seed; returns its records (results.json)."""
    world = out / "world"
    stage(f"synth {preset} {seed}", world, lambda: synth.main(preset, seed, world, config=config), {})
    synth.check_same_world(world, preset, seed, config)
    slices = sorted(json.loads((world / "world.json").read_text())["slices"])
    conf = kcover.KCoverConfig(
        solver=solver or ILP_SOLVERS.get(preset, "cbc"), time_limit=time_limit, max_nodes=max_nodes
    )
    timings = {}
    val_slice = baselines.validation_slice(slices)
    for name in slices:
        held_out = "val" if name == val_slice else "test"
        labels = 500 if gnn else 0  # the GNN's training labels; the baselines need none
        gdir = baselines.prepare_slice(out, world / name, name, held_out, timings, labels, label_ilp=conf)
        if held_out == "test":
            sl = world / name
            baselines.evaluate_slice(out, sl, name, gdir, ["random"], budgets, selection_seeds, conf, timings)
            ilps = ["ilp-map", "ilp-query"]
            baselines.evaluate_slice(out, sl, name, gdir, ilps, ilp_budgets, selection_seeds, conf, timings)
    if gnn:
        gnn_study.run(out, world, slices, list(gnn), budgets, list(gnn_seeds), timings=timings, val_slice=val_slice)
    return baselines.collect(out), json.loads((world / "world.json").read_text())


def smallest_sizes(records, n_sizes=2, upper_from=None, methods=METHODS, sizes="range"):
    """Recall per method at the two smallest Table-1 sizes: {method: (sizes, thresholds) array}.
    ``sizes``: "range" spreads them over the range every curve covers (``baselines.table_sizes``),
    "paper" takes the paper's fractions of the full map (``table1.sizes``)."""
    if sizes == "paper":
        at = table1.sizes(records)[:n_sizes]
    else:
        at = baselines.table_sizes(records, upper_from=upper_from)[:n_sizes]
    sparse = [r for r in records if r["method"] != "full" and r["recall"]]
    by_key = {key: evaluate.interpolate_recall(sparse, at, key) for key in KEYS}
    return at, {m: np.array([by_key[key][m] for key in KEYS]).T for m in methods}


def ordering_holds(recall):
    """ILP(query) > ILP(map) > Random at every size and threshold."""
    return bool(np.all(recall["ilp-query"] > recall["ilp-map"]) and np.all(recall["ilp-map"] > recall["random"]))


def beats_ilp_map(recall, method):
    return bool(np.all(recall[method] > recall["ilp-map"]))


def table(rows, gnn=()):
    head = "| world seed | #kpts | Random | ILP(map) | ILP(query) | " + "".join(f"{m} | " for m in gnn)
    head += "full map (5 m, 10°) | retrieval | ordering |" + "".join(f" {m} > ILP(map) |" for m in gnn)
    lines = [head, "|---" * (8 + 2 * len(gnn)) + "|"]
    for seed, at, recall, full, retrieval in rows:
        for i, size in enumerate(at):
            cells = [" / ".join(f"{v:.3f}" for v in recall[m][i]) for m in METHODS + tuple(gnn)]
            ok = "holds" if ordering_holds({m: recall[m][i : i + 1] for m in METHODS}) else "**breaks**"
            beats = ["yes" if beats_ilp_map({k: v[i : i + 1] for k, v in recall.items()}, m) else "**no**" for m in gnn]
            tail = [f"{full:.3f}", f"{retrieval:.3f}"] if i == 0 else ["", ""]
            lines.append(f"| {seed} | {int(size):,} | " + " | ".join(cells + tail + [ok] + beats) + " |")
    return lines


def keypoints_per_image(kapture_dir):
    """Mean keypoints per image of a kapture, from its keypoint files' sizes (kapture's layout:
    raw arrays of dsize values of dtype per keypoint)."""
    kd = read_kapture(kapture_dir, skip=(kapture.Observations, kapture.Matches, kapture.Points3d))
    ftype, conf = next(iter(kd.keypoints.items()))
    size = conf.dsize * np.dtype(conf.dtype).itemsize
    return float(np.mean([Path(get_keypoints_fullpath(ftype, str(kapture_dir), name)).stat().st_size / size
                          for name in conf]))  # fmt: skip


def world_row(seed, world, info):
    """What the world is, per seed: density (keypoints per map and query image, observations per
    point), the appearance probe and retrieval (probe_world.py, from the hidden classes)."""
    slices = sorted(info["slices"])
    per = [info["slices"][s] for s in slices]
    probe = probe_world.main(world, slices, echo=False)
    return dict(
        seed=seed,
        map_kpts_per_image=float(np.mean([p["n_map_observations"] / p["n_map_images"] for p in per])),
        obs_per_point=float(np.mean([p["n_map_observations"] / p["n_map_points"] for p in per])),
        query_kpts_per_image=float(np.mean([keypoints_per_image(world / s / "query") for s in slices])),
        map_images=int(np.mean([p["n_map_images"] for p in per])),
        probe=probe["mean"]["descriptor"],
        probe_range=(min(r["descriptor"] for r in probe["slices"].values()),
                     max(r["descriptor"] for r in probe["slices"].values())),  # fmt: skip
        retrieval=probe["mean"]["retrieval_success"],
    )


def world_table(rows):
    lines = ["| world seed | map kpts per map image | obs per point | query kpts per image | map images per slice"
             " | descriptor probe (slices) | retrieval within 5 m (cam1) |", "|---" * 7 + "|"]  # fmt: skip
    for r in rows:
        lo, hi = r["probe_range"]
        lines.append(f"| {r['seed']} | {r['map_kpts_per_image']:,.0f} | {r['obs_per_point']:.2f} | "
                     f"{r['query_kpts_per_image']:,.0f} | {r['map_images']} | {r['probe']:.3f} ({lo:.3f}-{hi:.3f}) | "
                     f"{r['retrieval']:.3f} |")  # fmt: skip
    return lines


def main(seeds, preset, budgets, ilp_budgets, runs, config=None, selection_seeds=(0, 1, 2), gnn=(), gnn_seeds=(0,),
         sizes="range", solver=None, time_limit=kcover.KCoverConfig.time_limit,
         max_nodes=kcover.MAX_NODES):  # fmt: skip
    rows, worlds = [], []
    for seed in seeds:
        tag = f"-{Path(config).stem}" if config else ""
        out = (runs / f"synthetic-{preset}-{seed}{tag}").absolute()
        out.mkdir(parents=True, exist_ok=True)
        records, info = study(
            out, preset, seed, budgets, ilp_budgets, config, selection_seeds, gnn, gnn_seeds, solver, time_limit,
            max_nodes,
        )  # fmt: skip
        # with fewer ILP budgets, Random's curves (which reach the largest budget) bound the
        # range, as they do in the full study, so the sizes are the full study's
        upper = "random" if ilp_budgets != budgets else None
        at, recall = smallest_sizes(records, upper_from=upper, methods=METHODS + tuple(gnn), sizes=sizes)
        full = [r for r in records if r["method"] == "full"]
        full_recall = np.average([r["recall"]["5m_10deg"] for r in full], weights=[r["n_queries"] for r in full])
        tests = sorted({r["slice"] for r in full})
        retrieval = np.mean([info["slices"][s]["retrieval_success"]["cam1"] for s in tests])
        rows.append((seed, at, recall, float(full_recall), float(retrieval)))
        worlds.append(world_row(seed, out / "world", info))
        print("\n".join(world_table(worlds[-1:]) + [""] + table(rows[-1:], gnn)), flush=True)
    lines = world_table(worlds) + [""] + table(rows, gnn)
    holds = sum(ordering_holds(recall) for _, _, recall, _, _ in rows)
    lines += [
        "",
        f"ILP(query) > ILP(map) > Random at the two smallest sizes, every threshold: {holds}/{len(rows)} seeds",
    ]
    for m in gnn:
        wins = sum(beats_ilp_map(recall, m) for _, _, recall, _, _ in rows)
        lines.append(f"{m} > ILP(map) at the two smallest sizes, every threshold: {wins}/{len(rows)} seeds")
    print("\n" + "\n".join(lines))
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int_list, default=[0, 1, 2, 3, 4], help="world seeds")
    parser.add_argument("--preset", default="small", choices=sorted(synth.PRESETS))
    parser.add_argument("--world-config", help="JSON overrides of the world (see dglmapsparse synth --config)")
    parser.add_argument("--budgets", type=int_list, help="point budgets (default: the study's)")
    parser.add_argument("--ilp-budgets", type=int_list, help="budgets of the two ILPs (default: --budgets)")
    parser.add_argument("--selection-seeds", type=int_list, default=[0, 1, 2], help="Random's seeds")
    parser.add_argument(
        "--gnn", default="", help=f"GNN methods to add (comma-separated: {','.join(gnn_study.METHODS)})"
    )
    parser.add_argument("--gnn-seeds", type=int_list, default=[0], help="training (and selection) seeds of the GNN")
    parser.add_argument(
        "--sizes",
        choices=("range", "paper"),
        default="range",
        help="the two smallest sizes: spread over the range every curve covers (range), or the paper's fractions of"
        " the full map (paper, as table1.md)",
    )
    parser.add_argument("--ilp-solver", choices=kcover.SOLVERS, help="labels' and ILPs' solver (default: per preset)")
    parser.add_argument(
        "--ilp-max-nodes", type=int, default=kcover.MAX_NODES, help="nodes per ILP solve, as the study's"
    )
    parser.add_argument(
        "--ilp-time-limit", type=float, default=kcover.KCoverConfig.time_limit, help="seconds: the ILPs' safety stop"
    )
    parser.add_argument("--runs", type=Path, default=ROOT / "runs", help="folder of the run folders")
    args = parser.parse_args()
    budgets = args.budgets or BUDGETS[args.preset]
    try:
        ilp_budgets = args.ilp_budgets or budgets
        gnn = tuple(m for m in args.gnn.split(",") if m)
        unknown = sorted(set(gnn) - set(gnn_study.METHODS))
        if unknown:
            raise InputError("--gnn", f"unknown method(s) {unknown}; choose from {','.join(gnn_study.METHODS)}")
        main(args.seeds, args.preset, budgets, ilp_budgets, args.runs, args.world_config, args.selection_seeds, gnn,
             args.gnn_seeds, args.sizes, args.ilp_solver, args.ilp_time_limit, args.ilp_max_nodes)  # fmt: skip
    except InputError as e:
        sys.exit(f"seed_sweep: error: {e}")
