"""The fast localizer's RANSAC PnP: pycolmap's (kapture-localization's own call and options, the
reference) or PoseLib's LO-RANSAC on the same problem, run over threads; and ``poses_agree``, how
two localizers' poses are compared.

May import: devices, io_utils, localize.inputs, localize.matching.
"""

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..devices import worker_count
from ..io_utils import InputError
from .inputs import RANSACS, LocalizeConfig, MapIndex, Queries
from .matching import Correspondences

# camera models PoseLib 2.0.5 implements (it silently treats any other name as an identity camera)
POSELIB_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV")
# COLMAP's RANSAC succeeds with at least P3P's 3 inliers, and pycolmap returns no pose otherwise:
# a PoseLib pose is accepted by the same rule
MIN_INLIERS = 3


def _colmap_camera(sensor):
    import pycolmap
    from kapture.converter.colmap.cameras import CAMERA_MODEL_NAME_ID, get_colmap_camera

    model_id, width, height, params, _ = get_colmap_camera(sensor)
    return pycolmap.Camera(
        model=CAMERA_MODEL_NAME_ID[model_id][0], width=int(width), height=int(height), params=list(params)
    )


def poselib_camera(sensor):
    """A camera (a query's, or a map image's for verification) as PoseLib's camera dict: COLMAP's
    model name and parameters, as kapture gives them to pycolmap (PoseLib's models are COLMAP's,
    with the same parameter order)."""
    from kapture.converter.colmap.cameras import CAMERA_MODEL_NAME_ID, get_colmap_camera

    model_id, width, height, params, _ = get_colmap_camera(sensor)
    model = CAMERA_MODEL_NAME_ID[model_id][0]
    if model not in POSELIB_MODELS:
        raise InputError(sensor, f"PoseLib has no {model} camera model: localize with --ransac pycolmap")
    return {"model": model, "width": int(width), "height": int(height), "params": [float(v) for v in params]}


def pycolmap_solver(conf: LocalizeConfig, sensors):
    """solve(xy, xyz, sensor id) → (cam_from_world 3×4, inlier mask) or None: pycolmap's RANSAC PnP
    and pose refinement, kapture_pycolmap_localize.py's call and options."""
    import pycolmap

    options = pycolmap.AbsolutePoseEstimationOptions()
    for key in ("max_error", "min_inlier_ratio", "min_num_trials", "max_num_trials", "confidence"):
        setattr(options.ransac, key, getattr(conf, key))
    cameras = {s: _colmap_camera(sensors[s]) for s in sensors}

    def solve(xy, xyz, sensor):
        ret = pycolmap.absolute_pose_estimation(xy, xyz, cameras[sensor], options)
        if ret is None or ret["num_inliers"] == 0:
            return None
        return ret["cam_from_world"].matrix(), np.asarray(ret["inliers"], dtype=bool)

    return solve


def poselib_solver(conf: LocalizeConfig, sensors):
    """solve(xy, xyz, sensor id) → (cam_from_world 3×4, inlier mask) or None: PoseLib's LO-RANSAC on
    the same problem as pycolmap's: the threshold in pixels (both divide it by the mean focal length
    on undistorted points), min/max trials, confidence and COLMAP's dynamic-trials multiplier;
    the pose is then refined on the inliers with COLMAP's Cauchy loss of scale 1 px (PoseLib's own
    default is half the threshold). The inlier mask is RANSAC's, before refinement, as pycolmap's.
    COLMAP's ``min_inlier_ratio`` has no PoseLib counterpart, and COLMAP's LO-RANSAC only checks
    its range."""
    import poselib

    ransac_opt = {
        "max_reproj_error": float(conf.max_error),
        "min_iterations": int(conf.min_num_trials),
        "max_iterations": int(conf.max_num_trials),
        "success_prob": float(conf.confidence),
        "dyn_num_trials_mult": 3.0,  # COLMAP's dyn_num_trials_multiplier
    }
    bundle_opt = {"loss_type": "CAUCHY", "loss_scale": 1.0}
    cameras = {s: poselib_camera(sensors[s]) for s in sensors}

    def solve(xy, xyz, sensor):
        pose, info = poselib.estimate_absolute_pose(xy, xyz, cameras[sensor], ransac_opt, bundle_opt)
        mask = np.asarray(info["inliers"], dtype=bool)
        mat = pose.Rt
        if mask.sum() < MIN_INLIERS or not np.isfinite(mat).all():
            return None
        return mat, mask

    return solve


SOLVERS = {"poselib": poselib_solver, "pycolmap": pycolmap_solver}


def solver(conf: LocalizeConfig, q: Queries):
    if conf.ransac not in SOLVERS:
        raise InputError(conf.ransac, f"unknown RANSAC; choose from {RANSACS}")
    return SOLVERS[conf.ransac](conf, {s: q.kd.sensors[s] for s in set(q.sensors)})


def estimate_poses(c: Correspondences, m: MapIndex, q: Queries, conf: LocalizeConfig, solve=None):
    """Each query's RANSAC PnP with ``conf.ransac``, over threads: [(cam_from_world, inlier mask) or None]."""
    solve = solve or solver(conf, q)

    def pnp(i):
        lo, hi = c.bounds[i], c.bounds[i + 1]
        if hi == lo:
            return None
        return solve(c.xy[i][c.keypoint[lo:hi]], m.points_xyz[c.point[lo:hi]], q.sensors[i])

    # RANSAC is most of the time; pycolmap and PoseLib both release the GIL, and each query's result
    # is the same as in a serial loop (both seed their RANSAC per call)
    with ThreadPoolExecutor(worker_count(conf.workers)) as pool:
        return list(pool.map(pnp, range(len(q.names))))


def poses_agree(a, b, names, max_position=0.05, max_rotation_deg=0.5):
    """{name: bool}: both poses (world-to-camera kapture.PoseTransform, from ``a`` and ``b``) have
    camera centres within ``max_position`` metres and rotations within ``max_rotation_deg``, or
    neither dict holds the query (both unlocalized)."""
    import quaternion

    agree = {}
    for name in names:
        pa, pb = a.get(name), b.get(name)
        if pa is None or pb is None:
            agree[name] = pa is None and pb is None
            continue
        centre = np.linalg.norm(pa.inverse().t.ravel() - pb.inverse().t.ravel())
        angle = np.degrees(quaternion.rotation_intrinsic_distance(pa.r, pb.r))
        agree[name] = bool(centre <= max_position and angle <= max_rotation_deg)
    return agree
