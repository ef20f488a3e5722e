"""What the selections of a study run keep, and why they localize or not (analysis only).

    python experiments/analysis.py --run runs/synthetic-small-0 [--slices slice1,slice2] [--budgets 125,250] \
        [--methods gat-sum,gat-sum+top]

An analysis script: it reads each slice's ``truth/world.npz`` (the hidden class of every map
point), which no method may read. Per test slice and selection it reports the class mix of the
kept points, their observations (``kpts``: the sparsified map's size), the share of them that
the test camera's map images observe (``on cam1 side``), the share of those images left without
any (``cam1 images empty``), their mean track length and mean depth (distance from the map
cameras that observe them), and from the evaluation the share of test queries localized and their median 2D-3D matches.

``--oracle`` reports instead what ILP(query) knows and the others do not (issue 36): per class, the
share of the map's points, observations and test-query inliers (the test queries' inlier 2D-3D
matches on the full map, ``queries_test.npz``); how many test-query inliers per kept keypoint the
points with the most of them hold, against the map's mean, at given shares of the kpts (the
ceiling on ILP(query)'s advantage over Random); per selection, the test-query inliers it keeps per
query and per kept point (and the query sessions they come from); and each selection's recall if
a query registered only with at least ``--min-inliers`` inliers (COLMAP's ``image_registrator``
defaults ask 30, ``kapture_pycolmap_localize.py`` none).

``--recovered TAG`` localizes the test queries once more on selection TAG's sparse map (of a
``calibrate.py`` run's camera-1 map) and reports, for the queries it localizes within
(0.25 m, 2°), those only within (5 m, 10°) and the others, their inliers and how many of them
(same query, same point) were inliers on the full map (what a sparse map matches that the full
map did not), and how widely they spread in the image.

``--pairs EVERY`` measures two-view verification pair by pair on a ``calibrate.py`` run's camera-1
map, for every EVERY-th test query: each retrieved pair's distance (true camera centres), its
mutual nearest neighbours, how many of them are true (the map point reprojects within 8 px of the
query keypoint under the query's true pose), whether the pair is verified (``localize.verify``) and
how many of its inliers are true, by distance band.

May import: dglmapsparse, baselines, table1; the world's truth files, as an analysis (never a method's input).
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

import baselines
import numpy as np
import table1

from dglmapsparse import evaluate, graph, localize, select_points, sparsify, synth
from dglmapsparse.io_utils import InputError


def map_classes(world, slice_name, map_dir=None, field="cls"):
    """Hidden class (or another per-point ``field`` of the truth file, e.g. "saliency") of every map
    point of a slice (of ``map_dir``'s points, when that is a map made from the slice's, e.g. camera
    1's: its ``source_point_ids.txt``), or None without a truth file."""
    truth = Path(world) / slice_name / "truth" / "world.npz"
    if not truth.is_file():
        return None
    with np.load(truth) as z:
        cls = z[field][z["map_point_world_id"]]
    ids = Path(map_dir) / "source_point_ids.txt" if map_dir else None
    return cls[np.loadtxt(ids, dtype=np.int64, ndmin=1)] if ids and ids.is_file() else cls


def graph_classes(run, slice_name, field="cls"):
    """Hidden class (or ``field``) of every point of the slice's graph in a run folder (whichever
    map it was built on)."""
    meta = graph.load_meta(Path(run) / "graphs" / slice_name)
    return map_classes(Path(run) / "world", slice_name, meta["map"], field)


def class_mix(out, world, slice_name, budgets, methods, seed):
    """Markdown: share of each (hidden) class among the selected points."""
    cls = map_classes(world, slice_name)
    if cls is None:
        return []

    def share(ids):
        return np.bincount(cls[ids], minlength=len(synth.CLASSES)) / max(len(ids), 1)

    lines = ["| points of | " + " | ".join(synth.CLASSES) + " |", "|---" * (len(synth.CLASSES) + 1) + "|"]
    lines.append("| the map | " + " | ".join(f"{v:.2f}" for v in share(np.arange(len(cls)))) + " |")
    for budget in budgets:
        for method in methods:
            sel = Path(out) / "selections" / slice_name / f"{method}-{budget}-s{seed}.json"
            if sel.is_file():
                row = share(np.array(sparsify.read_selection(sel).points, dtype=np.int64))
                lines.append(f"| {method} {budget} | " + " | ".join(f"{v:.2f}" for v in row) + " |")
    return lines


def point_geometry(graph_dir, sensor="cam1"):
    """Per map point: #observations, mean depth from its observing cameras, seen by ``sensor``;
    and the (``sensor``'s map images × points) visibility matrix."""
    g, meta = graph.load_graph(graph_dir)
    kp, point = (x.numpy() for x in g.edges(etype=graph.VISIBILITY))
    image = g.nodes["keypoint"].data["image"].numpy()[kp]
    centre = g.nodes["image"].data["center"].numpy()[image]
    xyz = g.nodes["point"].data["xyz"].numpy()
    n = len(xyz)
    count = np.bincount(point, minlength=n)
    depth = np.bincount(point, np.linalg.norm(xyz[point] - centre, axis=1), minlength=n) / np.maximum(count, 1)
    on_side = np.zeros(n, bool)
    cam = meta["sensor_ids"].index(sensor)
    on_side[point[g.nodes["image"].data["sensor"].numpy()[image] == cam]] = True
    visibility = select_points.map_visibility(g)[g.nodes["image"].data["sensor"].numpy() == cam]
    return count, depth, on_side, visibility


def profile(run, slice_name, budgets, methods=("random", "ilp-map", "ilp-query"), seed=0):
    """Markdown table of what each selection of one slice keeps and how it localizes."""
    run = Path(run)
    cls = graph_classes(run, slice_name)
    count, depth, on_side, visibility = point_geometry(run / "graphs" / slice_name)
    head = ["selection", "kpts", "on cam1 side", "cam1 images empty", "track length", "depth (m)", "stable",
            "localized", "median matches"]  # fmt: skip
    head += ["recall (0.25 m, 2°)", "(5 m, 10°)"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for budget in budgets:
        for method in methods:
            sel = run / "selections" / slice_name / f"{method}-{budget}-s{seed}.json"
            res = run / "evals" / slice_name / f"{method}-{budget}-s{seed}" / "results.json"
            if not sel.is_file() or not res.is_file():
                continue
            ids = np.array(sparsify.read_selection(sel).points, dtype=np.int64)
            r = json.loads(res.read_text())
            stable = np.isin(cls[ids], (synth.FACADE, synth.POLE)).mean() if cls is not None else np.nan
            empty = (visibility[:, ids].getnnz(axis=1) == 0).mean()  # the test camera's map images left without points
            row = [f"{method} {budget}", f"{count[ids].sum():,}", f"{on_side[ids].mean():.2f}", f"{empty:.2f}"]
            row += [f"{count[ids].mean():.1f}"]
            row += [f"{depth[ids].mean():.1f}", f"{stable:.2f}", f"{r['n_localized'] / r['n_queries']:.2f}"]
            row += [f"{np.median([q['n_matches'] for q in r['queries']]):.0f}"]
            row += [f"{r['recall']['0.25m_2deg']:.3f}", f"{r['recall']['5m_10deg']:.3f}"]
            lines.append("| " + " | ".join(row) + " |")
    return lines


def oracle(run, slice_name):
    """Markdown: per class, the share of the points, observations and test-query inliers; then the
    oracle ceiling (``baselines.oracle_ceiling``) at the paper's four shares of the kpts."""
    run = Path(run)
    m, q = baselines.test_query_inliers(run / "graphs" / slice_name)
    lines = [f"test queries {len(q['image_names'])}, inliers per query {len(q['point']) / len(q['image_names']):.1f}"]
    cls = graph_classes(run, slice_name)
    if cls is not None:
        count = point_geometry(run / "graphs" / slice_name)[0]
        lines += ["", "| class | points | observations | test-query inliers |", "|---|---|---|---|"]
        for k, name in enumerate(synth.CLASSES):
            s = cls == k
            lines.append(
                f"| {name} | {s.mean():.2f} | {count[s].sum() / count.sum():.2f} | {m[s].sum() / m.sum():.2f} |"
            )
        # what ILP(query) exploits: a faint point is seldom detected by a query and by the map images
        # it is paired with at once, so its inliers grow faster than its kpts with its saliency
        facade, saliency = cls == synth.FACADE, graph_classes(run, slice_name, "saliency")
        edges = np.quantile(saliency[facade], [0.25, 0.5, 0.75])
        quartile = np.digitize(saliency, edges)
        lines += [
            "",
            "| facade points, saliency quartile | saliency up to | test-query inliers per kpt |",
            "|---|---|---|",
        ]
        for k, top in enumerate([*edges, saliency[facade].max()]):
            s = facade & (quartile == k)
            lines.append(f"| {k + 1} | {top:.2f} | {m[s].sum() / max(count[s].sum(), 1):.3f} |")
    lines += ["", "| share of kpts | points | top points' inliers per kpt / the map's | inliers kept per query |"]
    lines += ["|---|---|---|---|"]
    for f, n, ratio, per_query in baselines.oracle_ceiling(run / "graphs" / slice_name, table1.paper_fractions()):
        lines.append(f"| {f:.2%} | {n:,} | {ratio:.1f} | {per_query:.1f} |")
    return lines


def coverage(run, slice_name, min_inliers=30):
    """Markdown: per evaluated selection, its share of the kpts, the test-query inliers it keeps per
    query (mean; share of queries with >= 5) and per kept point (how many test queries share a
    point, and from how many query sessions), recall, and recall with ``min_inliers``."""
    run = Path(run)
    m, q = baselines.test_query_inliers(run / "graphs" / slice_name)
    count = point_geometry(run / "graphs" / slice_name)[0]
    n_q = len(q["image_names"])
    head = ["selection", "kpts", "inliers kept per query", "queries keeping >= 5", "test queries per kept point",
            "their query sessions", "recall (0.25 m, 2°)", f"with >= {min_inliers} inliers"]  # fmt: skip
    # a query's session is its name's first folder (session_NN/...): sharing across sessions is the
    # saliency that map and queries share, sharing within one a session's neighbouring frames
    session = np.unique([str(n).split("/")[0] for n in q["image_names"]], return_inverse=True)[1]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for res in sorted((run / "evals" / slice_name).glob("*/results.json")):
        sel = run / "selections" / slice_name / f"{res.parent.name}.json"
        if not sel.is_file():
            continue
        kept = np.zeros(len(m), bool)
        kept[np.array(sparsify.read_selection(sel).points, dtype=np.int64)] = True
        per_query = np.bincount(q["image"][kept[q["point"]]], minlength=n_q)
        r = json.loads(res.read_text())
        strict = evaluate.registered_recall(r["queries"], min_inliers)["0.25m_2deg"]
        row = [res.parent.name, f"{count[kept].sum() / count.sum():.2%}", f"{per_query.mean():.1f}"]
        shared = kept[q["point"]]
        sessions = len(np.unique(np.c_[session[q["image"][shared]], q["point"][shared]], axis=0))
        row += [f"{(per_query >= 5).mean():.2f}", f"{per_query.sum() / kept.sum():.2f}", f"{sessions / kept.sum():.2f}"]
        row += [f"{r['recall']['0.25m_2deg']:.3f}", f"{strict:.3f}"]
        lines.append("| " + " | ".join(row) + " |")
    return lines


def recovered(run, slice_name, tag):
    """Markdown: the inliers of the test queries on selection ``tag``'s sparse map, split by whether
    the query is localized within (0.25 m, 2°), only within (5 m, 10°) (a coarse pose) or neither,
    and the share of them that were full-map inliers."""
    run = Path(run)
    sl = run / "camera_maps" / slice_name
    if not (sl / "map").is_dir():
        raise InputError(sl / "map", "missing: --recovered reads a calibrate.py run's camera-1 map")
    full = graph.load_query_arrays(run / "graphs" / slice_name, "test")
    known = set(zip(np.asarray(full["image_names"])[full["image"]].tolist(), full["point"].tolist()))
    with tempfile.TemporaryDirectory() as tmp:
        sparse = Path(tmp) / "map"
        sparsify.main(sl / "map", run / "selections" / slice_name / f"{tag}.json", sparse)
        source = np.loadtxt(sparse / "source_point_ids.txt", dtype=np.int64, ndmin=1)
        loc, _, q = localize.localize(sparse, sl / "query", sl / "pairs_query_map.txt", sensors=[baselines.CAMERAS[1]])
    errors = evaluate.pose_errors(loc, q, evaluate.ground_truth_names(q))

    def within(key):
        t, r = evaluate.THRESHOLDS[key]
        return {name for name, (pos, rot) in errors.items() if pos <= t and rot <= r}

    good = within("0.25m_2deg")
    coarse = within("5m_10deg") - good
    names = np.asarray(loc.names)[loc.inliers["query"]]
    was_known = np.array([(n, p) in known for n, p in zip(names.tolist(), source[loc.inliers["point"]].tolist())])
    spread = inlier_spread(loc, q)
    lines = [f"| {tag}: test queries | count | inliers per query | of them full-map inliers | inliers' spread (px) |",
             "|---|---|---|---|---|"]  # fmt: skip
    groups = (("within (0.25 m, 2°)", good), ("within (5 m, 10°) only", coarse),
              ("the others", set(loc.names) - good - coarse))  # fmt: skip
    for label, group in groups:
        mine = np.isin(names, list(group))
        n = max(len(group), 1)
        spreads = [spread[name] for name in group if name in spread]
        lines.append(f"| {label} | {len(group)} | {mine.sum() / n:.1f} | {was_known[mine].sum() / n:.1f} | "
                     f"{_median(spreads)} |")  # fmt: skip
    return lines


def inlier_spread(loc, q):
    """{query name: how far its inliers extend across the image in their narrowest direction (px,
    the sd along the covariance's minor axis)}: a pose from inliers gathered in one place, or on one
    line (a pole), is badly conditioned however many they are."""
    from dglmapsparse.localize.inputs import _read_query_features

    xy, _ = _read_query_features(q)
    out = {}
    for i, name in enumerate(q.names):
        mine = loc.inliers["query"] == i
        if mine.sum() >= 3:
            out[name] = narrowest_sd(xy[i][loc.inliers["keypoint"][mine]])
    return out


def narrowest_sd(uv):
    """The sd of (n, 2) pixels along their covariance's minor axis (0 for points on one line)."""
    return float(np.sqrt(max(np.linalg.eigvalsh(np.cov(np.asarray(uv, float).T))[0], 0.0)))


def _median(values):
    return f"{np.median(values):.0f}" if len(values) else "-"


BANDS = ((0.0, 5.0), (5.0, 10.0), (10.0, np.inf))  # m between the query's and the map image's centres


def pair_verification(run, slice_name, every=6, max_error=8.0):
    """Markdown: per distance band, the retrieved pairs of every ``every``-th camera-1 test query,
    their mutual nearest neighbours, the true ones among them, the verified pairs and the true
    share of their inliers (a match is true when its map point reprojects within ``max_error`` px
    of the query keypoint under the true pose; the query kapture's poses, not the truth file)."""
    import kapture
    import quaternion

    from dglmapsparse.localize import LocalizeConfig, TwoViewConfig, matching_inputs, pair_matches, verified_matches
    from dglmapsparse.localize.inputs import read_map, read_queries
    from dglmapsparse.pairs import read_pairs

    sl = Path(run) / "camera_maps" / slice_name
    if not (sl / "map").is_dir():
        raise InputError(sl / "map", "missing: --pairs reads a calibrate.py run's camera-1 map")
    m = read_map(sl / "map")
    q = read_queries(sl / "query", m.feature_types, sensors=[baselines.CAMERAS[1]])
    q.names, q.sensors = q.names[::every], q.sensors[::every]
    every_name = [n for _, _, n in kapture.flatten(q.kd.records_camera)] + list(m.names)
    x = matching_inputs(m, q, read_pairs(sl / "pairs_query_map.txt", q.names, m.names, every_name))
    pair, kp, row, _ = pair_matches(x, LocalizeConfig())
    ok = verified_matches(x, m, q, pair, kp, row, TwoViewConfig())

    def poses(kd, names):  # world-to-camera rotations and translations, camera centres
        rec = {n: (ts, s) for ts, s, n in kapture.flatten(kd.records_camera)}
        pose = [kd.trajectories[rec[n]] for n in names]
        rot = np.stack([quaternion.as_rotation_matrix(p.r) for p in pose])
        return rot, np.stack([np.asarray(p.t).ravel() for p in pose]), np.stack([p.inverse().t.ravel() for p in pose])

    rot, t, centre = poses(q.kd, q.names)
    _, _, m_centre = poses(m.kd, m.names)
    # kapture's PINHOLE parameters: width, height, fx, fy, cx, cy
    fx, fy, cx, cy = np.array([[float(v) for v in q.kd.sensors[s].camera_params[2:6]] for s in q.sensors]).T
    qi, point = x.pair_q[pair], x.m_point[row]
    cam = np.einsum("nij,nj->ni", rot[qi], m.points_xyz[np.maximum(point, 0)]) + t[qi]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([fx[qi] * cam[:, 0] / cam[:, 2] + cx[qi], fy[qi] * cam[:, 1] / cam[:, 2] + cy[qi]], axis=1)
    xy = np.concatenate(x.q_xy)[np.cumsum([0] + [len(v) for v in x.q_xy])[qi] + kp]
    true = (point >= 0) & (cam[:, 2] > 0) & (np.linalg.norm(uv - xy, axis=1) < max_error)
    n = len(x.pair_q)
    per_pair = [np.bincount(pair, weights=w, minlength=n) for w in (np.ones(len(pair)), true, ok, ok & true)]
    # per pair: distance, matches, true matches, verified inliers, true among them
    stats = np.column_stack([np.linalg.norm(centre[x.pair_q] - m_centre[x.pair_m], axis=1), *per_pair])
    lines = [f"| {slice_name}: pairs (every {every}th test query) | pairs | matches | true | verified | inliers "
             "| true among them |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for lo, hi in BANDS:
        band = stats[(stats[:, 0] >= lo) & (stats[:, 0] < hi)]
        verified = band[band[:, 3] > 0]
        true_share = f"{verified[:, 4].sum() / verified[:, 3].sum():.2f}" if len(verified) else "-"
        label = f"{lo:.0f} m or more" if hi == np.inf else f"{lo:.0f}-{hi:.0f} m"
        lines.append(f"| {label} | {len(band)} | {_median(band[:, 1])} | {_median(band[:, 2])} | {len(verified)} "
                     f"| {_median(verified[:, 3])} | {true_share} |")  # fmt: skip
    return lines


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, type=Path, help="a run folder of experiments/run_experiment.py")
    parser.add_argument("--slices", help="comma-separated test slices (default: all evaluated)")
    parser.add_argument("--budgets", default="125,250", help="comma-separated point budgets")
    parser.add_argument("--methods", default="random,ilp-map,ilp-query", help="comma-separated study rows")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--oracle", action="store_true", help="what ILP(query) knows (see above)")
    parser.add_argument("--min-inliers", type=int, default=30, help="with --oracle: registration's minimum")
    parser.add_argument("--recovered", metavar="TAG", help="selection TAG's new matches (see above)")
    parser.add_argument("--pairs", type=int, metavar="EVERY", help="two-view verification pair by pair (see above)")
    args = parser.parse_args()
    slices = args.slices.split(",") if args.slices else sorted(p.name for p in (args.run / "evals").iterdir())
    for name in slices:
        print(f"\n## {args.run.name} {name}\n")
        if args.recovered or args.pairs:
            try:
                if args.recovered:
                    report = recovered(args.run, name, args.recovered)
                else:
                    report = pair_verification(args.run, name, args.pairs)
                print("\n".join(report))
            except InputError as e:
                sys.exit(f"analysis: error: {e}")
            continue
        if args.oracle:
            print("\n".join(oracle(args.run, name) + [""] + coverage(args.run, name, args.min_inliers)))
            continue
        budgets = [int(b) for b in args.budgets.split(",")]
        print("\n".join(profile(args.run, name, budgets, args.methods.split(","), seed=args.seed)))
