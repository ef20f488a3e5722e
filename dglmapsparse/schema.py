"""The map graph's schema: its node and relation names, the splits, the graph folder's file names,
and what of a graph the network may read.

``graph`` builds and saves graphs of this schema, ``model`` reads them; neither imports the
other. The network's input is the whitelist ``INPUTS``, read through ``input_features`` and
nothing else; ``scoring_inputs`` derives from it what whole-map scoring needs (saved once per map
with the graph, so ``score`` reads no keypoint). Both live here, below graph and model, so that
the graph folder can hold the model's inputs without the graph builder importing the network.

A model reads the named features of its ``ModelConfig.inputs``, a subset of ``INPUTS`` that always
holds ``desc``: each keypoint's input vector is their concatenation. ``season`` (beyond the paper,
off by default) is the day of the year of the keypoint's map image as a point on the unit circle,
(sin, cos): the seasonal cycle, from the map's own records_camera.txt timestamps read as µs since
1970 (Extended CMU Seasons' and our synthetic world's). A map whose timestamps are not such dates
(frame numbers, say) has no ``season``, and a model that asks for it is refused.

May import: io_utils.
"""

from .io_utils import InputError

VISIBILITY = ("keypoint", "visibility", "point")
REV_VISIBILITY = ("point", "rev_visibility", "keypoint")
KNN = ("point", "knn", "point")
CONTAINING = ("image", "containing", "keypoint")
REV_CONTAINING = ("keypoint", "rev_containing", "image")
SPLITS = ("train", "val", "test")
UNASSIGNED = -1
GRAPH_FILE, META_FILE = "graph.bin", "meta.json"
# DGL's serializer takes 3 s for the paper slice's float16 descriptors that np.save writes in 0.4 s
DESC_FILE = "keypoint_desc.npy"
# scoring_inputs, once per map (point_season_sum.npy where the map's timestamps are dates)
SCORING_FILES = {"desc_sum": "point_desc_sum.npy", "season_sum": "point_season_sum.npy", "knn": "point_knn.npy"}
# 2: no query-derived field on the points, unassigned split -1; 3: descriptors and scoring inputs beside graph.bin
GRAPH_FORMAT = "dglmapsparse-graph/3"

# The whitelist of node features the network reads: (node type, field). Nothing else — no
# observation counts, positions, image ids, labels or query data — goes in.
INPUTS = (("keypoint", "desc"), ("keypoint", "season"))
INPUT_NAMES = tuple(name for _, name in INPUTS)
DEFAULT_INPUTS = ("desc",)  # the paper's: descriptors only
# the years a timestamp read as µs since 1970 may fall in to count as a capture date
CAPTURE_YEARS = (1990, 2100)
YEAR_DAYS = 365.2425


def check_input_names(names, source="inputs"):
    names = tuple(names)
    if not names or names[0] != "desc" or len(set(names)) < len(names) or not set(names) <= set(INPUT_NAMES):
        raise InputError(source, f"{list(names)}: the model's inputs are 'desc' then any of {list(INPUT_NAMES[1:])}")
    return names


def capture_dates_problem(timestamps):
    """None when every timestamp reads as a capture date (µs since 1970 within CAPTURE_YEARS),
    else why they do not: what a map without ``season`` records."""
    import numpy as np

    ts = np.asarray(timestamps, dtype=np.int64)
    if len(ts) == 0:
        return "no map images"
    years = ts.astype("datetime64[us]").astype("datetime64[Y]").astype(np.int64) + 1970
    bad = (years < CAPTURE_YEARS[0]) | (years > CAPTURE_YEARS[1])
    if bad.any():
        first = int(ts[np.argmax(bad)])
        return (f"timestamp {first} (and {int(bad.sum()) - 1} more) is not a capture date in µs since 1970 "
                f"(years {CAPTURE_YEARS[0]}-{CAPTURE_YEARS[1]})")  # fmt: skip
    return None


def season_features(timestamps):
    """(N, 2) float32 (sin, cos) of each µs timestamp's day of the year (UTC, fractional): the
    seasonal cycle, continuous across the new year (31 December lies next to 1 January)."""
    import numpy as np

    t = np.asarray(timestamps, dtype=np.int64).astype("datetime64[us]")
    days = (t - t.astype("datetime64[Y]")) / np.timedelta64(86_400_000_000, "us")
    angle = 2 * np.pi * days / YEAR_DAYS
    return np.stack([np.sin(angle), np.cos(angle)], axis=1).astype(np.float32)


SEASON_MISSING = "its map's timestamps are not capture dates, or the graph predates them: see its meta.json"


def _keypoint_feature(g, name, keypoint_ids):
    data = g.nodes["keypoint"].data
    if name not in data:
        raise InputError("--graph", f"its keypoints have no {name} ({SEASON_MISSING})")
    return data[name][keypoint_ids].float()


def input_features(g, keypoint_ids, names=DEFAULT_INPUTS):
    """The network's input for the given keypoint nodes: its named features (``INPUTS``) side by
    side, as float32 (the descriptors alone by default)."""
    import torch

    parts = [_keypoint_feature(g, name, keypoint_ids) for name in check_input_names(names)]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


def point_inputs(inputs, names=DEFAULT_INPUTS, source="--graph"):
    """Each point's sum of its keypoints' ``input_features`` from ``scoring_inputs``: the named
    sums side by side (g1 is linear, so the sum of concatenations is the concatenation of sums)."""
    import torch

    parts = []
    for name in check_input_names(names):
        part = inputs.get(f"{name}_sum")
        if part is None:
            raise InputError(source, f"has no {name} input ({SEASON_MISSING})")
        parts.append(part)
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


def scoring_inputs(g):
    """The whole map's input to ``score_points``: ``desc_sum`` (N_p, D) float32, each point's sum of
    its keypoints' descriptors (what g1 aggregates: it is linear, so the sum can be taken once per
    map, not once per scoring), ``season_sum`` (N_p, 2) likewise where the keypoints have a
    ``season`` (else None), and ``knn`` (N_p, k+1) int64, each point's kNN in-neighbours (itself
    included). Built from ``input_features`` only, like every input of the model."""
    import warnings

    import torch

    n_p = g.num_nodes("point")
    kp, point = g.edges(etype=VISIBILITY)
    # the sum as a sparse (points x keypoints) product: MKL's SpMM is 2x quicker than index_add_
    counts = torch.bincount(point, minlength=n_p)
    crow = torch.cat([torch.zeros(1, dtype=torch.int64), counts.cumsum(0)])
    with warnings.catch_warnings(), torch.no_grad():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        by_point = torch.sparse_csr_tensor(crow, kp[torch.argsort(point)], torch.ones(len(kp)), size=(n_p, len(kp)))
        data = g.nodes["keypoint"].data
        sums = {f"{name}_sum": by_point @ _keypoint_feature(g, name, slice(None)) if name in data else None
                for name in INPUT_NAMES}  # fmt: skip
    return {**sums, "knn": knn_table(g)}


def knn_table(g):
    """(N_p, k+1) in-neighbours of each point over the kNN relation (itself among them), or None
    when points have different in-degrees (a graph not built by ``graph``: forward is used then)."""
    import torch

    n_p = g.num_nodes("point")
    src, dst = g.edges(etype=KNN)
    if n_p == 0 or len(dst) % n_p:
        return None
    k = len(dst) // n_p - 1
    points = torch.arange(n_p)
    # graph.build_graph's order: k neighbours per point, point by point, then one self-loop per point
    if torch.equal(dst[: n_p * k], points.repeat_interleave(k)) and torch.equal(dst[n_p * k :], points):
        return torch.cat([src[: n_p * k].view(n_p, k), src[n_p * k :, None]], dim=1)
    order = torch.argsort(dst, stable=True)
    if not torch.equal(dst[order].view(n_p, -1), points[:, None].expand(n_p, k + 1)):
        return None
    return src[order].view(n_p, -1)
