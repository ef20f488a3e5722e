"""Experiment driver: chains the pipeline stages and writes a report into a run folder.

Today the stages that exist are reading, COLMAP mapping and reference localization through
kapture-localization, graph building and per-image sampling; the default run exercises them on
the bundled kapture samples. The synthetic benchmark, the evaluation sweep and the baselines
are open issues and are reported as missing rather than faked.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from dglmapsparse import graph, localize_reference, sampler, triangulate

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = Path(os.environ.get("DGLMAPSPARSE_SAMPLES", ROOT.parent / "shared" / "data" / "kapture-samples"))
NOT_YET = [
    "synthetic long-term street benchmark (`dglmapsparse synth`)",
    "sparsified kapture export and recall-vs-#kpts evaluation",
    "K-Cover ILP labels and the Random / ILP(map) / ILP(query) baselines",
    "the GNN and its training",
]


def stage(name, out, fn, timings):
    """Run ``fn`` unless its output folder exists (outputs are written atomically)."""
    if Path(out).exists():
        print(f"[{name}] reusing {out}")
        return
    print(f"[{name}] ...", flush=True)
    t = time.perf_counter()
    fn()
    timings[name] = time.perf_counter() - t


def samples_run(out: Path):
    vg = SAMPLES / "virtual_gallery"
    if not (vg / "mapping").is_dir() or not (SAMPLES / "maupertuis").is_dir():
        sys.exit(f"run_experiment: kapture samples not found under {SAMPLES} (set DGLMAPSPARSE_SAMPLES)")
    lf = vg / "local_features" / "r2d2_500"
    feats = dict(
        keypoints=lf / "keypoints",
        descriptors=lf / "descriptors",
        global_features=vg / "global_features" / "AP-GeM-LM18" / "global_features",
    )
    timings = {}
    stage(
        "triangulate virtual_gallery",
        out / "vg_map",
        lambda: triangulate.main(vg / "mapping", out / "vg_map", **feats),
        timings,
    )
    stage(
        "localize virtual_gallery queries",
        out / "vg_queries",
        lambda: localize_reference.main(out / "vg_map", vg / "query", out / "vg_queries", **feats),
        timings,
    )
    stage(
        "graph virtual_gallery",
        out / "vg_graph",
        lambda: graph.main(
            out / "vg_map",
            out / "vg_graph",
            {"test": out / "vg_queries"},
            splits=["training_camera_0=train", "training_camera_1=test"],
        ),
        timings,
    )
    stage(
        "graph maupertuis",
        out / "maupertuis_graph",
        lambda: graph.main(SAMPLES / "maupertuis", out / "maupertuis_graph"),
        timings,
    )

    report = ["# dglmapsparse run on the bundled kapture samples", ""]
    stats = out / "vg_queries" / "eval" / "stats.txt"
    report += [
        "## virtual_gallery: reference localization (kapture-localization, COLMAP)",
        "",
        "```",
        stats.read_text().strip() if stats.is_file() else "no evaluation",
        "```",
        "",
    ]
    summary = {}
    for name in ("vg_graph", "maupertuis_graph"):
        g, meta = graph.load_graph(out / name)
        t = time.perf_counter()
        subs = [sampler.sample_image(g, i) for i in range(g.num_nodes("image"))]
        sample_s = (time.perf_counter() - t) / len(subs)
        counts = {f"{nt} nodes": g.num_nodes(nt) for nt in g.ntypes}
        counts.update({f"{et[1]} edges": g.num_edges(et) for et in g.canonical_etypes})
        per_image = np.array([[len(s.points), len(s.knn_points), len(s.keypoints)] for s in subs])
        summary[name] = dict(
            counts=counts,
            sample_seconds_per_image=sample_s,
            mean_points_per_image=per_image[:, 0].mean(),
            mean_knn_points_per_image=per_image[:, 1].mean(),
            mean_g1_keypoints_per_image=per_image[:, 2].mean(),
        )
        report += [f"## {name}", "", "| what | count |", "|---|---|"]
        report += [f"| {k} | {v} |" for k, v in counts.items()]
        report += [
            "",
            "Four-hop subgraph per image (mean over images): "
            f"{per_image[:, 0].mean():.0f} observed points, {per_image[:, 1].mean():.0f} with kNN, "
            f"{per_image[:, 2].mean():.0f} keypoints feeding g1; {sample_s * 1e3:.1f} ms per sample.",
            "",
        ]
    report += ["## Stage times (s)", ""] + [f"- {k}: {v:.1f}" for k, v in timings.items()] + [""]
    report += ["## Not there yet", ""] + [f"- {x}" for x in NOT_YET] + [""]
    (out / "report.md").write_text("\n".join(report))
    (out / "summary.json").write_text(json.dumps(dict(summary=summary, timings=timings), indent=1, default=float))
    print("\n".join(report))
    print(f"report: {out / 'report.md'}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("dataset", nargs="?", default="default", choices=["default", "samples", "slice4"])
    parser.add_argument("--out", type=Path, help="run folder (default: runs/<dataset>)")
    args = parser.parse_args(argv)
    if args.dataset == "slice4":
        sys.exit("run_experiment: the Extended CMU Seasons pipeline (slice4) is not implemented yet")
    if args.dataset == "default":
        print(
            "run_experiment: the embedded default (synthetic benchmark + baselines) is not implemented yet;\n"
            "running the stages that exist on the bundled kapture samples instead. Missing:\n  - "
            + "\n  - ".join(NOT_YET)
        )
    out = (args.out or ROOT / "runs" / "samples").absolute()
    out.mkdir(parents=True, exist_ok=True)
    samples_run(out)


if __name__ == "__main__":
    main()
