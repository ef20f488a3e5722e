"""Select the points a sparsified map keeps: the paper's baselines (Table 1).

``random``: n_desired points uniformly (``--seed``). ``ilp-map``: the K-Cover ILP (``kcover``)
on the map's own visibility (which map images observe which points) — the classic baseline.
``ilp-query``: the same ILP on the visibility of localized queries (``--queries``, default
``test``: the inlier 2D-3D matches of the test queries localized on the full map, stored in the
graph folder by ``graph --queries test=...``) — the unreachable ideal of Table 1. ``gnn``: the
paper's rule on a trained GNN's scores (``--scores``, from ``dglmapsparse score``): points drawn at
random among those scoring above 0.1, topped up at random from the rest if they are too few
(``--rule paper``). Rules beyond the paper's on the same scores: ``cover``, the K-Cover ILP on
the map's visibility with each point weighted by its score instead of its observation count
(``--solver``, ``--b`` as for ilp-map); ``top``, the highest-scoring points after a per-image
floor: every map image keeps its ``--floor`` best points, or as many as fit n_desired; ``best``,
the n_desired highest-scoring points and nothing else (``top`` with no floor: where the floor
fits, on `small`, it spends the budget evenly on both cameras' images, docs/studies.md). The
output is a selection file for ``sparsify``; its ``info`` holds the K-Cover objective of the
selection on the map's visibility (every method, so they compare) and the ILP solver's status,
bound and gap.

May import: graph, io_utils, kcover, score, sparsify.
"""

import argparse
import logging
import sys
import time

import numpy as np

from . import kcover
from .graph import VISIBILITY, load_graph, load_query_arrays
from .io_utils import InputError
from .sparsify import Selection, write_selection

logger = logging.getLogger(__name__)

METHODS = ("random", "ilp-map", "ilp-query", "gnn")
RULES = ("paper", "cover", "top", "best")  # how ``gnn`` selects from the scores; the paper's is the default
GNN_THRESHOLD = 0.1  # the paper's
TOP_FLOOR = 30  # ``top``: points each map image keeps before the rest go by score (K-Cover's b)


def map_visibility(g):
    """Binary (map images × points) matrix of the graph's visibility edges."""
    kp, point = (t.numpy() for t in g.edges(etype=VISIBILITY))
    image = g.nodes["keypoint"].data["image"].numpy()[kp]
    return kcover.visibility_matrix(image, point, g.num_nodes("image"), g.num_nodes("point"))


def query_visibility(graph_dir, name, n_points):
    """Binary (query images × points) matrix of a localized query set's inlier matches."""
    q = load_query_arrays(graph_dir, name)
    return kcover.visibility_matrix(q["image"], q["point"], len(q["image_names"]), n_points)


def solve_kcover(a, n_desired, conf, what, weights=None):
    res = kcover.solve(a, n_desired, conf, weights)
    info = dict(
        solver=res.solver, status=res.status, objective=res.objective, bound=res.bound, gap=res.gap,
        build_seconds=round(res.build_seconds, 3), solve_seconds=round(res.solve_seconds, 3), visibility=what,
        **res.info,
    )  # fmt: skip
    if res.status == "node limit":
        print(
            f"dglmapsparse: {conf.solver} stopped at its {conf.max_nodes}-node limit: keeping its best selection, "
            f"{res.gap:.2%} from the bound",
            file=sys.stderr,
        )
    return res.points, info


def gnn_points(scores, n_desired, seed, threshold=GNN_THRESHOLD):
    """The paper's rule: random among points scoring above ``threshold``, topped up at random."""
    rng = np.random.default_rng(seed)
    high = np.flatnonzero(scores > threshold)
    if len(high) >= n_desired:
        return np.sort(rng.choice(high, n_desired, replace=False))
    low = np.flatnonzero(scores <= threshold)
    return np.sort(np.r_[high, rng.choice(low, n_desired - len(high), replace=False)])


def points_for_kpts(scores, n_obs, kpts, seed, threshold=GNN_THRESHOLD):
    """A number of points n whose selection by the paper's rule (``gnn_points`` with ``seed``) holds
    at most ``kpts`` observations (``n_obs`` per point) while n + 1's holds more, or every point if
    they all fit: a selection sized like Table 1's, by #kpts. Found by bisection between 1 (checked:
    raises ``InputError`` if not even one point fits) and all points; since the rule's selections of
    successive sizes need not be nested, its #kpts need not grow with n, and the n found is such a
    boundary, not necessarily the largest n that fits."""
    n_obs = np.asarray(n_obs)

    def fits(n):
        return n_obs[gnn_points(scores, n, seed, threshold)].sum() <= kpts

    if not len(scores) or not fits(1):
        raise InputError("kpts", f"not even one point fits in {kpts:g} kpts")
    lo, hi = 1, len(scores)  # fits(lo) holds throughout; hi: the largest n still possible
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if fits(mid):
            lo = mid
        else:
            hi = mid - 1
    return lo


def best_rank(visibility, scores):
    """Per point, its best rank by score among the points of any map image that sees it (0: some
    image's highest; ties by point id); −1 for a point no map image sees."""
    a = visibility.tocsr()
    image = np.repeat(np.arange(a.shape[0]), np.diff(a.indptr))
    order = np.lexsort((a.indices, -np.asarray(scores)[a.indices], image))  # by image, score down, id
    rank = np.arange(a.nnz) - a.indptr[image[order]]
    best = np.full(a.shape[1], np.iinfo(np.int64).max)
    np.minimum.at(best, a.indices[order], rank)
    best[best == np.iinfo(np.int64).max] = -1
    return best


def top_points(scores, visibility, n_desired, floor=TOP_FLOOR):
    """(points, floor used): every map image's ``f`` highest-scoring points, ``f`` the largest up to
    ``floor`` whose union fits ``n_desired`` (0 where not even one per image fits), then the
    highest-scoring others up to ``n_desired`` (ties by point id); no randomness."""
    best = best_rank(visibility, scores)
    seen = best[best >= 0]
    fits = [f for f in range(1, floor + 1) if (seen < f).sum() <= n_desired]
    f = max(fits, default=0)
    kept = np.flatnonzero((best >= 0) & (best < f))
    rest = np.setdiff1d(np.arange(len(scores)), kept)
    rest = rest[np.lexsort((rest, -np.asarray(scores)[rest]))][: n_desired - len(kept)]
    return np.sort(np.r_[kept, rest]), f


def gnn_selection(scores, n_desired, seed, threshold=GNN_THRESHOLD):
    points = gnn_points(scores, n_desired, seed, threshold)
    info = dict(threshold=threshold, n_above=int((scores > threshold).sum()))
    return Selection(points, "gnn", n_desired, seed, len(scores), info)


def select(method, graph_dir, n_desired, conf=None, seed=0, queries="test", scores=None, rule="paper",
           floor=None):  # fmt: skip
    """A ``Selection`` of ``n_desired`` points of the graph's map by ``method`` (``gnn``: by ``rule``;
    ``floor``: rule ``top``'s per-image floor, ``TOP_FLOOR`` when not given, refused for the others)."""
    if method not in METHODS:
        raise InputError("--method", f"{method!r}: choose from {METHODS}")
    if rule not in RULES:
        raise InputError("--rule", f"{rule!r}: choose from {RULES}")
    if rule != "paper" and method != "gnn":
        raise InputError("--rule", f"selects from a GNN's scores: use it with --method gnn, not {method}")
    if floor is not None and (method, rule) != ("gnn", "top"):
        raise InputError("--floor", f"only --method gnn --rule top keeps a per-image floor (not {method} {rule})")
    floor = TOP_FLOOR if floor is None else floor
    if floor < 0:
        raise InputError("--floor", f"must be 0 or more (got {floor})")
    conf = conf or kcover.KCoverConfig()
    g, meta = load_graph(graph_dir)
    n_p = g.num_nodes("point")
    if n_p == 0:
        raise InputError(graph_dir, "the map has no points: nothing to select")
    if not 0 < n_desired <= n_p:
        raise InputError("--n-desired", f"{n_desired} is not in 1..{n_p} (the map's points)")
    t0 = time.perf_counter()
    visibility = map_visibility(g)  # ILP(map)'s input, and every selection's K-Cover objective
    if method == "random":
        points, info = np.random.default_rng(seed).choice(n_p, n_desired, replace=False), {}
    elif method == "gnn":
        from .score import read_scores

        if scores is None:
            raise InputError("--scores", "method gnn needs the scores of `dglmapsparse score`")
        values, scores_info = read_scores(scores, n_p)
        ours, theirs = meta.get("map_fingerprint"), scores_info.get("map_fingerprint")
        if (ours and theirs and ours != theirs) or (not (ours and theirs) and scores_info.get("map") not in (
                None, meta["map"])):  # fmt: skip
            raise InputError(scores, f"scores the map {scores_info.get('map')}, not this graph's {meta['map']}")
        if rule == "paper":
            sel = gnn_selection(values, n_desired, seed)
            points, info = sel.points, dict(scores=str(scores), **sel.info)
        elif rule in ("top", "best"):
            asked = floor if rule == "top" else 0
            points, used = top_points(values, visibility, n_desired, asked)
            info = dict(scores=str(scores), floor=used, floor_asked=asked)
        else:
            # scores in [0, 1] scaled to the counts' range, so λ and the MIP gap weigh as in ilp-map's problem
            counts = np.asarray(visibility.sum(axis=0)).ravel()
            points, info = solve_kcover(visibility, n_desired, conf, "map", weights=values * max(counts.max(), 1))
            info["scores"] = str(scores)
        info["rule"] = rule
    elif method == "ilp-map":
        points, info = solve_kcover(visibility, n_desired, conf, "map")
    else:
        if queries not in meta["queries"]:
            raise InputError(graph_dir, f"no localized query set {queries!r} (has {sorted(meta['queries'])})")
        points, info = solve_kcover(query_visibility(graph_dir, queries, n_p), n_desired, conf, f"queries {queries}")
    info["seconds"] = round(time.perf_counter() - t0, 3)
    # on the map's visibility for every method (ilp-map's own objective is this quantity)
    info["kcover_objective"] = kcover.objective(visibility, points, conf)
    return Selection(np.sort(points), method, n_desired, seed, n_p, info, meta.get("map_fingerprint"))


def main(method, graph_dir, n_desired, out, conf=None, seed=0, queries="test", scores=None, rule="paper",
         floor=None):  # fmt: skip
    sel = select(method, graph_dir, n_desired, conf, seed, queries, scores, rule, floor)
    write_selection(out, sel)
    extra = ""
    if "objective" in sel.info:
        extra = f", objective {sel.info['objective']:.6g}, gap {sel.info['gap']:.2%} ({sel.info['status']})"
    print(f"{out}: {method}, {len(sel.points)} of {sel.n_map_points} points{extra}, {sel.info['seconds']:.1f} s")
    return sel


def add_kcover_arguments(parser: argparse.ArgumentParser, n_desired=None):
    d = kcover.KCoverConfig
    parser.add_argument("--graph", required=True, help="graph folder (dglmapsparse graph)")
    parser.add_argument(
        "--n-desired", type=int, required=n_desired is None, default=n_desired, help="number of points to keep"
    )
    parser.add_argument("--b", type=int, default=d.b, help="points each image should keep (K)")
    parser.add_argument("--slack-weight", type=float, default=d.slack_weight, help="λ, cost of a missing point")
    parser.add_argument("--solver", choices=kcover.SOLVERS, default=d.solver)
    parser.add_argument(
        "--max-nodes", type=int, default=d.max_nodes, help="branch-and-bound nodes per solve (cbc, highs): the solver"
        " keeps its best selection there, the same on any machine"
    )  # fmt: skip
    parser.add_argument(
        "--time-limit", type=float, default=d.time_limit, help="seconds: a safety stop; a solve still running then"
        " fails (it never decides the selection)"
    )  # fmt: skip


def kcover_config(args):
    return kcover.KCoverConfig(
        b=args.b, slack_weight=args.slack_weight, solver=args.solver, max_nodes=args.max_nodes,
        time_limit=args.time_limit,
    )  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--method", choices=METHODS, required=True)
    add_kcover_arguments(parser)
    parser.add_argument("--seed", type=int, default=0, help="random's seed (recorded for every method)")
    parser.add_argument("--queries", default="test", help="ilp-query: the graph's localized query set")
    parser.add_argument("--scores", help="gnn: scores file of `dglmapsparse score`")
    parser.add_argument("--rule", choices=RULES, default="paper", help="gnn: how the scores select (default: the"
                        " paper's: random above 0.1)")  # fmt: skip
    parser.add_argument("--floor", type=int, help=f"gnn --rule top only: points each map image keeps ({TOP_FLOOR})")
    parser.add_argument("--out", required=True, help="output selection file (JSON)")


def run(args):
    main(args.method, args.graph, args.n_desired, args.out, kcover_config(args), args.seed, args.queries, args.scores,
         args.rule, args.floor)  # fmt: skip
