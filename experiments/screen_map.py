"""What ILP(map) keeps on a world config, without localizing anything: a map-side screen (issue 36).

    python experiments/screen_map.py --world-config data/calibration/probe-Z17.json --seed 900 \
        --slice slice2 [--fractions 0.004,0.008,0.016,0.03] [--out runs/screen-Z17]

It writes one slice of the world (``calibrate.write_world``), camera 1's map of it (the paper's
test map, ``baselines.camera_slice``), its graph, and ILP(map)'s selections at the given shares of
the points. Then it prints the map's size (points, observations per point, kpts per map image),
each class's share of the map's kpts, and per selection its kpts, mean track length and the
kpts-weighted share of stable (facade, pole) and foliage points, the kpts-weighted depth (from the
observing map cameras) and the share of kpts beyond 20 m, for the map and each selection. A run
takes minutes where a calibration takes most of an hour, because ILP(map) reads the map alone. So a
knob of the map side (``saliency``, ``detect``, densities, ``camera_yaw_deg``) can be read for what
ILP(map) makes of it before a full calibration (docs/synthetic-world.md, "Z15-Z18"). A rerun on
the same ``--out`` reuses every stage.

An analysis script: it reads the slice's ``truth/world.npz`` (the class of every map point), which
no method may read. No GNN runs here.

May import: dglmapsparse, analysis, baselines, calibrate.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from analysis import graph_classes, point_geometry
from baselines import camera_slice
from calibrate import camera_topk, write_world

from dglmapsparse import graph, select_points, sparsify, synth
from dglmapsparse.io_utils import InputError

FRACTIONS = (0.004, 0.008, 0.016, 0.03)  # of the points: about 1.2, 2.4, 4.5 and 7.9 % of the kpts on dense


def main(config, seed, slice_name, out, preset="dense", fractions=FRACTIONS):
    """The screen's numbers (a dict) and its lines, printed."""
    out = Path(out)
    world, sl, gdir = out / "world", out / "camera_maps" / slice_name, out / "graphs" / slice_name
    if not world.exists():
        write_world(world, preset, seed, None, config, only=[slice_name])
    if not sl.exists():
        camera_slice(world / slice_name, sl, "cam1", camera_topk(json.loads((world / "world.json").read_text())))
    if not gdir.exists():
        graph.main(sl / "map", gdir, {}, splits=["cam1=test"])
    cls = graph_classes(out, slice_name)
    count, depth, _, visibility = point_geometry(gdir)
    kpts, n_images = int(count.sum()), visibility.shape[0]
    shares = {c: float(count[cls == k].sum() / kpts) for k, c in enumerate(synth.CLASSES)}
    report = dict(points=len(count), obs_per_point=kpts / len(count), kpts_per_image=kpts / n_images, shares=shares,
                  depth=float((count * depth).sum() / kpts), far=float(count[depth > 20].sum() / kpts))  # fmt: skip
    lines = [f"{config or preset}, world seed {seed}, {slice_name}, camera 1's map: {len(count):,} points, "
             f"{report['obs_per_point']:.2f} observations per point, {report['kpts_per_image']:,.0f} kpts per map "
             "image; kpts " + ", ".join(f"{c} {s:.2f}" for c, s in shares.items())
             + f"; depth {report['depth']:.1f} m, beyond 20 m {report['far']:.2f}"]  # fmt: skip
    head = ["ILP(map)", "kpts", "% of the map's", "track length", "stable share", "foliage share", "depth (m)",
            "beyond 20 m"]  # fmt: skip
    lines += ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    report["selections"] = []
    for fraction in fractions:
        budget = max(1, int(round(fraction * len(count))))
        sel = out / "selections" / slice_name / f"ilp-map-{budget}-s0.json"
        if not sel.exists():
            select_points.main("ilp-map", gdir, budget, sel, None, 0)
        ids = np.asarray(sparsify.read_selection(sel).points, dtype=np.int64)
        w = count[ids]
        row = dict(points=budget, kpts=int(w.sum()), track=float(w.mean()),
                   stable=float(w[np.isin(cls[ids], (synth.FACADE, synth.POLE))].sum() / w.sum()),
                   foliage=float(w[cls[ids] == synth.FOLIAGE].sum() / w.sum()),
                   depth=float((w * depth[ids]).sum() / w.sum()),
                   far=float(w[depth[ids] > 20].sum() / w.sum()))  # fmt: skip
        report["selections"].append(row)
        lines.append(f"| {budget:,} points | {row['kpts']:,} | {100 * row['kpts'] / kpts:.2f} | {row['track']:.1f} | "
                     f"{row['stable']:.2f} | {row['foliage']:.2f} | {row['depth']:.1f} | "
                     f"{row['far']:.2f} |")  # fmt: skip
    print("\n".join(lines), flush=True)
    return report


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world-config", help="JSON overrides of the world (see dglmapsparse synth --config)")
    parser.add_argument("--preset", default="dense", choices=sorted(synth.PRESETS))
    parser.add_argument("--seed", type=int, default=900, help="world seed")
    parser.add_argument("--slice", default="slice2", help="the slice to write and screen")
    parser.add_argument("--fractions", type=lambda s: [float(v) for v in s.split(",")], default=list(FRACTIONS),
                        help="ILP(map)'s budgets, as shares of the map's points")  # fmt: skip
    parser.add_argument("--out", type=Path, help="folder of the screen's stages (default: runs/screen-CONFIG-SEED)")
    args = parser.parse_args()
    stem = Path(args.world_config).stem if args.world_config else args.preset
    try:
        main(args.world_config, args.seed, args.slice, args.out or Path("runs") / f"screen-{stem}-{args.seed}",
             args.preset, args.fractions)  # fmt: skip
    except InputError as e:
        sys.exit(f"screen_map: error: {e}")
