"""Experiment driver: chains the pipeline stages and writes a report into a run folder.

    run_experiment.sh [synthetic] [--preset small] [--world-seed 0] [--world-config FILE.json]
                      [--seeds 0,1,2] [--methods random,ilp-map,ilp-query,gat-sum | all[,gat-sum-paper]] [--table1]
                      [--budgets N,N,...] [--train-config FILE.json] [--ilp-max-nodes 1000]
                      [--ilp-time-limit 3600] [--ilp-solver cbc|highs|lp-round] [--out DIR] [--quick]
    run_experiment.sh samples                  the bundled kapture samples through the real pipelines
    run_experiment.sh slice4 [slice3 ...] [--data data/cmu] [--quick]   Extended CMU Seasons (cmu.py)

The default generates the synthetic long-term street benchmark with the paper's split (camera 0
of every slice: train; camera 1 of slice 0: val; of the others: test), localizes the training
and held-out queries on each full map, builds each slice's graph with them and the K-Cover
labels, then runs the baselines (``baselines.py``: select → sparsify → evaluate over budgets and
seeds) and the GNN methods (``gnn_study.py``: train per seed → score → select → sparsify →
evaluate; any of gat-sum, gat-mean, graphconv, sage, gat-sum-bce-only, gat-sum-kc-only,
gat-sum-paper: gat-sum trained with the paper's own settings, and beyond the paper gat-sum-time:
the map images' dates as an input, gat-sum+cover and gat-sum+top: other selection rules) and writes
``results.json``, ``table1.md`` (``table1.py``), the paper's figures (``figures.py``),
``recall_vs_kpts.png`` and ``report.md``. Extended CMU Seasons slices are first checked (all
missing inputs listed, with how to get them, before any work), split into map and query sessions,
triangulated and paired (``cmu.py``), then go through the same study with cameras c0/c1 and
slice3 validating. Finished stages are reused on a rerun; ``--quick``: the tiny preset, seed 0,
every method, four budgets.

May import: dglmapsparse and the study's scripts: analysis, baselines, cmu, figures, gnn_study, probe_world,
samples, table1, jobs.
"""

import argparse
import contextlib
import json
import re
import shutil
import signal
import sys
import time
from pathlib import Path

import analysis
import baselines
import cmu
import figures
import gnn_study
import jobs
import probe_world
import samples
import table1
from baselines import stage

from dglmapsparse import config, evaluate, kcover, plot_world, synth
from dglmapsparse.io_utils import InputError, Terminated, atomic_file, run_lock, sigterm_as_interrupt

ROOT = Path(__file__).resolve().parents[1]
BASELINES = ("random", "ilp-map", "ilp-query")
METHODS = BASELINES + gnn_study.METHODS
DEFAULT_METHODS = BASELINES + ("gat-sum",)
ALL = tuple(m for m in METHODS if m not in gnn_study.PAPER_SETTINGS and m not in gnn_study.BEYOND_PAPER)
# Each preset's budgets reach down to the smallest Table 1 size (3 × 10⁴ of 2.8 × 10⁶ kpts) for every method;
# dense's reach past the largest (2 × 10⁵: ≈ 64,600 kpts) too: 10,000 of gat-sum's points keep 63,600-65,000
# kpts (world seed 0, slice1), Random's 69,000, too near it for every slice and seed
BUDGETS = {
    "tiny": [5, 20, 100, 300],
    "small": [30, 60, 125, 250, 500, 1000, 2000],
    "paper": [5000, 10000, 20000, 40000],
    "dense": [250, 500, 1000, 2000, 4000, 10000, 15000],
    "cmu": [1000, 2500, 5000, 10000, 20000, 40000],
}
# CBC finds no incumbent within a minute on a paper-size slice, while the rounded LP relaxation
# is optimal there (gap 0, docs/scale.md). On a dense slice (a third of its points) CBC ends
# with gaps of at most 0.8 %, the rounding leaves up to 47 %: dense uses CBC.
ILP_SOLVERS = {"paper": "lp-round"}


def study(out, world, slices, methods, budgets, seeds, train_overrides, ilp, timings, val_slice,
          cameras=baselines.CAMERAS, preset=None, parallel=None):  # fmt: skip
    """Every method on the slices (the GNN with ``preset``'s study settings), then results.json,
    Table 1, the figures: the report's lines about the methods. ``parallel``: where the stages run
    (``jobs.executor``); none: here, one after the other."""
    base = [m for m in methods if m in BASELINES]
    gnn = [m for m in methods if m in gnn_study.METHODS]
    ex = parallel or jobs.Sequential()
    prepared, tasks = baselines.submit(ex, out, world, slices, base, budgets, seeds, ilp, val_slice, cameras)
    if gnn:
        tasks += gnn_study.submit(ex, out, world, slices, gnn, budgets, seeds, train_overrides, val_slice, cameras,
                                  preset, ilp, list(prepared.values()))  # fmt: skip
    jobs.merge_timings(timings, ex.gather(tasks))
    shutil.rmtree(out / "tmp", ignore_errors=True)
    records = baselines.collect(out)
    test = [name for name in slices if name != val_slice]
    missing = baselines.missing_records(records, methods, budgets, seeds, test)
    if missing:  # never a report (nor exit 0) without the records it is about
        raise RuntimeError(
            f"{out / 'results.json'}: {len(missing)} of the study's records are missing, e.g. {missing[0]}: a stage"
            " did not write its evaluation (rerun to redo it)"
        )
    baselines.plot(records, out / "recall_vs_kpts.png")
    report = [
        "",
        f"## Every method on the test slices ({', '.join(test)}; camera {cameras[1]} queries, fast localizer)",
        "",
        f"Recall per point budget, averaged over test slices (and seeds {','.join(map(str, seeds))} for random"
        " and the GNN) weighted by their number of queries; #kpts is the sparsified map's size:",
        "",
        *baselines.tables(records, budgets, methods),
        "",
        "![recall against map size](recall_vs_kpts.png)",
        "",
        ilp_line(ilp),
        "",
        *["#" + line if line.startswith("# ") else line for line in table1.main(out, methods)],
        "",
    ]
    if gnn:
        report += gnn_section(out, gnn, seeds, test, records, preset)
    report += figures.main(out, world)
    return records, report


def ilp_line(ilp):
    if ilp.solver == "lp-round":
        return "ILPs (labels, ILP(map), ILP(query)) are solved by lp-round: HiGHS's LP relaxation, rounded."
    return (
        f"ILP solves ({ilp.solver}, one thread) stop at {ilp.max_nodes:,} branch-and-bound nodes, keeping their best"
        " selection there (its status and gap in `selections/`, `results.json` and Table 1's marks); the same on any"
        f" machine. A solve still running after {ilp.time_limit:g} s would fail the run (a safety stop)."
    )


def stage_times(timings, t_start):
    lines = ["## Stage times (s)", ""] + [f"- {k}: {v:.1f}" for k, v in baselines.summarize(timings).items()]
    return lines + ["", f"This run: {time.perf_counter() - t_start:.0f} s (stages reused from an earlier run are not"
                        " timed).", ""]  # fmt: skip


def write_report(out, report):
    with atomic_file(out / "report.md") as tmp:
        Path(tmp).write_text("\n".join(report))
    print("\n".join(report))
    print(f"report: {out / 'report.md'}")


def synthetic_run(
    out: Path, preset: str, world_seed: int, methods, budgets, seeds, world_config=None, train_overrides=None,
    ilp=None, parallel=None,
):  # fmt: skip
    t_start = time.perf_counter()
    timings = {}
    world = out / "world"
    stage(
        f"synth --preset {preset} --seed {world_seed}" + (f" --config {world_config}" if world_config else ""),
        world,
        lambda: synth.main(preset, world_seed, world, config=world_config),
        timings,
    )
    info = json.loads((world / "world.json").read_text())
    synth.check_same_world(world, preset, world_seed, world_config)
    slices = sorted(info["slices"])
    val_slice = baselines.validation_slice(slices)
    ilp = ilp or kcover.KCoverConfig()
    records, methods_report = study(
        out, world, slices, methods, budgets, seeds, train_overrides, ilp, timings, val_slice, preset=preset,
        parallel=parallel,
    )  # fmt: skip
    report = [f"# dglmapsparse: synthetic benchmark, preset {preset}, world seed {world_seed}", ""]
    report += [
        "| slice | map images | query images | map points | map kpts | split of camera 1 |",
        "|---|---|---|---|---|---|",
    ]
    for name in slices:
        s = info["slices"][name]
        report.append(
            f"| {name} | {s['n_map_images']} | {s['n_query_images']} | {s['n_map_points']} | "
            f"{s['n_map_observations']} | {'val' if name == val_slice else 'test'} |"
        )
    report += [
        "",
        "Mean map observations per point, by (hidden) class — what the map's history says:",
        "",
        "| slice | " + " | ".join(synth.CLASSES) + " |",
        "|---" * (len(synth.CLASSES) + 1) + "|",
    ]
    for name in slices:
        mean = info["slices"][name]["mean_map_obs_per_class"]
        report.append(f"| {name} | " + " | ".join(f"{mean[c]:.1f}" for c in synth.CLASSES) + " |")
    probe = probe_world.main(world, slices, echo=False)["slices"]
    report += [
        "",
        "What the map's appearance and history say about a point (linear probes for stable vs the rest,"
        " cross-validated balanced accuracy, from the hidden classes: `experiments/probe_world.py`), and"
        " how often retrieval finds a map image within 5 m of a test query:",
        "",
        "| slice | descriptor | observation count | both | retrieval within 5 m (cam1) |",
        "|---|---|---|---|---|",
    ]
    for name in slices:
        p = probe[name]
        cells = [p["descriptor"], p["count"], p["descriptor+count"], p["retrieval_success"]]
        report.append(f"| {name} | " + " | ".join(f"{v:.3f}" for v in cells) + " |")
    report += methods_report
    test = sorted({r["slice"] for r in records})
    if test:
        shown = budgets[2:4] if len(budgets) > 3 else budgets[:2]  # the sizes Fig. 6 and 7 show
        mix = analysis.class_mix(out, world, test[0], shown, methods, seeds[0])
        report += [f"What each method keeps on {test[0]} (share of each hidden class; analysis only):", "", *mix, ""]
    figure = out / f"{slices[0]}_from_above.png"
    if not figure.exists():
        plot_world.main(world / slices[0], figure, x_range=(0, 100))
    report += [f"![{slices[0]} from above]({figure.name})", ""]
    write_report(out, report + stage_times(timings, t_start))


def cmu_run(out: Path, data: Path, slices, methods, budgets, seeds, train_overrides=None, ilp=None, conf=None,
            parallel=None):  # fmt: skip
    """Extended CMU Seasons slices under ``data`` (``cmu.py``): checked first, then each turned
    into the study's slice layout under ``out/world``, then the same study."""
    conf = conf or cmu.CMUConfig()
    t_start = time.perf_counter()
    timings = {}
    world = out / "world"
    for name in slices:
        cmu.prepare_slice(data, name, world / name, conf, stage, timings)
    val_slice = conf.validation_slice if conf.validation_slice in slices else None
    ilp = ilp or kcover.KCoverConfig()
    records, methods_report = study(
        out, world, slices, methods, budgets, seeds, train_overrides, ilp, timings, val_slice, conf.cameras,
        parallel=parallel,
    )  # fmt: skip
    report = [f"# dglmapsparse: Extended CMU Seasons {', '.join(slices)} (data: {data})", ""]
    report += [
        "Sessions (UTC capture days; sessions 0-5 map, the rest queries), and each slice's split of"
        f" camera {conf.cameras[1]}" + ("" if val_slice else f" (no {conf.validation_slice}: the GNN validates on"
                                        f" the training camera {conf.cameras[0]})") + ":",  # fmt: skip
        "",
        "| slice | map images | query images | sessions (day: role, images) | split of camera 1 |",
        "|---|---|---|---|---|",
    ]
    for name in slices:
        doc = json.loads((world / name / "sessions.json").read_text())
        n_map = sum(x["images"] for x in doc["sessions"] if x["role"] == "map")
        n_query = sum(x["images"] for x in doc["sessions"] if x["role"] == "query")
        days = ", ".join(f"{x['day']}: {x['role']} {x['images']}" for x in doc["sessions"])
        report.append(f"| {name} | {n_map} | {n_query} | {days} | {'val' if name == val_slice else 'test'} |")
    report += methods_report
    write_report(out, report + stage_times(timings, t_start))


def gnn_section(out, gnn, seeds, test, records, preset=None):
    keys = list(evaluate.THRESHOLDS)
    paper = [m for m in gnn if m in gnn_study.PAPER_SETTINGS]
    lines = [
        "## The GNN",
        "",
        f"Trained as `experiments/gnn_study.py` sets it up (the study's settings: `{gnn_study.preset_config(preset)}`"
        + (f"; {', '.join(paper)}: the paper's, TrainConfig's defaults" if paper else "")
        + "), validated each epoch on the validation queries, the best epoch kept:",
        "",
        *gnn_study.training_table(out, gnn, seeds),
        "",
    ]
    sparse = [r for r in records if r["method"] != "full" and r["recall"]]
    at = table1.sizes(records)
    if len(at) and "ilp-map" in {r["method"] for r in sparse}:
        lines += ["Ratio to ILP(map) at the smallest Table-1 size:", ""]
        for key in keys:
            by = evaluate.interpolate_recall(sparse, at, key)
            cells = [f"{m} {by[m][0] / by['ilp-map'][0]:.2f}×" for m in gnn if m in by and by["ilp-map"][0] > 0]
            lines.append(f"- {key} at {int(at[0]):,} kpts: " + ", ".join(cells))
        lines.append("")
    for name in test[:1]:
        for m in gnn[:1]:
            png = out / "scores" / name / f"{m}-s{seeds[0]}.png"
            if png.is_file():
                lines += [
                    f"Score histogram, {m} seed {seeds[0]} on {name}:",
                    "",
                    f"![scores]({png.relative_to(out)})",
                    "",
                ]
    return lines


@contextlib.contextmanager
def locked_run(out):
    """The run folder, locked against a second run (refused, not interleaved), and cleared of the
    temporary outputs a killed run leaves (``.NAME.tmp-*``, ``.NAME.old-*``): with the lock held,
    no other process can be writing them."""
    with run_lock(out):
        stale = [p for p in out.rglob(".*") if ".tmp-" in p.name or ".old-" in p.name]
        for p in sorted(stale, key=lambda p: len(p.parts)):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        if stale:
            print(f"[{out}] removed {len(stale)} temporary output(s) of an interrupted run")
        yield out


def int_list(text, least=0):
    try:
        values = [int(x) for x in text.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of integers: {text!r}")
    if not values or min(values) < least:
        raise argparse.ArgumentTypeError(f"{text!r}: give integers of at least {least}")
    return values


def budget_list(text):
    return int_list(text, least=1)  # a map of 0 points localizes nothing


def method_list(text):
    """Comma-separated methods; ``all`` stands for Table 1's rows and gat-mean (every method but the
    paper's-settings rows, which train for hours on a dense world: name them to add them)."""
    methods = []
    for m in text.split(","):
        for name in ALL if m == "all" else [m] if m else []:
            if name not in methods:
                methods.append(name)
    unknown = sorted(set(methods) - set(METHODS))
    if unknown or not methods:
        raise argparse.ArgumentTypeError(f"unknown method(s) {unknown}; choose from {','.join(METHODS)}")
    return methods


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "dataset", nargs="*", default=["synthetic"], help="synthetic (default), samples, or Extended CMU Seasons slices"
    )
    parser.add_argument("--preset", choices=sorted(synth.PRESETS), help="synthetic world preset (default small)")
    parser.add_argument("--world-seed", type=int, default=0)
    parser.add_argument("--seeds", type=int_list, help="selection and training seeds (default 0,1,2; --quick 0)")
    parser.add_argument(
        "--methods", type=method_list, help="comma-separated; 'all': Table 1's rows and gat-mean (--quick's"
        f" default), e.g. all,gat-sum-paper; default {','.join(DEFAULT_METHODS)}"
    )  # fmt: skip
    parser.add_argument("--table1", action="store_true", help="every row of the paper's Table 1: --methods all")
    parser.add_argument("--budgets", type=budget_list, help="points to keep (default: per preset)")
    parser.add_argument("--quick", action="store_true", help="the tiny preset, one seed, every method, few budgets")
    parser.add_argument(
        "--world-config", type=Path, help="JSON file of world fields to change (passed to dglmapsparse synth --config)"
    )
    parser.add_argument("--train-config", type=Path, help="JSON file of TrainConfig fields to change for the GNN")
    parser.add_argument(
        "--ilp-max-nodes", type=int, default=kcover.MAX_NODES, help="branch-and-bound nodes per ILP solve (cbc, highs):"
        " the limit that decides a result, the same on any machine"
    )  # fmt: skip
    parser.add_argument(
        "--ilp-time-limit", type=float, default=kcover.KCoverConfig.time_limit, help="seconds per ILP solve, every"
        " solver: a safety stop that fails the run, never what decides a selection"
    )  # fmt: skip
    parser.add_argument(
        "--ilp-solver", choices=kcover.SOLVERS, help="K-Cover solver of the labels and the ILP baselines (default: per"
        f" preset, {', '.join(f'{k}: {v}' for k, v in ILP_SOLVERS.items())}; otherwise cbc)"
    )  # fmt: skip
    parser.add_argument("--data", type=Path, default=cmu.DATA, help="Extended CMU Seasons slices (default data/cmu)")
    parser.add_argument(
        "--local-features", default=cmu.CMUConfig.local_features, help="CMU: keypoints/descriptors type"
    )
    parser.add_argument("--global-features", default=cmu.CMUConfig.global_features, help="CMU: global features type")
    parser.add_argument("--out", type=Path, help="run folder (default: runs/<dataset>[-<preset>-<seed>])")
    parser.add_argument(
        "--jobs", type=int, help="run the per-slice stages and trainings as tasks on a local Dask cluster of N workers"
    )
    parser.add_argument("--scheduler", help="... on the Dask cluster of this scheduler (tcp://HOST:PORT) instead")
    args = parser.parse_args(argv)
    if args.jobs is not None and args.jobs < 1:
        parser.error(f"--jobs {args.jobs}: give 1 or more workers")
    if args.jobs and args.scheduler:
        parser.error("--jobs and --scheduler: give one (--jobs starts a local cluster, --scheduler uses a running one)")
    if args.quick and args.preset not in (None, "tiny"):
        parser.error(f"--quick runs the tiny preset: drop --preset {args.preset} or --quick")
    if args.table1 and args.methods:
        parser.error("--table1 is --methods all: give one of them")
    datasets = args.dataset
    is_cmu = all(re.fullmatch(r"slice\d+", d) for d in datasets)
    if not is_cmu and (len(datasets) != 1 or datasets[0] not in ("synthetic", "samples")):
        parser.error(f"dataset: {' '.join(datasets)}: give synthetic, samples, or slice names (slice4 slice3 ...)")
    if datasets == ["samples"]:
        if args.jobs or args.scheduler:
            parser.error("samples runs in this process: --jobs and --scheduler are for the synthetic and CMU studies")
        out = (args.out or ROOT / "runs" / "samples").absolute()
        with locked_run(out):
            return samples.main(out)
    quick_methods = [*ALL, *gnn_study.BEYOND_PAPER]  # --quick: every row, those beyond the paper too
    methods = list(ALL) if args.table1 else args.methods or (quick_methods if args.quick else list(DEFAULT_METHODS))
    seeds = args.seeds or ([0] if args.quick else [0, 1, 2])
    preset = "tiny" if args.quick else args.preset or "small"
    try:
        overrides = config.read_json(args.train_config) if args.train_config else None
        for m in methods:
            if m in gnn_study.METHODS:
                gnn_study.study_config(m, overrides, preset)
        # every input is checked before any work (and before a cluster starts)
        if is_cmu:
            slices = sorted(set(datasets), key=lambda s: int(s[5:]))
            conf = cmu.CMUConfig(local_features=args.local_features, global_features=args.global_features)
            out = (args.out or ROOT / "runs" / f"cmu-{'-'.join(slices)}").absolute()
            budgets = args.budgets or BUDGETS["tiny" if args.quick else "cmu"]
            cmu.check(args.data.absolute(), slices, conf)  # before the run folder exists
            ilp = kcover.KCoverConfig(
                max_nodes=args.ilp_max_nodes, time_limit=args.ilp_time_limit, solver=args.ilp_solver or "cbc"
            )
            with jobs.executor(args.jobs, args.scheduler) as parallel, locked_run(out):
                return cmu_run(
                    out, args.data.absolute(), slices, methods, budgets, seeds, overrides, ilp, conf, parallel
                )  # fmt: skip
        synth.world_config(preset, config=args.world_config)  # a bad config fails before anything is written
        tag = f"-{args.world_config.stem}" if args.world_config else ""
        out = (args.out or ROOT / "runs" / f"synthetic-{preset}-{args.world_seed}{tag}").absolute()
        budgets = args.budgets or BUDGETS[preset]
        ilp = kcover.KCoverConfig(
            max_nodes=args.ilp_max_nodes, time_limit=args.ilp_time_limit,
            solver=args.ilp_solver or ILP_SOLVERS.get(preset, "cbc"),
        )  # fmt: skip
        # a scheduler that is not there fails before any work; a second run on this folder is refused
        with jobs.executor(args.jobs, args.scheduler) as parallel, locked_run(out):
            synthetic_run(
                out, preset, args.world_seed, methods, budgets, seeds, args.world_config, overrides, ilp, parallel
            )  # fmt: skip
    except InputError as e:
        sys.exit(f"run_experiment: error: {e}")
    except RuntimeError as e:  # a failed stage or solve: one line, exit 1 (an input error is 2)
        print(f"run_experiment: failed: {e}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    try:
        with sigterm_as_interrupt():
            main()
    except KeyboardInterrupt as e:
        sig = signal.SIGTERM if isinstance(e, Terminated) else signal.SIGINT
        print(
            f"run_experiment: interrupted by {sig.name}; finished stages are kept: rerun to continue", file=sys.stderr
        )
        sys.exit(128 + sig)
