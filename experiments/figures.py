"""The paper's figures and appendix table, from a run folder of experiments/run_experiment.py.

    python experiments/figures.py --run runs/synthetic-small-0

- ``fig5a_recall_vs_kpts.png``: recall against map size (#kpts) per test slice and averaged
  (each curve interpolated on a common grid, averaged over seeds, and over slices weighted by
  their queries), all methods, the three thresholds.
- ``fig5b_classification.png``: classification recall — the share of ILP(query)'s selected points
  (same budget) on the test area that a method keeps (``sklearn.metrics.recall_score``) —
  against coverage (kept points / all map points).
- ``fig6_matches.png``: histogram of the 2D–3D matches per test query, GATConv with and without
  L_KC (``gat-sum`` and ``gat-sum-bce-only``) at one budget.
- ``fig7_kept_points.png``: one test slice from above, the points each method keeps at one
  budget; on a synthetic slice coloured by their (hidden) true class — figures only, no method
  reads the truth file.
- ``graph_sizes`` (markdown): the appendix's per-slice graph sizes (nodes and edges by type) and
  the whole-map scoring time of each scored model.

May import: dglmapsparse, analysis, table1.
"""

import argparse
import json
from pathlib import Path

import analysis
import numpy as np
import table1

from dglmapsparse import evaluate, graph, select_points, sparsify, synth

KEYS = tuple(evaluate.THRESHOLDS)
PAPER_GRAPH_SIZES = table1.PAPER_GRAPH_SIZES


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, png):
    png = Path(png)
    tmp = png.with_name(f".{png.stem}.tmp.png")
    fig.savefig(tmp, dpi=100)
    tmp.replace(png)
    _plt().close(fig)


def _colours(methods):
    cycle = _plt().rcParams["axes.prop_cycle"].by_key()["color"]
    return {m: cycle[i % len(cycle)] for i, m in enumerate(methods)}


def _methods(records):
    present = {r["method"] for r in records} - {"full"}
    return [m for m in table1.ROWS if m in present]


def fig5a(records, png, n_grid=40):
    plt = _plt()
    sparse = [r for r in records if r["method"] != "full" and r["recall"]]
    slices = sorted({r["slice"] for r in sparse})
    methods = _methods(sparse)
    colour = _colours(methods)
    kpts = [r["n_kpts"] for r in sparse]
    grid = np.geomspace(min(kpts), max(kpts), n_grid)
    table_sizes = table1.sizes(records)
    panels = [(s, [r for r in sparse if r["slice"] == s]) for s in slices] + [("mean over test slices", sparse)]
    fig, axes = plt.subplots(len(panels), len(KEYS), figsize=(4.2 * len(KEYS), 3.2 * len(panels)), squeeze=False)
    for row, (title, rs) in zip(axes, panels):
        for ax, key in zip(row, KEYS):
            curves = evaluate.interpolate_recall(rs, grid, key)
            for m in methods:
                if m in curves:
                    ax.plot(grid, curves[m], c=colour[m], label=table1.ROWS[m])
            for x in table_sizes:
                ax.axvline(x, c="0.6", ls=":", lw=0.8)  # Table 1's sizes
            for r in records:
                if r["method"] == "full" and (r["slice"] == title or title.startswith("mean")):
                    ax.scatter([r["n_kpts"]], [r["recall"][key]], marker="*", c="k", s=50)
            ax.set_xscale("log")
            ax.set_ylim(0, 1)
            ax.grid(alpha=0.3)
            ax.set_title(f"{title}: ({table1.LABELS[key]})", fontsize=9)
            ax.set_xlabel("map size (#kpts)")
        row[0].set_ylabel("recall")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    _save(fig, png)


def _test_area(g):
    split = g.nodes["image"].data["split"].numpy()
    return select_points.map_visibility(g)[split == graph.SPLITS.index("test")].getnnz(axis=0) > 0


def classification(out, records):
    """[(method, budget, seed, slice, coverage, recall)] against ILP(query) at the same budget."""
    from sklearn.metrics import recall_score

    out = Path(out)
    rows = []
    for name in sorted({r["slice"] for r in records if r["method"] != "full"}):
        g, _ = graph.load_graph(out / "graphs" / name)
        area = _test_area(g)
        n, truths = g.num_nodes("point"), {}
        for r in records:
            if r["slice"] != name or r["method"] in ("full", "ilp-query"):
                continue
            ref = out / "selections" / name / f"ilp-query-{r['budget']}-s0.json"
            sel = out / "selections" / name / f"{r['method']}-{r['budget']}-s{r['seed']}.json"
            if not ref.is_file() or not sel.is_file():
                continue
            if r["budget"] not in truths:  # ILP(query)'s points at this budget, read once per slice
                truths[r["budget"]] = np.zeros(n, bool)
                truths[r["budget"]][sparsify.read_selection(ref).points] = True
            truth, kept = truths[r["budget"]], np.zeros(n, bool)
            kept[sparsify.read_selection(sel).points] = True
            if not truth[area].any():
                continue
            rec = recall_score(truth[area], kept[area], zero_division=0)
            rows.append((r["method"], r["budget"], r["seed"], name, kept.sum() / n, rec))
    return rows


def fig5b(out, records, png):
    plt = _plt()
    rows = classification(out, records)
    methods = [m for m in _methods(records) if m != "ilp-query"]
    colour = _colours(_methods(records))
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for m in methods:
        budgets = sorted({b for mm, b, *_ in rows if mm == m})
        cov = [np.mean([c for mm, b, _, _, c, _ in rows if mm == m and b == bb]) for bb in budgets]
        rec = [np.mean([x for mm, b, _, _, _, x in rows if mm == m and b == bb]) for bb in budgets]
        ax.plot(cov, rec, "o-", c=colour[m], label=table1.ROWS[m], ms=3)
    ax.set_xscale("log")
    ax.set_xlabel("coverage (kept points / all map points)")
    ax.set_ylabel("classification recall (ILP(query)'s points kept)")
    ax.set_title("test area, mean over test slices and seeds", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, png)
    return rows


def matched(records, method, budget, seed):
    """2D–3D matches of every test query of the ``method`` run at ``budget`` (all test slices)."""
    counts = []
    for r in records:
        if (r["method"], r["budget"], r["seed"]) == (method, budget, seed):
            doc = json.loads((Path(r["eval"]) / "results.json").read_text())
            counts += [q["n_matches"] for q in doc["queries"]]
    return np.array(counts)


def fig6(records, png, budget, seed=0, methods=("gat-sum", "gat-sum-bce-only")):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    stats = {}
    data = {m: matched(records, m, budget, seed) for m in methods}
    top = max([d.max() for d in data.values() if len(d)] + [1])
    bins = np.arange(0, top + 2, max(1, int(np.ceil((top + 1) / 40))))  # whole matches per bin
    for m, d in data.items():
        if len(d):
            ax.hist(d, bins=bins, histtype="step", lw=1.5, label=f"{table1.ROWS[m]}: median {np.median(d):.0f}")
            stats[m] = dict(median=float(np.median(d)), below_5=float((d < 5).mean()), n=len(d))
    ax.set_xlabel("2D–3D matches per test query")
    ax.set_ylabel("queries")
    ax.set_title(f"budget {budget} points, seed {seed}", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, png)
    return stats


def fig7(out, world, records, name, budget, png, seed=0):
    plt = _plt()
    out = Path(out)
    g, _ = graph.load_graph(out / "graphs" / name)
    xyz = g.nodes["point"].data["xyz"].numpy()
    cls = analysis.map_classes(world, name) if world else None
    methods = [m for m in _methods(records) if (out / "selections" / name / f"{m}-{budget}-s{seed}.json").is_file()]
    fig, axes = plt.subplots(
        len(methods) + 1, 1, figsize=(12, 1.9 * (len(methods) + 1)), sharex=True, sharey=True, squeeze=False
    )
    panels = [("the full map", np.arange(len(xyz)))]
    for m in methods:
        panels.append(
            (table1.ROWS[m], sparsify.read_selection(out / "selections" / name / f"{m}-{budget}-s{seed}.json").points)
        )
    for (title, ids), ax in zip(panels, axes[:, 0]):
        ids = np.asarray(ids, dtype=np.int64)
        if cls is None:
            ax.scatter(xyz[ids, 0], xyz[ids, 1], s=1, c="k")
        else:
            from dglmapsparse.plot_world import COLOURS

            for i, c in enumerate(synth.CLASSES):
                m = ids[cls[ids] == i]
                ax.scatter(xyz[m, 0], xyz[m, 1], s=1 if title == "the full map" else 3, c=COLOURS[c], label=c)
        ax.set_title(f"{title} ({len(ids)} points)", fontsize=8, loc="left")
        ax.set_ylim(xyz[:, 1].min() - 1, xyz[:, 1].max() + 1)
    if cls is not None:
        axes[0, 0].legend(fontsize=6, markerscale=4, ncol=len(synth.CLASSES), loc="upper right")
    axes[-1, 0].set_xlabel("x (m)")
    fig.suptitle(f"{name} from above, {budget} points per method", fontsize=9)
    fig.tight_layout()
    _save(fig, png)


def graph_sizes(out, slices):
    """Markdown: nodes and edges by type per slice (the appendix's table), and scoring time."""
    out = Path(out)
    lines = ["| slice | points | keypoints | images | keypoints per image | visibility edges | kNN edges |"
             " containing edges | whole-map scoring s (per model, over seeds) |", "|---" * 9 + "|"]  # fmt: skip
    for name in slices:
        g, _ = graph.load_graph(out / "graphs" / name)
        times = {}
        for path in sorted((out / "scores" / name).glob("*.npz")):
            with np.load(path) as z:
                times.setdefault(path.stem.rsplit("-s", 1)[0], []).append(json.loads(str(z["info"]))["seconds"])
        scored = ", ".join(
            f"{m} {min(t):.2f}–{max(t):.2f}" if len(t) > 1 else f"{m} {t[0]:.2f}" for m, t in times.items()
        )
        cells = [g.num_nodes(t) for t in ("point", "keypoint", "image")]
        cells += [round(cells[1] / max(cells[2], 1))]
        cells += [g.num_edges(e) for e in (graph.VISIBILITY, graph.KNN, graph.CONTAINING)]
        lines.append(f"| {name} | " + " | ".join(f"{c:,}" for c in cells) + f" | {scored or '– (not scored)'} |")
    lines += ["", "(kNN edges include one self-loop per point; keypoints = visibility = containing edges.)"]
    paper = json.loads(PAPER_GRAPH_SIZES.read_text())
    col = {c: np.array([row[i] for row in paper["rows"]], float) for i, c in enumerate(paper["columns"])}
    per_image = col["V_k"] / col["V_m"]
    lines += [
        "",
        f"The paper's {len(per_image)} test slices (data/paper/graph_sizes.json): points {col['V_p'].min():,.0f}–"
        f"{col['V_p'].max():,.0f}, keypoints {col['V_k'].min():,.0f}–{col['V_k'].max():,.0f}, map images "
        f"{col['V_m'].min():,.0f}–{col['V_m'].max():,.0f}, keypoints per image {per_image.min():,.0f}–"
        f"{per_image.max():,.0f}, whole-map processing {col['time_ms'].min() / 1e3:.1f}–"
        f"{col['time_ms'].max() / 1e3:.1f} s (its GPU).",
    ]
    return lines


def main(out, world=None, budget=None, seed=0):
    """Every figure into ``out``; returns the report's lines."""
    out = Path(out)
    records = json.loads((out / "results.json").read_text())
    sparse = [r for r in records if r["method"] != "full"]
    if not sparse:
        return []
    test = sorted({r["slice"] for r in sparse})
    budgets = sorted({r["budget"] for r in sparse})
    budget = budget or budgets[min(2, len(budgets) - 1)]
    lines = ["## The paper's figures", ""]
    fig5a(records, out / "fig5a_recall_vs_kpts.png")
    lines += [
        "Fig. 5(a): recall against map size, per test slice and averaged:",
        "",
        "![](fig5a_recall_vs_kpts.png)",
        "",
    ]
    rows = fig5b(out, records, out / "fig5b_classification.png")
    lines += [
        "Fig. 5(b): classification recall (the share of ILP(query)'s points, same budget, that a method keeps"
        " on the test area) against coverage:",
        "",
        "![](fig5b_classification.png)",
        "",
        "| method | " + " | ".join(f"{b} points" for b in budgets) + " |",
        "|---" * (len(budgets) + 1) + "|",
    ]
    for m in _methods(records):
        vals = [[x for mm, bb, *_, x in rows if mm == m and bb == b] for b in budgets]
        if any(vals):
            lines.append(f"| {table1.ROWS[m]} | " + " | ".join(f"{np.mean(v):.3f}" if v else "–" for v in vals) + " |")
    lines.append("")
    stats = fig6(records, out / "fig6_matches.png", budget, seed)
    if stats:
        lines += [
            f"Fig. 6: 2D–3D matches per test query at {budget} points (seed {seed}):",
            "",
            "![](fig6_matches.png)",
            "",
        ]
        lines += [f"- {table1.ROWS[m]}: median {s['median']:.0f} matches, {s['below_5']:.1%} of {s['n']} queries"
                  " with fewer than 5" for m, s in stats.items()]  # fmt: skip
        lines.append("")
    fig7(out, world, records, test[0], budget, out / "fig7_kept_points.png", seed)
    lines += [
        f"Fig. 7: {test[0]} from above, the points each method keeps at {budget}:",
        "",
        "![](fig7_kept_points.png)",
        "",
    ]
    slices = sorted(p.name for p in (out / "graphs").iterdir() if p.is_dir())
    lines += ["Graph sizes per slice (the appendix's table) and whole-map scoring time:", ""]
    lines += graph_sizes(out, slices) + [""]
    return lines


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, type=Path, help="a run folder of experiments/run_experiment.py")
    parser.add_argument("--budget", type=int, help="the budget of Fig. 6 and 7 (default: the third)")
    args = parser.parse_args()
    world = args.run / "world" if (args.run / "world").is_dir() else None
    print("\n".join(main(args.run, world, args.budget)))
