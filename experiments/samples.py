"""The bundled kapture samples through the real pipelines (``run_experiment.sh samples``).

virtual_gallery (the kapture-localization tutorial's R2D2 data): triangulated with
kapture-localization + COLMAP, its queries localized by kapture-localization's pipeline, then
its graph with them; maupertuis (a COLMAP/SIFT map) into a graph. Writes ``report.md`` (the
reference localization's statistics, graph sizes, four-hop subgraph sizes) and ``summary.json``.

May import: dglmapsparse, baselines.
"""

import os
import sys
import time
from pathlib import Path

import numpy as np
from baselines import stage

from dglmapsparse import graph, localize_reference, sampler, triangulate
from dglmapsparse.io_utils import to_json

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = Path(os.environ.get("DGLMAPSPARSE_SAMPLES", ROOT.parent / "shared" / "data" / "kapture-samples"))


def main(out: Path):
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
    (out / "report.md").write_text("\n".join(report))
    (out / "summary.json").write_text(to_json(dict(summary=summary, timings=timings), indent=1))
    print("\n".join(report))
    print(f"report: {out / 'report.md'}")
