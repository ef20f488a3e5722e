"""Query-map image pairs: read a kapture pairs file, or retrieve pairs from global features.

Retrieval uses kapture-localization's own pairing code (L2-normalised global features, cosine
similarity, top-k map images per query), the code behind ``kapture_compute_image_pairs.py``; the
global features may live in an orphan folder (``TYPE/global_features``, as in the
kapture-localization tutorial) covering map and query images, or inside each kapture
(``reconstruction/global_features/TYPE``, as the synthetic benchmark writes them).

May import: io_utils, kapture_io.
"""

import argparse
import logging
from pathlib import Path

import kapture
import kapture.io.csv as kcsv
import numpy as np

from .io_utils import InputError, atomic_file
from .kapture_io import feature_files, read_structure

logger = logging.getLogger(__name__)


# A pairs file made for other kaptures (a stale or mistyped one) may still join some images, and
# dropping its other pairs silently would only lower recall: a larger share of unknown pairs is refused
MAX_UNKNOWN_SHARE = 0.01


def read_pairs(path, query_names, map_names, known_names=None, allow_unknown=False):
    """{query image: [map images, in file order]} for the queries and map images we know.

    ``known_names``: every image the file may rightly name (the whole query kapture's and the
    map's; ``query_names`` may be a subset, e.g. one camera's queries). A pair naming any other
    image is unknown: their number is reported on stderr, and more than MAX_UNKNOWN_SHARE of the
    pairs is an InputError unless ``allow_unknown``. Without ``known_names`` unknown pairs are not
    looked for (callers that restrict ``query_names`` would see the other queries' pairs as
    unknown). A file joining no query to a map image is an InputError in any case.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such pairs file")
    queries, maps = set(query_names), set(map_names)
    known = None if known_names is None else set(known_names) | queries | maps
    pairs = {}
    n_rows, unknown = 0, []
    with open(path) as f:
        for row in kcsv.table_from_file(f):
            if len(row) < 2:
                raise InputError(path, f"a line has {len(row)} field(s), expected: query_image, map_image[, score]")
            n_rows += 1
            query, other = row[0], row[1]
            if known is not None and (query not in known or other not in known):
                unknown.append(query if query not in known else other)
                continue
            if query not in queries and other in queries:  # kapture pairs files are not ordered
                query, other = other, query
            if query in queries and other in maps:
                pairs.setdefault(query, []).append(other)
    what = ""
    if unknown:
        what = (
            f"{len(unknown)} of {n_rows} pairs ({len(unknown) / n_rows:.1%}) name an image in neither the query "
            f"kapture nor the map (first: {unknown[0]!r})"
        )
    if not pairs:  # with or without unknown pairs, nothing to localize with
        raise InputError(path, "no pair joins a query image to a map image" + (f"; {what}" if what else ""))
    if unknown:
        if len(unknown) > MAX_UNKNOWN_SHARE * n_rows and not allow_unknown:
            raise InputError(path, f"{what}: wrong pairs file? --allow-unknown-pairs drops them")
        logger.warning(f"{path}: {what}; dropped")
    return pairs


def has_near_pair(path, query_centre, map_centre, radius, allow_unknown=False):
    """{query: whether one of its paired map images lies within ``radius`` m of it}, for every
    query of ``query_centre`` ({name: centre}); retrieval's success, for analysis and reports.
    ``query_centre`` and ``map_centre`` hold every image of their kapture: a pair naming another
    image is unknown (see read_pairs)."""
    found = read_pairs(path, query_centre, map_centre, set(query_centre) | set(map_centre), allow_unknown)
    return {
        q: any(np.linalg.norm(map_centre[m] - c) <= radius for m in found.get(q, [])) for q, c in query_centre.items()
    }


def write_pairs(path, pairs, scores=None):
    rows = [(q, m, f"{(scores or {}).get((q, m), 1.0):.6f}") for q, ms in pairs.items() for m in ms]
    with atomic_file(path) as tmp, open(tmp, "w") as f:
        kcsv.table_to_file(f, rows, header="# query_image, map_image, score")
    return Path(path)


def _image_names(kapture_dir):
    kd = read_structure(kapture_dir)
    return sorted(name for _, _, name in kapture.flatten(kd.records_camera))


def own_global_features(kapture_dir):
    """The folder of a kapture's own global features (``reconstruction/global_features/TYPE``)."""
    root = Path(kapture_dir) / "reconstruction" / "global_features"
    types = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    if len(types) != 1:
        raise InputError(root, f"expected one global features type, found {types or 'none'}: pass --global-features")
    return root / types[0]


def _stack(folder, gf):
    from kapture_localization.image_retrieval.pairing import stack_global_features

    config_file = Path(gf) / "global_features.txt"
    if not config_file.is_file():
        raise InputError(gf, "not a global features folder (no global_features.txt)")
    config = kcsv.global_features_config_from_file(str(config_file))
    files = [(n, str(feature_files(kapture.GlobalFeatures, gf, n))) for n in _image_names(folder)]
    missing = [f for _, f in files if not Path(f).is_file()]
    if missing:
        raise InputError(missing[0], f"missing: no global feature for an image of {folder}")
    return stack_global_features(config, files)


def retrieve(query_dir, map_dir, topk, query_features=None, map_features=None):
    """[(query, map image, score)]: the ``topk`` most similar map images of every query image
    (an image is never paired with itself, so ``query_dir`` may be ``map_dir``). Global features
    default to each kapture's own."""
    from kapture_localization.image_retrieval.pairing import get_image_pairs, get_similarity

    queries = _stack(query_dir, query_features or own_global_features(query_dir))
    maps = _stack(map_dir, map_features or own_global_features(map_dir))
    return get_image_pairs(get_similarity(queries, maps), topk)


def write_table(path, rows):
    """A kapture pairs file of (query image, map image, score) rows, written atomically."""
    with atomic_file(path) as tmp, open(tmp, "w") as f:
        kcsv.table_to_file(f, rows, header="# query_image, map_image, score")
    return Path(path)


def main(map_dir, query_dir, global_features, out, topk=5):
    image_pairs = retrieve(query_dir, map_dir, topk, global_features, global_features)
    write_table(out, image_pairs)
    print(f"{out}: {len(image_pairs)} pairs (top {topk} per query)")
    return Path(out)


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--map", required=True, help="map kapture")
    parser.add_argument("--query", required=True, help="query kapture")
    parser.add_argument(
        "--global-features", help="global features folder for map and query images (default: each kapture's own)"
    )
    parser.add_argument("--out", required=True, help="output pairs file")
    parser.add_argument("--topk", type=int, default=5, help="map images per query")


def run(args):
    main(args.map, args.query, args.global_features, args.out, args.topk)
