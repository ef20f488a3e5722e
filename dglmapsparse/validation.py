"""Training's validation (``train``): after each epoch the validation slice is scored whole,
sparsified by the paper's selection rule at ``val_budget`` points (or a fraction of its kpts), and
its validation queries localized with the fast localizer; the recall picks ``best.pt``.

May import: evaluate, graph, io_utils, kapture_io, localize, score, select_points, sparsify.
"""

import contextlib
import io
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import numpy as np

from .graph import load_meta
from .io_utils import InputError


@dataclass
class Validation:
    graph: str
    map: str
    query: str
    pairs: str
    sensors: Optional[List[str]] = None


def validate(model, inputs, val: Validation, conf, seed, n_obs=None):
    """Recall of the validation queries on the validation map sparsified by the model's scores
    (``conf``: the ``train.TrainConfig``; ``n_obs``: observations per point, for ``val_kpts_fraction``)."""
    from . import evaluate, sparsify
    from .localize import LocalizeConfig
    from .score import score_inputs
    from .select_points import gnn_selection, points_for_kpts

    scores = score_inputs(model, inputs)
    n = min(conf.val_budget, len(scores))
    if conf.val_kpts_fraction > 0:
        n = points_for_kpts(scores, n_obs, conf.val_kpts_fraction * n_obs.sum(), seed)
    sel = gnn_selection(scores, n, seed)
    # the stages' own one-line reports would break the progress output
    with tempfile.TemporaryDirectory(prefix="dglmapsparse-val-") as tmp, contextlib.redirect_stdout(io.StringIO()):
        tmp = Path(tmp)
        sparsify.write_selection(tmp / "selection.json", sel)
        sparsify.main(val.map, tmp / "selection.json", tmp / "map")
        rec = evaluate.main(
            tmp / "map", val.query, val.pairs, tmp / "eval", conf=LocalizeConfig(ransac=conf.val_ransac),
            sensors=val.sensors,
        )  # fmt: skip
    recall = dict(rec["recall"])
    recall["mean"] = float(np.mean(list(recall.values())))
    return dict(recall=recall, n_kpts=rec["n_kpts"], n_points=n, n_above=int((scores > 0.1).sum()))


def check_validation_map(val: Validation):
    """The validation map must be the one its graph was built from: the scores of one map's
    points would select another map's points by id, and validate nothing."""
    from .io_utils import map_fingerprint
    from .kapture_io import read_map_kapture

    expected = load_meta(val.graph).get("map_fingerprint")
    if expected and map_fingerprint(read_map_kapture(val.map)[2]) != expected:
        raise InputError(val.map, f"is not the map of the validation graph {val.graph} (its points differ)")
