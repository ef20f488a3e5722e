"""Calibrate a synthetic world on the paper's non-learned rows: Random, ILP(map), ILP(query).

    python experiments/calibrate.py --seeds 900,901 [--preset dense] [--world-config FILE]
                                    [--street-length M] [--selection-seeds 0,1,2]
                                    [--random-fractions ...] [--ilp-fractions ...]
                                    [--ilp-max-nodes 1000] [--slices slice1] [--json FILE] [--runs DIR]
                                    [--test-map camera|both] [--screen] [--oracle inliers|correspondences|verified]
    python experiments/calibrate.py --combine RUN [RUN ...] [--min-inliers N] [--oracle ...] [--json FILE]
                                    [--versus RUN [RUN ...]]

For each world seed it writes the world (``synth``, the preset with ``--world-config`` and, for a
quicker search, a shorter street: fewer images per slice at the same density per image), and on
every test slice (all but the first, as the study splits them) makes the test map as the paper
splits it (its Table 2: camera 1's map images, ``sparsify --sensors cam1``, the pairs retrieved
anew among them; ``--test-map both`` keeps the whole map), localizes the test queries (camera 1)
on it, builds the graph with them, and evaluates the full map, Random
(``--selection-seeds``), ILP(map) and ILP(query) at point budgets given as fractions of the
slice's map points (so that a shorter street gets the same sizes per image). The ILPs run with
the study's deterministic node limit: no cell depends on the machine's speed. No GNN is trained,
scored or evaluated here, nor are the training queries localized: the labels are not needed.

It prints the 36 cells (4 Table-1 sizes, the paper's fractions of the full map, x 3 thresholds x
3 rows) beside the paper's (``data/paper/table1.json``), their mean absolute error and worst
cell, whether ILP(query) > ILP(map) > Random in every (size, threshold) cell, the two ratios at
the smallest size, (0.25 m, 2°), against the paper's, and the world's map-side statistics
(keypoints per map image, observations per point, the descriptor probe). ``--json FILE`` also
writes them. Every finished stage is reused (``runs/calibrate-...``). ``--combine`` reports finished
run folders together (one per test slice, say, run as parallel processes with ``--slices``);
``--min-inliers N`` rescores them as if registration needed N RANSAC inliers. ``--versus`` compares
them cell by cell with other run folders (a smaller calibration world against the full size, say):
each cell's difference beside its standard error, read from the test slices' spread (each slice is
its own street, an independent draw of the world), and how many of the 36 differ by more than two.

``--oracle`` is what ILP(query) knows of the test queries. ``inliers`` (the default, version 3's
study): their RANSAC inliers on the full map. ``correspondences``: every 2D-3D correspondence
their localization posed, before RANSAC (the paper's "2D-3D matches"; docs/synthetic-world.md,
"What ILP(query) is given"). ``verified``: the correspondences of the matches that pass each
pair's two-view geometric verification (``localize --verified-out``), what kapture's COLMAP
pipeline registers with. Their selections are tagged ``ilp-query-corr-...`` / ``ilp-query-gv-...``
and sit beside the others in a run folder, so a finished run gains them without a new world or
localization of the sparse maps already made; ``--combine --oracle`` picks which ILP(query) row a
report uses.

It also prints, per test slice, the *oracle ceiling*: the test-query inliers per kept keypoint of the
points holding the most of them (what ILP(query) may select, knowing the test queries' inliers on
the full map), over the map's mean (what Random keeps), at the paper's four shares of the kpts.
It bounds ILP(query)'s advantage over Random. On the paper's rows ILP(query) reaches, at 3 and
5 x 10^4 kpts, what Random reaches at 2.1 and 2.6 times the kpts. ``--screen`` stops after the
test queries' localization on the full map (printing its recall and the ceiling): it writes no
sparse map and runs no ILP, a first look at a config in minutes.

May import: dglmapsparse, baselines, probe_world, run_experiment, seed_sweep, table1.
"""

import argparse
import json
import shutil
import sys
from dataclasses import asdict
from pathlib import Path

import baselines
import numpy as np
import seed_sweep
import table1
from baselines import stage
from run_experiment import ROOT, int_list

from dglmapsparse import evaluate, graph, kcover, localize, synth
from dglmapsparse.io_utils import InputError, atomic_dir, to_json

ROWS = ("random", "ilp-map", "ilp-query")
KEYS = tuple(evaluate.THRESHOLDS)
# what ILP(query) may know: the graph's query set, its selections' tag, localize.main's argument writing it
ORACLES = {
    "inliers": ("test", "", None),
    "correspondences": ("test-matches", "-corr", "correspondences_out"),
    "verified": ("test-verified", "-gv", "verified_out"),
}
# budgets as fractions of a slice's map points: Random's #kpts follow its points, the ILPs keep
# points seen more often, so their fractions reach lower; together they bracket the four sizes
RANDOM_FRACTIONS = (0.006, 0.012, 0.02, 0.035, 0.06, 0.09)
ILP_FRACTIONS = (0.002, 0.004, 0.008, 0.015, 0.03, 0.05, 0.08)


def test_slices(world):
    """All but the first slice (the study's validation slice), or the slices written with ``only``."""
    info = json.loads((world / "world.json").read_text())
    slices = sorted(info["slices"])
    if len(slices) < synth.PRESETS[info["preset"]].n_slices:
        return slices
    val = baselines.validation_slice(slices)
    return [s for s in slices if s != val]


def ceiling_lines(name, rows):
    return [f"oracle ceiling {name}: " + "; ".join(f"{f:.2%} of the kpts: {r:.1f}x ({k:.1f} inliers per query)"
                                                   for f, _, r, k in rows)]  # fmt: skip


def budgets(n_points, fractions):
    return sorted({max(1, int(round(f * n_points))) for f in fractions})


def write_world(world, preset, seed, overrides, config, only=None):
    """The world (``synth.main``), or only the slices ``only`` of it, each as ``synth.main`` writes
    it (slice k from seed × 1000 + k), with a world.json of those slices."""
    if not only:
        return synth.main(preset, seed, world, overrides=overrides, config=config)
    conf = synth.world_config(preset, overrides, config)
    with atomic_dir(world) as tmp:
        slices = {
            name: synth.generate_slice(tmp / name, conf, seed * 1000 + int(name[len("slice") :])) for name in only
        }
        info = dict(version=synth.WORLD_VERSION, preset=preset, seed=seed, config=asdict(conf), slices=slices)
        (tmp / "world.json").write_text(to_json(info, indent=1) + "\n")


def camera_topk(info):
    """Pairs per test query on camera 1's map, from the world's world.json: retrieved anew among its
    images (top k) where the world retrieves, or None: the world's own pairs (a world paired by poses)."""
    look = info["config"]["retrieval"]
    return look["query_topk"] if look["pairs"] == "retrieval" else None


def run_world(out, preset, seed, overrides, config, selection_seeds, conf, random_fractions, ilp_fractions,
              only=None, screen=False, test_map="camera", oracle="inliers"):  # fmt: skip
    """Write one world (or its slices ``only``) and evaluate the three baselines on its test
    slices (with ``screen``, only localize the test queries); returns the records, world.json, and
    each test slice's oracle ceiling and full-map recall (of that localization)."""
    world = out / "world"
    stage(f"synth {preset} {seed}", world, lambda: write_world(world, preset, seed, overrides, config, only), {})
    synth.check_same_world(world, preset, seed, config, overrides)
    info = json.loads((world / "world.json").read_text())
    timings, ceilings, full = {}, {}, {}
    for name in [s for s in test_slices(world) if not only or s in only]:
        sl, loc, gdir = world / name, out / "localized" / name / "test", out / "graphs" / name
        if test_map == "camera":  # the paper's: camera 1's map images make the test map
            topk = camera_topk(info)
            sl = out / "camera_maps" / name
            stage(
                f"camera-1 map of {name}", sl, lambda: baselines.camera_slice(world / name, sl, "cam1", topk), timings
            )
        pairs = sl / "pairs_query_map.txt"
        query_set, variant, argument = ORACLES[oracle]
        posed = out / "localized" / name / query_set
        extra = {argument: posed} if argument else {}
        queries = {"test": loc, query_set: posed}
        if extra and loc.exists() and not posed.exists():  # a finished run, asked for more
            again = out / "tmp" / name / "localized-again"
            stage(f"localize {name} test queries: {oracle}", posed,
                  lambda: localize.main(sl / "map", sl / "query", pairs, again, sensors=["cam1"], **extra),
                  timings)  # fmt: skip
            shutil.rmtree(again, ignore_errors=True)  # its inliers are ``loc``'s: the same localization
        stage(f"localize {name} test queries", loc, lambda: localize_test_queries(out, sl, name, loc, extra), timings)
        # every oracle's query set this run folder holds, so that asking for another oracle later
        # rebuilds the graph once, not at each switch
        queries.update({q: out / "localized" / name / q for q, _, _ in ORACLES.values()
                        if (out / "localized" / name / q).exists()})  # fmt: skip
        if gdir.exists() and set(queries) - set(graph.load_meta(gdir)["queries"]):
            shutil.rmtree(gdir)  # built before this query set was asked for: the same graph, rebuilt
        stage(f"graph {name}", gdir, lambda: graph.main(sl / "map", gdir, queries, splits=["cam1=test"]),
              timings)  # fmt: skip
        ceilings[name] = baselines.oracle_ceiling(gdir, table1.paper_fractions())
        full[name] = evaluate.localized_recall(loc, sl / "query", ["cam1"])
        if screen:
            continue
        n = graph.load_meta(gdir)["n_points"]
        baselines.evaluate_slice(out, sl, name, gdir, ["random"], budgets(n, random_fractions), selection_seeds,
                                 conf, timings)  # fmt: skip
        baselines.evaluate_slice(out, sl, name, gdir, ["ilp-map"], budgets(n, ilp_fractions), selection_seeds,
                                 conf, timings)  # fmt: skip
        baselines.evaluate_slice(out, sl, name, gdir, ["ilp-query"], budgets(n, ilp_fractions), selection_seeds,
                                 conf, timings, queries=query_set, variant=variant)  # fmt: skip
    return ([] if screen else oracle_records(baselines.collect(out), oracle)), info, ceilings, full


def localize_test_queries(out, sl, name, loc, extra):
    """The test queries' poses on the full map are also its evaluation: one localization writes both
    (``evaluate_slice`` then reuses the record), unless the run folder already holds that record."""
    full_eval, pairs = out / "evals" / name / "full", sl / "pairs_query_map.txt"
    if full_eval.exists():
        return localize.main(sl / "map", sl / "query", pairs, loc, sensors=["cam1"], **extra)
    return evaluate.main(sl / "map", sl / "query", pairs, full_eval, labels={"slice": name}, sensors=["cam1"],
                         localized_out=loc, **extra)  # fmt: skip


def oracle_records(records, oracle):
    """``records`` with the ILP(query) row of ``oracle`` only (its selections' tags say which)."""
    return [r for r in records if r["method"] != "ilp-query" or oracle_of(Path(r["eval"]).name) == oracle]


def oracle_of(tag):
    """The oracle an ILP(query) selection's tag (``ilp-query{variant}-BUDGET-sSEED``) was made on."""
    return next((o for o, (_, variant, _) in ORACLES.items() if variant and tag.startswith(f"ilp-query{variant}-")),
                "inliers")  # fmt: skip


def cells(records):
    """(sizes, {row: (4 sizes, 3 thresholds) recall}) at the paper's four sizes (its fractions of
    the full map), each curve interpolated at equal #kpts and averaged over slices and seeds."""
    return seed_sweep.smallest_sizes(records, n_sizes=4, methods=ROWS, sizes="paper")


def paper_cells(paper):
    return {row: np.array([paper["rows"][row][key] for key in KEYS]).T for row in ROWS}


def compare(measured, paper):
    """The calibration's figures: MAE and worst cell over the 36, the orderings, the two ratios."""
    want = paper_cells(paper)
    err = np.stack([measured[r] - want[r] for r in ROWS])  # (rows, sizes, thresholds)
    worst = np.unravel_index(np.nanargmax(np.abs(err)), err.shape)
    order = (measured["ilp-query"] > measured["ilp-map"]) & (measured["ilp-map"] > measured["random"])
    ratio = {
        f"{top}/{bottom}": (measured[top][0, 0] / measured[bottom][0, 0], want[top][0, 0] / want[bottom][0, 0])
        for top, bottom in (("ilp-map", "random"), ("ilp-query", "ilp-map"))
    }
    return dict(
        mae=float(np.mean(np.abs(err))),
        worst=float(np.abs(err)[worst]),
        worst_cell=(ROWS[worst[0]], int(worst[1]), KEYS[worst[2]]),
        ordering=int(order.sum()),
        ratios={k: (float(m), float(p), float(m / p - 1)) for k, (m, p) in ratio.items()},
        # how many of a row's coarse successes are also precise: the paper's ILP rows pose their few
        # points coarsely at the smallest size (0.60-0.63), its Random precisely (0.78)
        precise={r: (_share(measured[r][0, 0], measured[r][0, -1]), _share(want[r][0, 0], want[r][0, -1]))
                 for r in ROWS},  # fmt: skip
        done=bool(np.mean(np.abs(err)) <= 0.05 and np.abs(err).max() <= 0.12 and order.all()
                  and all(abs(m / p - 1) <= 0.25 for m, p in ratio.values())),  # fmt: skip
    )


def _share(part, whole):
    return float(part / whole) if whole > 0 else float("nan")  # no success at all: no share


def table(at, measured, paper):
    want = paper_cells(paper)
    lines = ["| row | #kpts | " + " | ".join(f"{k}: ours / paper" for k in KEYS) + " |", "|---" * 5 + "|"]
    for row in ROWS:
        for i, size in enumerate(at):
            vals = [f"{measured[row][i, j]:.3f} / {want[row][i, j]:.2f}" for j in range(len(KEYS))]
            lines.append(f"| {row} | {int(size):,} | " + " | ".join(vals) + " |")
    return lines


def summary_lines(fig):
    lines = [f"mean absolute error over the 36 cells: {fig['mae']:.3f} (goal <= 0.05)",
             f"worst cell: {fig['worst']:.3f} at {fig['worst_cell']} (goal <= 0.12)",
             f"ILP(query) > ILP(map) > Random in {fig['ordering']}/12 (size, threshold) cells"]  # fmt: skip
    for k, (m, p, rel) in fig["ratios"].items():
        lines.append(
            f"{k} at the smallest size, (0.25 m, 2°): {m:.2f} (the paper: {p:.2f}; {rel:+.0%}, goal within 25 %)"
        )
    shares = ", ".join(f"{r} {m:.2f} ({p:.2f})" for r, (m, p) in fig["precise"].items())
    lines.append(f"share of the (5 m, 10°) successes within (0.25 m, 2°) at the smallest size (the paper's): {shares}")
    return lines + [f"all goals met: {'yes' if fig['done'] else 'no'}"]


def main(seeds, preset="dense", config=None, street_length=None, selection_seeds=(0, 1, 2), runs=ROOT / "runs",
         random_fractions=RANDOM_FRACTIONS, ilp_fractions=ILP_FRACTIONS, max_nodes=kcover.MAX_NODES, json_out=None,
         only=None, screen=False, test_map="camera", oracle="inliers"):  # fmt: skip
    paper = table1.read_paper()
    overrides = {"street_length": street_length} if street_length else None
    conf = kcover.KCoverConfig(solver="cbc", max_nodes=max_nodes)
    report = {"preset": preset, "config": config, "street_length": street_length, "seeds": {}}
    all_records = []
    for seed in seeds:
        tag = "".join([f"-{Path(config).stem}" if config else "", f"-{street_length:g}m" if street_length else "",
                       f"-{'-'.join(only)}" if only else "", "-both" if test_map == "both" else ""])  # fmt: skip
        out = (Path(runs) / f"calibrate-{preset}-{seed}{tag}").absolute()
        out.mkdir(parents=True, exist_ok=True)
        records, info, ceilings, full = run_world(out, preset, seed, overrides, config, selection_seeds, conf,
                                                  random_fractions, ilp_fractions, only, screen, test_map,
                                                  oracle)  # fmt: skip
        world = seed_sweep.world_row(seed, out / "world", info)
        full_lines = [f"full map {k}: " + " / ".join(f"{v[t]:.3f}" for t in KEYS) for k, v in full.items() if v]
        print("\n".join([f"\n## world seed {seed}", *full_lines]
                        + sum((ceiling_lines(k, v) for k, v in ceilings.items()), [])))  # fmt: skip
        if screen:
            print("\n".join(seed_sweep.world_table([world])), flush=True)
            report["seeds"][seed] = dict(world=world, ceilings=ceilings, full_map=full)
            continue
        at, measured = cells(records)
        fig = compare(measured, paper)
        print("\n".join(table(at, measured, paper) + summary_lines(fig)))
        print("\n".join(seed_sweep.world_table([world])), flush=True)
        report["seeds"][seed] = dict(at=at, cells=measured, figures=fig, world=world, ceilings=ceilings, full_map=full)
        all_records += [dict(r, slice=f"{seed}/{r['slice']}") for r in records]
    if len(seeds) > 1 and not screen:
        report["together"] = together(all_records, f"\n## seeds {','.join(map(str, seeds))} together", paper)
    if json_out:
        Path(json_out).write_text(to_json(report, indent=1) + "\n")
    return report


def together(records, title, paper):
    """Print the cells and figures of ``records`` (several slices, seeds or runs) under ``title``."""
    at, measured = cells(records)
    fig = compare(measured, paper)
    print("\n".join([title] + table(at, measured, paper) + summary_lines(fig)))
    return dict(at=at, cells=measured, figures=fig)


def slice_noise(records):
    """{row: (sizes, thresholds)} standard error of each cell of ``records``' mean over its test
    slices, from the slices' own cells (each slice its own street); None below two slices."""
    per = []
    for name in sorted({r["slice"] for r in records}):
        mine = [r for r in records if r["slice"] == name]
        if {"full", *ROWS} <= {r["method"] for r in mine}:
            per.append(cells(mine)[1])
    if len(per) < 2:
        return None
    return {row: np.std([p[row] for p in per], axis=0, ddof=1) / np.sqrt(len(per)) for row in ROWS}


def versus(records, other, title):
    """Print and return ``records``' cells minus ``other``'s, with the standard error of each
    difference and the number of the 36 cells that differ by more than two of them."""
    (at, mine), (_, theirs) = cells(records), cells(other)
    noise = [slice_noise(records), slice_noise(other)]
    diff = {row: mine[row] - theirs[row] for row in ROWS}
    se = None if None in noise else {row: np.hypot(noise[0][row], noise[1][row]) for row in ROWS}
    lines = [title, "| row | #kpts | " + " | ".join(f"{k}: difference (s.e.)" for k in KEYS) + " |", "|---" * 5 + "|"]
    for row in ROWS:
        for i in range(len(at)):
            vals = [("–" if np.isnan(diff[row][i, j]) else f"{diff[row][i, j]:+.3f}")  # out of a curve's range
                    + (f" ({se[row][i, j]:.3f})" if se else "") for j in range(len(KEYS))]  # fmt: skip
            lines.append(f"| {row} | {int(at[i]):,} | " + " | ".join(vals) + " |")
    d = np.stack([diff[row] for row in ROWS])
    beyond = None if se is None else int(np.sum(np.abs(d) > 2 * np.stack([se[row] for row in ROWS])))
    lines.append(f"mean absolute difference {np.nanmean(np.abs(d)):.3f}, largest {np.nanmax(np.abs(d)):.3f}; "
                 + ("standard errors need two test slices on each side" if se is None else
                    f"{beyond} of 36 cells differ by more than two standard errors"))  # fmt: skip
    print("\n".join(lines))
    return dict(difference=diff, standard_error=se, beyond_two_se=beyond)


def rescored(record, min_inliers):
    """``record`` with its recall as if a query registered only with ``min_inliers`` inliers (read
    from its evaluation's per-query results, so nothing is localized again)."""
    path = Path(record["eval"]) / "results.json"
    if not path.is_file():
        raise InputError(path, "missing: the evaluation this record came from")
    return dict(record, recall=evaluate.registered_recall(json.loads(path.read_text())["queries"], min_inliers))


def read_runs(runs, oracle):
    records = []
    for run in map(Path, runs):
        path = run / "results.json"
        if not path.is_file():
            raise InputError(path, "missing: not a finished calibrate.py run folder")
        mine = oracle_records(json.loads(path.read_text()), oracle)
        if not any(r["method"] == "ilp-query" for r in mine) and any(r["method"] == "ilp-map" for r in mine):
            raise InputError(path, f"no ILP(query) records on the {oracle} oracle: run it with --oracle {oracle}")
        records += [dict(r, slice=f"{run.name}/{r['slice']}") for r in mine]
    return records


def combine(runs, json_out=None, min_inliers=None, oracle="inliers", against=None):
    """The cells, figures and goals of finished run folders' records together: e.g. one run per
    test slice (``--slices``), run as parallel processes. With ``min_inliers``, every recall is
    rescored as if registration needed that many inliers (COLMAP's image_registrator's rule)."""
    paper, records = table1.read_paper(), read_runs(runs, oracle)
    other = read_runs(against, oracle) if against else None
    if min_inliers is not None:
        records = [rescored(r, min_inliers) for r in records]
        other = other and [rescored(r, min_inliers) for r in other]
    title = f"## {len(runs)} run folder(s) together, ILP(query) on the test queries' {oracle}" + (
        f", registration with >= {min_inliers} inliers" if min_inliers else ""
    )
    report = dict(runs=[str(r) for r in runs], min_inliers=min_inliers, oracle=oracle,
                  **together(records, title, paper))  # fmt: skip
    report["standard_error"] = slice_noise(records)
    if other:
        title = f"\n## minus {len(against)} run folder(s): cell by cell"
        report["versus"] = dict(runs=[str(r) for r in against], **versus(records, other, title))
    if json_out:
        Path(json_out).write_text(to_json(report, indent=1) + "\n")
    return report


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int_list, help="world seeds")
    parser.add_argument("--combine", nargs="+", type=Path, metavar="RUN", help="only report these run folders together")
    parser.add_argument("--versus", nargs="+", type=Path, metavar="RUN", help="with --combine: compare cell by cell")
    parser.add_argument(
        "--min-inliers", type=int, help="with --combine: rescore as if registration needed this many inliers"
    )
    parser.add_argument("--preset", default="dense", choices=sorted(synth.PRESETS))
    parser.add_argument("--world-config", help="JSON overrides of the world (see dglmapsparse synth --config)")
    parser.add_argument("--street-length", type=float, help="m per slice: a smaller world of the same density")
    parser.add_argument("--selection-seeds", type=int_list, default=[0, 1, 2], help="Random's seeds")
    parser.add_argument("--random-fractions", type=lambda s: [float(v) for v in s.split(",")], default=RANDOM_FRACTIONS)
    parser.add_argument("--ilp-fractions", type=lambda s: [float(v) for v in s.split(",")], default=ILP_FRACTIONS)
    parser.add_argument("--ilp-max-nodes", type=int, default=kcover.MAX_NODES, help="nodes per ILP solve")
    parser.add_argument("--runs", type=Path, default=ROOT / "runs", help="folder of the run folders")
    parser.add_argument("--json", help="also write the cells and figures to this file")
    parser.add_argument(
        "--slices",
        help="write and evaluate only these slices (comma-separated, e.g. slice1): a first look while searching",
    )
    parser.add_argument(
        "--test-map",
        choices=("camera", "both"),
        default="camera",
        help="camera (the paper's split): camera 1's map images make the test map; both: the whole map",
    )
    parser.add_argument("--screen", action="store_true", help="stop after the full-map localization: the ceiling")
    parser.add_argument(
        "--oracle",
        choices=sorted(ORACLES),
        default="inliers",
        help="what ILP(query) selects on: the test queries' full-map inliers, every correspondence posed, "
        "or those of geometrically verified matches",
    )
    args = parser.parse_args()
    if not args.seeds and not args.combine:
        parser.error("give --seeds, or --combine RUN [RUN ...]")
    if args.versus and not args.combine:
        parser.error("--versus compares with --combine's run folders: give --combine RUN [RUN ...]")
    try:
        if args.combine:
            combine(args.combine, args.json, args.min_inliers, args.oracle, args.versus)
            sys.exit(0)
        main(args.seeds, args.preset, args.world_config, args.street_length, args.selection_seeds, args.runs,
             args.random_fractions, args.ilp_fractions, args.ilp_max_nodes, args.json,
             args.slices.split(",") if args.slices else None, args.screen, args.test_map, args.oracle)  # fmt: skip
    except InputError as e:
        sys.exit(f"calibrate: error: {e}")
