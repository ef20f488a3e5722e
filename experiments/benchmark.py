"""Benchmark every stage of the pipeline on the synthetic ``paper`` slice, in one run.

    python experiments/benchmark.py                          # the paper's slice size -> runs/benchmark
    python experiments/benchmark.py --scale 0.25,0.5,1,2     # the same at four sizes, with log-log slopes

Per size (the ``paper`` preset with its street, and so its images and points, scaled): generate the
world (``synth``), read the kapture map (``load``), build and save its graph with the kNN
(``graph``), one training epoch over all map images (``epoch``; random labels: they do not change the
cost), whole-map scoring (``score``, cold and warm), ILP(map) at two budgets with each solver
(``ilp``), the sparsified export of the larger budget's ``lp-round`` selection (``export``), and its
evaluation with the fast localizer on the held-out camera's queries (``localize``); at size 1 also
with kapture-localization's scripts (``localize-kapture``) for the ratio and the recall check.
Then on the full map: the matching of those queries against its float32 floor and the batched
reference (``match``), and their localization by the fast localizer (pycolmap, PoseLib) and by
kapture-localization's scripts at size 1 (``localize-full``), both from experiments/bench_matching.py.

Each stage runs in its own process: its time is the stage's work (imports excluded), its memory the
process's peak RSS (``os.wait4``). Finished stages are reused from ``OUT/scale-S/STAGE.json`` when the
benchmark is run again (``--fresh`` redoes them). Writes ``OUT/benchmark.json`` and ``OUT/benchmark.md``
(per-stage table, and with several sizes each stage's growth slope: log time over log #kpts).

May import: dglmapsparse (each stage in its own process).
"""

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Tuple

import numpy as np

HERE = Path(__file__).resolve().parent
PAPER_STREET = 234.0  # m: the paper preset's street, which gives its 1,404 images and 2.8 M kpts


@dataclass
class BenchConfig:
    seed: int = 0
    budgets: Tuple[int, ...] = (10000, 20000)  # ILP(map) points at size 1, scaled with the map
    solvers: Tuple[str, ...] = ("cbc", "highs", "lp-round")
    time_limit: float = 60.0  # s, each exact solver's safety stop: a solve still running then is reported as such
    max_nodes: int = 1000  # branch-and-bound nodes: the limit that decides a selection (kcover.MAX_NODES)
    # HiGHS does not check its clock everywhere in MIP presolve (ERGO-Code/HiGHS#1501): a stage past
    # this many times its limit is stopped and reported as such
    hard_limit_factor: float = 1.5
    test_camera: str = "cam1"
    method: str = "gat-sum"


def peak_gb(rusage):
    return rusage.ru_maxrss / 2**20  # KB on Linux


# ---------------------------------------------------------------- stages (each in its own process)


def stage_synth(d, scale, conf):
    from dglmapsparse import synth

    cfg = d / "world_config.json"
    cfg.write_text(json.dumps({"street_length": PAPER_STREET * scale}))
    t = time.perf_counter()
    summary = synth.main("paper", conf.seed, d / "world", config=cfg)
    return dict(seconds=time.perf_counter() - t, slice=summary.get("slice0", {}))


def stage_graph(d, scale, conf):
    import dgl  # noqa: F401  (imports are the process's, not the stage's)

    from dglmapsparse import graph, kapture_io

    t0 = time.perf_counter()
    kmap = kapture_io.load_map(d / "world" / "slice0" / "map")
    t1 = time.perf_counter()
    g, meta, _ = graph.build_graph(kmap)
    t2 = time.perf_counter()
    graph.save_graph(d / "graph", g, meta)
    t3 = time.perf_counter()
    sizes = {f"n_{nt}": g.num_nodes(nt) for nt in g.ntypes}
    return dict(seconds=t3 - t0, load_seconds=t1 - t0, build_seconds=t2 - t1, save_seconds=t3 - t2, **sizes)


def stage_epoch(d, scale, conf):
    import gnn_study
    import torch

    from dglmapsparse import graph, model, train

    tconf = gnn_study.study_config(conf.method)
    g, _ = graph.load_graph(d / "graph")
    rng = np.random.default_rng(conf.seed)
    label = torch.from_numpy((rng.random(g.num_nodes("point")) < 0.03).astype(np.float32))
    g.nodes["image"].data["split"][:] = 0  # every image in the training area: the costlier BCE
    data = train.SliceData.from_graph("bench", g, label)
    net = model.build(g.nodes["keypoint"].data["desc"].shape[1], tconf.model, conf.seed)
    opt = torch.optim.AdamW(net.parameters(), lr=tconf.lr)
    net.train()
    batches = train.epoch_batches([data], 0, conf.seed, tconf.images_per_step)
    t = time.perf_counter()
    for _, images, sample_seed in batches:
        loss, _, _ = train.step_loss(net, data, images, tconf, sample_seed)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return dict(seconds=time.perf_counter() - t, steps=len(batches), images_per_step=tconf.images_per_step)


def stage_score(d, scale, conf):
    import gnn_study
    import torch

    from dglmapsparse import graph, model

    t0 = time.perf_counter()
    inputs = graph.load_scoring_inputs(d / "graph")
    t1 = time.perf_counter()
    model_conf = gnn_study.study_config(conf.method).model
    x = model.point_inputs(inputs, model_conf.inputs, d / "graph")  # the descriptors' sums, and any season's
    net = model.build(x.shape[1], model_conf, conf.seed)
    runs = []
    for _ in range(3):
        t = time.perf_counter()
        scores = model.score_points(net, x, inputs["knn"])
        runs.append(time.perf_counter() - t)
    assert len(scores) == len(x)
    return dict(seconds=min(runs[1:]), cold_seconds=runs[0], read_seconds=t1 - t0, threads=torch.get_num_threads())


def ilp_budget(conf, scale, k):
    return int(round(conf.budgets[k] * scale))


def stage_ilp(d, scale, conf, solver, k):
    from dglmapsparse import kcover, select_points, sparsify

    n = ilp_budget(conf, scale, k)
    kconf = kcover.KCoverConfig(solver=solver, time_limit=conf.time_limit, max_nodes=conf.max_nodes)
    t = time.perf_counter()
    try:
        sel = select_points.select("ilp-map", d / "graph", n, kconf)
    except kcover.SolverTimeout:
        return dict(
            seconds=time.perf_counter() - t, total_seconds=time.perf_counter() - t, n_desired=n,
            status=f"still solving at the {conf.time_limit:g} s safety stop",
        )  # fmt: skip
    except kcover.NoSolution as e:
        return dict(
            seconds=e.build_seconds + e.solve_seconds,
            total_seconds=time.perf_counter() - t,
            n_desired=n,
            status=f"no solution: {e.problem}",
            build_seconds=e.build_seconds,
            solve_seconds=e.solve_seconds,
        )
    total = time.perf_counter() - t
    sparsify.write_selection(d / f"selection-{solver}-{n}.json", sel)
    keep = ("status", "objective", "bound", "gap", "build_seconds", "solve_seconds")
    info = {key: sel.info.get(key) for key in keep}
    # the K-Cover's own time: model build + solve (reading the graph's visibility is the graph's)
    return dict(seconds=info["build_seconds"] + info["solve_seconds"], total_seconds=total, n_desired=n, **info)


def stage_export(d, scale, conf):
    from dglmapsparse import sparsify

    n = ilp_budget(conf, scale, len(conf.budgets) - 1)
    t = time.perf_counter()
    sparsify.main(d / "world" / "slice0" / "map", d / f"selection-lp-round-{n}.json", d / "sparse")
    return dict(seconds=time.perf_counter() - t, n_points=n)


def stage_localize(d, scale, conf, localizer="fast", ransac="pycolmap"):
    from dglmapsparse import evaluate
    from dglmapsparse.localize import LocalizeConfig

    s = d / "world" / "slice0"
    out = d / f"eval-{localizer}-{ransac}"
    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    rec = evaluate.main(d / "sparse", s / "query", s / "pairs_query_map.txt", out, localizer,
                        conf=LocalizeConfig(ransac=ransac), sensors=[conf.test_camera])  # fmt: skip
    return dict(seconds=time.perf_counter() - t, recall=rec["recall"], n_queries=rec["n_queries"],
                n_localized=rec["n_localized"], n_kpts=rec["n_kpts"])  # fmt: skip


def stage_match(d, scale, conf):
    import bench_matching

    r = bench_matching.matching(d / "world" / "slice0", [conf.test_camera])
    return dict(seconds=r["seconds"]["float32"], **r)


def stage_localize_full(d, scale, conf):
    import bench_matching

    runs = bench_matching.localization(d / "world" / "slice0", [conf.test_camera], ("fast", "fast-poselib", "kapture"),
                                       d / "full")  # fmt: skip
    return dict(seconds=runs["fast"]["seconds"], runs=runs)


def run_stage(name, d, scale, conf):
    base, _, arg = name.partition(":")
    if base == "localize-full":
        return stage_localize_full(d, scale, conf)
    if base == "ilp":
        solver, k = arg.rsplit("@", 1)
        return stage_ilp(d, scale, conf, solver, int(k))
    if base == "localize-kapture":
        return stage_localize(d, scale, conf, "kapture")
    if base == "localize-poselib":
        return stage_localize(d, scale, conf, "fast", "poselib")
    return globals()[f"stage_{base}"](d, scale, conf)


# ---------------------------------------------------------------- the driver


def stage_names(conf, reference, exact):
    names = ["synth", "graph", "epoch", "score"]
    solvers = [s for s in conf.solvers if exact or s == "lp-round"]
    names += [f"ilp:{s}@{k}" for k in range(len(conf.budgets)) for s in solvers]
    names += ["export", "localize", "localize-poselib"] + (["localize-kapture"] if reference else [])
    names += ["match"] + (["localize-full"] if reference else [])  # the full map: matching's own costs
    return names


def child(name, d, scale, conf, log, hard_limit=None):
    """Run one stage in a fresh interpreter: (its JSON result, its peak RSS in GB)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--stage", name, "--stage-dir", str(d),
           "--stage-scale", str(scale), "--stage-config", json.dumps(asdict(conf))]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), str(HERE.parent), os.environ.get("PYTHONPATH", "")]))
    t = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
        while True:
            pid, status, rusage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if hard_limit and time.perf_counter() - t > hard_limit:
                proc.kill()
                _, status, rusage = os.wait4(proc.pid, 0)
                return dict(seconds=time.perf_counter() - t, status=f"stopped after {hard_limit:.0f} s"), peak_gb(
                    rusage
                )
            time.sleep(0.1)
    wall = time.perf_counter() - t
    lines = [x for x in Path(log).read_text().splitlines() if x.startswith("BENCH ")]
    if os.waitstatus_to_exitcode(status) != 0 or not lines:
        raise SystemExit(f"{log}: stage {name} failed (exit {os.waitstatus_to_exitcode(status)}); see the log")
    out = json.loads(lines[-1][len("BENCH ") :])
    out["process_seconds"] = wall
    return out, peak_gb(rusage)


def run_scale(out, scale, conf, reference, fresh, exact):
    d = out / f"scale-{scale:g}"
    d.mkdir(parents=True, exist_ok=True)
    results = {}
    for name in stage_names(conf, reference, exact):
        path = d / f"{name.replace(':', '-').replace('@', '-')}.json"
        if path.is_file() and not fresh:
            results[name] = json.loads(path.read_text())
            continue
        print(f"[scale {scale:g}] {name} ...", flush=True)
        limit = conf.time_limit * conf.hard_limit_factor + 30 if name.startswith("ilp:") else None
        r, peak = child(name, d, scale, conf, d / f"{path.stem}.log", limit)
        r["peak_gb"] = peak
        if name.startswith("ilp:"):
            r.setdefault("n_desired", ilp_budget(conf, scale, int(name.rsplit("@", 1)[1])))
        path.write_text(json.dumps(r, indent=1) + "\n")
        results[name] = r
        print(f"[scale {scale:g}] {name}: {r['seconds']:.2f} s, peak {peak:.2f} GB", flush=True)
    return results


ROWS = [  # (label, stage, key of the time)
    ("synthetic world generation", "synth", "seconds"),
    ("kapture loading (`kapture_io.load_map`)", "graph", "load_seconds"),
    ("graph construction (kNN, DGL, save)", "graph", "build+save"),
    ("one training epoch (all map images)", "epoch", "seconds"),
    ("whole-map scoring, warm (cold)", "score", "seconds"),
    ("sparsified export (`sparsify`)", "export", "seconds"),
    ("evaluation, fast localizer (pycolmap RANSAC, the default)", "localize", "seconds"),
    ("evaluation, fast localizer with `--ransac poselib`", "localize-poselib", "seconds"),
    ("evaluation, kapture-localization's scripts", "localize-kapture", "seconds"),
]


def row_seconds(results, stage, key):
    r = results.get(stage)
    if r is None:
        return None
    return r["build_seconds"] + r["save_seconds"] if key == "build+save" else r[key]


def slopes(by_scale):
    """Per row: the slope of log(time) against log(#kpts) over the sizes (least squares)."""
    kpts = {s: r["graph"]["n_keypoint"] for s, r in by_scale.items()}
    out = {}
    names = [(label, stage, key) for label, stage, key in ROWS] + [
        (f"ILP(map) {name[4:]}", name, "seconds")
        # the exact solvers stop at their time limit at this size: their time is the limit's
        for name in sorted({n for r in by_scale.values() for n in r if n.startswith("ilp:lp-round")})
    ]
    for label, stage, key in names:
        pts = [(kpts[s], row_seconds(r, stage, key)) for s, r in by_scale.items() if row_seconds(r, stage, key)]
        if len(pts) >= 2:
            x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
            out[label] = float(np.polyfit(x, y, 1)[0])
    return out


def fmt_s(x):
    return "—" if x is None else (f"{x:.2f} s" if x < 10 else f"{x:.0f} s")


def markdown(by_scale, machine):
    lines = [f"Machine: {machine}. Date: {time.strftime('%Y-%m-%d')}.", ""]
    for scale, r in by_scale.items():
        g = r["graph"]
        lines += [f"### size {scale:g}: {g['n_image']:,} images, {g['n_point']:,} points, {g['n_keypoint']:,} kpts", ""]
        lines += ["| stage | time | peak RSS | note |", "|---|---|---|---|"]
        for label, stage, key in ROWS:
            if stage not in r:
                continue
            x = r[stage]
            note = ""
            if stage == "score":
                note = f"cold {x['cold_seconds']:.2f} s; reading the saved inputs {x['read_seconds']:.2f} s"
            elif stage == "graph" and key == "load_seconds":
                note = "load + graph together: " + fmt_s(x["seconds"])
            elif stage.startswith("localize"):
                rec = " / ".join(f"{v:.3f}" for v in x["recall"].values())
                note = f"{x['n_queries']} queries, {x['n_kpts']:,} kpts, recall {rec}"
                if stage == "localize-kapture":
                    for other in ("localize", "localize-poselib"):
                        if other in r:
                            ratio = x["seconds"] / r[other]["seconds"]
                            diff = max(abs(r[other]["recall"][k] - v) for k, v in x["recall"].items())
                            note += f"; `{other}` {ratio:.1f}× quicker, recall within {diff:.3f}"
            elif stage == "epoch":
                note = f"{x['steps']} steps of {x['images_per_step']} images"
            lines.append(f"| {label} | {fmt_s(row_seconds(r, stage, key))} | {x['peak_gb']:.2f} GB | {note} |")
        if "match" in r and "localize-full" in r:
            import bench_matching

            lines += ["", *bench_matching.markdown_rows(r["match"], r["localize-full"]["runs"]), ""]
        for name, x in r.items():
            if name.startswith("ilp:"):
                solver, k = name[4:].rsplit("@", 1)
                gap = x.get("gap")
                note = x.get("status", "")
                if gap is not None:
                    note += f", gap {gap:.3%}, objective {x['objective']:.6g}"
                label = f"ILP(map) {solver}, {x.get('n_desired', '?'):,} points"
                lines.append(f"| {label} | {fmt_s(x['seconds'])} | {x['peak_gb']:.2f} GB | {note} |")
        lines.append("")
    if len(by_scale) > 1:
        lines += ["### growth slopes (log time / log #kpts)", "", "| stage | slope |", "|---|---|"]
        lines += [f"| {k} | {v:.2f} |" for k, v in slopes(by_scale).items()]
        lines.append("")
    return "\n".join(lines)


def machine():
    cpu = next((x.split(":", 1)[1].strip() for x in open("/proc/cpuinfo") if x.startswith("model name")), "?")
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GB, {platform.system()} {platform.release()}"


def main(out="runs/benchmark", scales=(1.0,), conf=None, reference=True, fresh=False, exact_at=(1.0,)):
    conf = conf or BenchConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    by_scale = {s: run_scale(out, s, conf, reference and s == 1.0, fresh, exact_at is None or s in exact_at)
                for s in scales}  # fmt: skip
    doc = dict(config=asdict(conf), machine=machine(), date=time.strftime("%Y-%m-%d"),
               results={f"{s:g}": r for s, r in by_scale.items()},
               slopes=slopes(by_scale) if len(by_scale) > 1 else {})  # fmt: skip
    (out / "benchmark.json").write_text(json.dumps(doc, indent=1) + "\n")
    text = markdown(by_scale, doc["machine"])
    (out / "benchmark.md").write_text(text + "\n")
    print(text)
    return doc


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/benchmark")
    parser.add_argument("--scale", default="1", help="comma-separated sizes relative to the paper slice")
    parser.add_argument(
        "--time-limit", type=float, default=BenchConfig.time_limit, help="exact ILP solvers' safety stop"
    )
    parser.add_argument("--no-reference", action="store_true", help="skip kapture-localization's localizer")
    parser.add_argument(
        "--exact-at",
        default="1",
        help="sizes at which the exact solvers (cbc, highs) run too, or 'all' (lp-round runs at every size): "
        "they stop at their time limit at these sizes, so their time does not grow with the map",
    )
    parser.add_argument("--fresh", action="store_true", help="redo stages finished by an earlier run")
    for name in ("stage", "stage-dir", "stage-scale", "stage-config"):  # the child's
        parser.add_argument(f"--{name}", help=argparse.SUPPRESS)
    return parser.parse_args(argv)


if __name__ == "__main__":
    args = parse_args()
    if args.stage:
        conf = BenchConfig(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(args.stage_config).items()}
        )
        result = run_stage(args.stage, Path(args.stage_dir), float(args.stage_scale), conf)
        print("BENCH " + json.dumps(result, default=float), flush=True)
    else:
        scales = tuple(float(x) for x in args.scale.split(","))
        exact_at = None if args.exact_at == "all" else tuple(float(x) for x in args.exact_at.split(","))
        main(args.out, scales, BenchConfig(time_limit=args.time_limit), not args.no_reference, args.fresh, exact_at)
