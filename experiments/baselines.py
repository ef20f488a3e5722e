"""The baselines study of one synthetic (or any kapture) benchmark, stage by stage.

Per slice: localize the training queries (camera 0) and the held-out queries (camera 1) on the
full map, build the graph with both query sets, write the K-Cover labels; then, on the test
slices, for each method × budget × seed: select → sparsify → evaluate (fast localizer) the test
queries. Every stage writes its output atomically and is skipped when that output exists.
``collect`` gathers the records into ``results.json``; ``report`` draws recall against #kpts and
writes the markdown tables.

May import: dglmapsparse, jobs.
"""

import json
import shutil
import time
from pathlib import Path

import kapture.io.csv as kcsv
import numpy as np

from dglmapsparse import evaluate, graph, kcover, labels, localize, pairs, select_points, sparsify
from dglmapsparse.io_utils import atomic_dir, to_json

DETERMINISTIC = {"ilp-map", "ilp-query"}  # run once, with the first seed
CAMERAS = ("cam0", "cam1")  # the training camera, the held-out camera (synthetic names; CMU's are c0, c1)
RECORD_KEYS = (
    "method", "slice", "seed", "budget", "n_points", "n_kpts", "n_map_images", "recall", "n_queries", "n_localized"
)  # fmt: skip


def stage(name, out, fn, timings):
    """Run ``fn`` unless its output exists (outputs are written atomically)."""
    if Path(out).exists():
        print(f"[{name}] reusing {out}")
        return False
    print(f"[{name}] ...", flush=True)
    t = time.perf_counter()
    fn()
    timings[name] = round(time.perf_counter() - t, 1)
    return True


def prepare_slice(out, slice_dir, name, held_out, timings, n_labels=500, cameras=CAMERAS, label_ilp=None):
    """Localized query sets, the graph with them, and the labels of one slice (K-Cover on the
    training queries, solved as ``label_ilp`` says: the study's solver and time limit; none when
    ``n_labels`` is 0: the baselines do not need them); returns the graph."""
    loc = out / "localized" / name
    pairs = slice_dir / "pairs_query_map.txt"
    for split, cam in (("train", cameras[0]), (held_out, cameras[1])):
        stage(
            f"localize {name} {split} queries ({cam}) on the full map",
            loc / split,
            lambda: localize.main(slice_dir / "map", slice_dir / "query", pairs, loc / split, sensors=[cam]),
            timings,
        )
    gdir = out / "graphs" / name
    stage(
        f"graph {name}",
        gdir,
        lambda: graph.main(
            slice_dir / "map", gdir, {"train": loc / "train", held_out: loc / held_out},
            splits=[f"{cameras[0]}=train", f"{cameras[1]}={held_out}"],
        ),  # fmt: skip
        timings,
    )
    if n_labels and not (gdir / "labels_train.npz").exists():
        t = time.perf_counter()
        labels.main(gdir, "train", n_labels, label_ilp or kcover.KCoverConfig())
        timings[f"label {name}"] = round(time.perf_counter() - t, 1)
    return gdir


def camera_slice(slice_dir, out, camera, topk=None):
    """A slice folder at ``out`` whose map is the map of ``camera``'s images (``sparsify
    --sensors``, the paper's spatial split), the slice's queries (a link) and the query-map pairs
    retrieved anew among that map's images (top ``topk``, kapture-localization's pairing), or with
    no ``topk`` (a world paired by true poses) the slice's pairs to those images."""
    slice_dir = Path(slice_dir)
    with atomic_dir(out) as tmp:
        sparsify.camera_map(slice_dir / "map", [camera], tmp / "map")
        (tmp / "query").symlink_to((slice_dir / "query").absolute())
        if topk:
            rows = pairs.retrieve(tmp / "query", tmp / "map", topk)
        else:
            names = set(json.loads((tmp / "map" / sparsify.CAMERA_MAP).read_text())["images"])
            with open(slice_dir / "pairs_query_map.txt") as f:
                rows = [row for row in kcsv.table_from_file(f) if row[1] in names]
        pairs.write_table(tmp / "pairs_query_map.txt", rows)
    return out


def evaluate_slice(out, slice_dir, name, gdir, methods, budgets, seeds, conf, timings, camera=CAMERAS[1],
                   queries="test", variant=""):  # fmt: skip
    """Full map, then every method × budget × seed on the slice's test queries (camera 1).
    ``queries``: the graph's query set ILP(query) selects on; ``variant``: added to each selection's
    tag (``METHOD{variant}-BUDGET-sSEED``), so that selections on another query set sit beside."""
    pairs = slice_dir / "pairs_query_map.txt"
    evals = out / "evals" / name
    stage(
        f"evaluate {name} full map",
        evals / "full",
        lambda: evaluate.main(
            slice_dir / "map", slice_dir / "query", pairs, evals / "full", labels={"slice": name}, sensors=[camera]
        ),
        timings,
    )
    for budget in budgets:
        for method in methods:
            for seed in seeds[:1] if method in DETERMINISTIC else seeds:
                tag = f"{method}{variant}-{budget}-s{seed}"
                if (evals / tag).exists():
                    continue
                sel = out / "selections" / name / f"{tag}.json"
                stage(
                    f"select {name} {tag}",
                    sel,
                    lambda: select_points.main(method, gdir, budget, sel, conf, seed, queries=queries),
                    timings,
                )
                sparsify_evaluate(out, slice_dir, name, tag, sel, timings, camera)


def sparsify_evaluate(out, slice_dir, name, tag, selection, timings, camera=CAMERAS[1]):
    """Sparsify the slice's map by ``selection`` and evaluate its test queries (camera 1) on it."""
    sparse = out / "tmp" / name / tag
    t = time.perf_counter()
    sparsify.main(slice_dir / "map", selection, sparse)
    evaluate.main(
        sparse, slice_dir / "query", slice_dir / "pairs_query_map.txt", out / "evals" / name / tag,
        labels={"slice": name}, sensors=[camera],
    )  # fmt: skip
    shutil.rmtree(sparse)  # sparsified maps are cheap to rebuild from the selection
    timings[f"sparsify+evaluate {name} {tag}"] = round(time.perf_counter() - t, 1)


def ilp_fields(selection):
    """The K-Cover solve behind a selection file: its status ("optimal", "node limit",
    "lp-rounded") and gap, None for a selection no ILP made (random, the paper's GNN rule)."""
    info = json.loads(Path(selection).read_text())["info"] if Path(selection).is_file() else {}
    if "status" not in info:
        return dict(ilp_status=None, ilp_gap=None)
    return dict(ilp_status=info["status"], ilp_gap=info["gap"])


def collect(out):
    """``results.json``: one record per method × slice × seed × budget (and the full maps), with
    the ILP's status and gap where one made the selection."""
    records = []
    for path in sorted((out / "evals").glob("*/*/results.json")):
        rec = json.loads(path.read_text())
        row = {k: rec.get(k) for k in RECORD_KEYS}
        row["localizer"], row["seconds"], row["eval"] = rec["localizer"], rec["seconds"], str(path.parent)
        row["mean_matches"] = float(np.mean([q["n_matches"] for q in rec["queries"]]))
        if row["method"] != "full":
            row.update(ilp_fields(out / "selections" / path.parent.parent.name / f"{path.parent.name}.json"))
        records.append(row)
    (out / "results.json").write_text(to_json(records, indent=1) + "\n")
    return records


def missing_records(records, methods, budgets, seeds, test_slices):
    """The (method, slice, seed, budget) the study must have recorded and has not (the full maps
    too: one per test slice)."""
    got = {(r["method"], r["slice"], r["seed"], r["budget"]) for r in records}
    got |= {("full", r["slice"], None, None) for r in records if r["method"] == "full"}
    want = [("full", name, None, None) for name in test_slices]
    for m in methods:
        for seed in seeds[:1] if m in DETERMINISTIC else seeds:
            want += [(m, name, seed, b) for name in test_slices for b in budgets]
    return [w for w in want if w not in got]


def plot(records, png):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(evaluate.THRESHOLDS)
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 4), sharey=True)
    methods = sorted({r["method"] for r in records if r["method"] != "full"})
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    # more methods than colours: the colours repeat with dashed lines
    colours = {m: cycle[i % len(cycle)] for i, m in enumerate(methods)}
    styles = {m: "o-" if i < len(cycle) else "o--" for i, m in enumerate(methods)}
    for ax, key in zip(axes, keys):
        for (method, sl, seed), rs in _curves(records).items():
            if method == "full":
                ax.scatter([r["n_kpts"] for r in rs], [r["recall"][key] for r in rs], marker="*", c="k", s=60)
                continue
            rs = sorted(rs, key=lambda r: r["n_kpts"])
            label = method if (sl, seed) == _first(records, method) else None
            xy = [r["n_kpts"] for r in rs], [r["recall"][key] for r in rs]
            ax.plot(*xy, styles[method], c=colours[method], alpha=0.7, label=label)
        ax.set_xscale("log")
        ax.set_xlabel("map size (#kpts)")
        ax.set_title(f"recall {key.replace('_', ', ').replace('m,', ' m,').replace('deg', '°')}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("recall (test queries)")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def _curves(records):
    curves = {}
    for r in records:
        curves.setdefault((r["method"], r["slice"], r["seed"]), []).append(r)
    return curves


def _first(records, method):
    return min((r["slice"], r["seed"]) for r in records if r["method"] == method)


def table_sizes(records, n=4, upper_from=None):
    """Table 1 style map sizes: ``n`` round #kpts spread geometrically over the range that every
    (method, slice, seed) curve covers, so each curve is interpolated, never extrapolated.
    ``upper_from`` takes the range's upper end from that method's curves only (for runs whose
    other curves stop early on purpose)."""
    curves = _curves([r for r in records if r["method"] != "full" and r["recall"]])
    lo = max(min(r["n_kpts"] for r in rs) for rs in curves.values())
    hi = min(max(r["n_kpts"] for r in rs) for key, rs in curves.items() if upper_from in (None, key[0]))
    lo, hi = np.ceil(lo / 100) * 100, np.floor(hi / 100) * 100  # round numbers inside the range
    at = np.unique(np.round(np.geomspace(lo, hi, n), -2)) if hi > lo else np.array([])
    return np.clip(at, lo, hi)


def tables(records, budgets, methods):
    """Markdown: recall per method and budget, weighted over test slices (Table 1: ``table1.py``)."""
    keys = list(evaluate.THRESHOLDS)
    lines = ["| method | budget (points) | #kpts (mean) | " + " | ".join(keys) + " | runs |"]
    lines.append("|---" * (len(keys) + 4) + "|")
    for budget in budgets:
        for method in methods:
            rs = [r for r in records if r["method"] == method and r["budget"] == budget and r["recall"]]
            if not rs:
                continue
            w = np.array([r["n_queries"] for r in rs], dtype=float)
            rec = [np.average([r["recall"][k] for r in rs], weights=w) for k in keys]
            kpts = np.mean([r["n_kpts"] for r in rs])
            lines.append(
                f"| {method} | {budget} | {kpts:,.0f} | " + " | ".join(f"{v:.3f}" for v in rec) + f" | {len(rs)} |"
            )
    full = [r for r in records if r["method"] == "full"]
    if full:
        w = np.array([r["n_queries"] for r in full], dtype=float)
        rec = [np.average([r["recall"][k] for r in full], weights=w) for k in keys]
        kpts = np.mean([r["n_kpts"] for r in full])
        lines.append(f"| full map | all | {kpts:,.0f} | " + " | ".join(f"{v:.3f}" for v in rec) + f" | {len(full)} |")
    return lines


def summarize(timings):
    """Stage times with the per-selection ones summed: {stage: s}."""
    out = {}
    for name, seconds in timings.items():
        words = name.split()
        if words[0] in ("select", "sparsify+evaluate"):
            n = sum(1 for k in timings if k.split()[:2] == words[:2])
            name = f"{words[0]} {words[1]} ({n} selections)"
        out[name] = out.get(name, 0.0) + seconds
    return out


def validation_slice(slices):
    """The synthetic benchmark's rule: its first slice validates, unless it is the only one."""
    return slices[0] if len(slices) > 1 else None


def prepare_task(out, slice_dir, name, held_out, cameras, label_ilp):
    """``prepare_slice`` as a task (``jobs``): returns its stage times."""
    timings = {}
    prepare_slice(out, slice_dir, name, held_out, timings, cameras=cameras, label_ilp=label_ilp)
    return timings


def evaluate_task(out, slice_dir, name, methods, budgets, seeds, conf, camera, prepared=None):
    """``evaluate_slice`` as a task, once ``prepared`` (the slice's ``prepare_task``) is done."""
    timings = {}
    evaluate_slice(out, slice_dir, name, out / "graphs" / name, methods, budgets, seeds, conf, timings, camera)
    return timings


def submit(jobs, out, world, slices, methods, budgets, seeds, conf, val_slice=None, cameras=CAMERAS):
    """Each slice's preparation, then its baselines, as tasks of ``jobs`` (``jobs.py``); returns
    ({slice: its preparation}, every task)."""
    prepared, tasks = {}, []
    for name in slices:
        held_out = "val" if name == val_slice else "test"
        args = (out, world / name, name, held_out, cameras, conf)
        prepared[name] = jobs.submit(prepare_task, *args, key=f"prepare-{name}")
        tasks.append(prepared[name])
        if held_out == "test":
            args = (out, world / name, name, methods, budgets, seeds, conf, cameras[1], prepared[name])
            tasks.append(jobs.submit(evaluate_task, *args, key=f"baselines-{name}"))
    return prepared, tasks


def run(out, world, slices, methods, budgets, seeds, conf=None, timings=None, val_slice=None, cameras=CAMERAS):
    """The baselines on ``world``'s slices (``val_slice`` validates, the others are tested), one
    after the other; the caller gathers ``collect(out)`` once every method has run."""
    from jobs import Sequential, merge_timings

    conf = conf or kcover.KCoverConfig()
    timings = {} if timings is None else timings
    jobs = Sequential()
    merge_timings(timings, jobs.gather(submit(jobs, out, world, slices, methods, budgets, seeds, conf, val_slice,
                                              cameras)[1]))  # fmt: skip
    shutil.rmtree(out / "tmp", ignore_errors=True)
    return timings


def test_query_inliers(gdir):
    """Per point of the graph at ``gdir``, how many test queries hold it as an inlier on the full
    map; and the test queries' arrays (``queries_test.npz``)."""
    q = graph.load_query_arrays(gdir, "test")
    return np.bincount(q["point"], minlength=graph.load_meta(gdir)["n_points"]), q


def oracle_ceiling(gdir, fractions):
    # ILP(query) below K points per query keeps the points with the most test-query inliers; Random
    # keeps the mean: their ratio bounds what knowing the test queries buys (issue 36)
    """[(share of the kpts, points, top points' test-query inliers per kpt / the map's, test-query
    inliers they keep per query)]: the points with the most test-query inliers first (ties by id)."""
    count = graph.load_graph(gdir)[0].nodes["point"].data["n_obs"].numpy()
    m, q = test_query_inliers(gdir)
    order = np.lexsort((np.arange(len(m)), -m))
    kpts = np.cumsum(count[order])
    mean = m.sum() / max(count.sum(), 1)
    rows = []
    for f in fractions:
        top = order[kpts <= f * count.sum()]
        ratio = m[top].sum() / max(count[top].sum(), 1) / mean if mean else float("nan")
        rows.append((float(f), int(len(top)), float(ratio), float(m[top].sum() / max(len(q["image_names"]), 1))))
    return rows
