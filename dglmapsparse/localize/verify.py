"""Two-view geometric verification of the query-map matches: the step kapture_pipeline_localize.py
runs before registration (kapture_run_colmap_gv.py, COLMAP's matches_importer). A pair keeps the
matches that agree with one relative pose where at least ``min_inliers`` do, and none otherwise.

The relative pose is PoseLib's 5-point LO-RANSAC on both calibrated cameras with COLMAP's two-view
options. COLMAP also fits F and H and picks among the three; pycolmap's
estimate_calibrated_two_view_geometry, which does so, takes 1.2 s for a pair of 500 matches, 40 min
for one paper-density slice's localization (docs/synthetic-world.md). tests/test_verify.py checks
that where COLMAP verifies a pair on E both keep it, with the same inliers; COLMAP may also accept
a thin pair on F, which E alone does not.

May import: devices, localize.inputs, localize.matching, localize.ransac.
"""

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import kapture
import numpy as np

from ..devices import worker_count
from .inputs import MapIndex, Queries
from .matching import MatchingInputs
from .ransac import poselib_camera


@dataclass
class TwoViewConfig:
    # COLMAP's TwoViewGeometryOptions defaults, which kapture_run_colmap_gv.py leaves as they are
    max_error: float = 4.0  # px, Sampson distance
    min_inliers: int = 15  # a pair with fewer is not verified, and keeps no match
    min_num_trials: int = 100
    max_num_trials: int = 10000
    confidence: float = 0.999


def verified_matches(x: MatchingInputs, m: MapIndex, q: Queries, pair, kp, row, conf=None, workers=0):
    """A mask over the matches (``matching.pair_matches``'s arrays): those of a verified pair that
    are inliers of its relative pose. Each pair's RANSAC is seeded alike, so the mask does not depend
    on the threads."""
    import poselib

    conf = conf or TwoViewConfig()
    ransac_opt = {
        "max_epipolar_error": float(conf.max_error),
        "min_iterations": int(conf.min_num_trials),
        "max_iterations": int(conf.max_num_trials),
        "success_prob": float(conf.confidence),
    }
    map_sensor = {name: sensor for _, sensor, name in kapture.flatten(m.kd.records_camera)}
    # every camera is read here, so that one PoseLib lacks is refused before any RANSAC
    query_cameras = {s: poselib_camera(q.kd.sensors[s]) for s in set(q.sensors)}
    map_cameras = {s: poselib_camera(m.kd.sensors[s]) for s in set(map_sensor[m.names[j]] for j in x.pair_m)}
    order = np.argsort(pair, kind="stable")
    bounds = np.searchsorted(pair[order], np.arange(len(x.pair_q) + 1))
    pair_cameras = [
        (query_cameras[q.sensors[i]], map_cameras[map_sensor[m.names[j]]]) for i, j in zip(x.pair_q, x.pair_m)
    ]

    def verify(p):
        rows = order[bounds[p] : bounds[p + 1]]
        if len(rows) < conf.min_inliers:
            return rows[:0]
        query_xy = np.asarray(x.q_xy[x.pair_q[p]][kp[rows]], dtype=np.float64)
        _, info = poselib.estimate_relative_pose(query_xy, x.m_xy[row[rows]], *pair_cameras[p], ransac_opt, {})
        inliers = np.asarray(info["inliers"], dtype=bool)
        return rows[inliers] if inliers.sum() >= conf.min_inliers else rows[:0]

    mask = np.zeros(len(pair), dtype=bool)
    with ThreadPoolExecutor(worker_count(workers)) as pool:  # PoseLib releases the GIL
        for rows in pool.map(verify, range(len(x.pair_q))):
            mask[rows] = True
    return mask
