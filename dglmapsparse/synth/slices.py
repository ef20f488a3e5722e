"""One slice written as kapture: the map sessions' images, features, points3d and observations,
the query sessions with ground-truth poses, the retrieved pairs, and ``truth/`` (for analysis only).

May import: pairs, synth.presets, synth.street, synth.retrieval.
"""

from pathlib import Path

import numpy as np

from .. import pairs
from .presets import CLASSES, DIM, GLOBAL_TYPE, WorldConfig, session_starts
from .retrieval import _global_config, _pairs, _write_global_features
from .street import (
    detect,
    distractor_descriptors,
    foliage_textures,
    image_weather,
    make_world,
    observed_descriptors,
    session_cameras,
    weather_change,
)

FRAME_INTERVAL_US = 100_000  # 10 frames a second, as a car at 20 m/s records every 2 m

# ---------------------------------------------------------------------------------------------
# writing kapture


def _pose(centre, R):
    import kapture
    import quaternion

    return kapture.PoseTransform(r=quaternion.from_rotation_matrix(R), t=-R @ centre)


def _write_session_images(folder, world, tree, conf, sessions, seed, textures, records, poses, on_image):
    """Detect and write keypoints/descriptors image by image (streamed: nothing kept but ids)."""
    from kapture.io.features import (
        get_descriptors_fullpath,
        get_keypoints_fullpath,
        image_descriptors_to_file,
        image_keypoints_to_file,
    )

    meta, starts = [], session_starts(conf)
    for s in sessions:
        cam_rng = np.random.default_rng([seed, 1, s])
        start_us = int(starts[s].timestamp()) * 1_000_000
        weather = weather_change(world, conf, seed, s)
        for f, (centre, R, cam) in enumerate(session_cameras(conf, cam_rng)):
            name = f"session_{s:02d}/cam{cam}/{f // 2:06d}.png"
            ts = start_us + (f // 2) * FRAME_INTERVAL_US  # the two cameras of a frame share its time
            rng = np.random.default_rng([seed, 2, s, f])
            ids, uv, depth = detect(world, tree, conf, centre, R, s, rng)
            own = image_weather(world, ids, conf, seed, s, f)
            desc = observed_descriptors(world, ids, s, textures, conf, rng, weather, centre, own)
            n_extra = rng.poisson(conf.distractor_ratio * len(ids))
            query = s >= len(conf.map_seasons)
            if query and conf.weather.keypoints:  # the detector's top-k: other texture fills what weather took
                n_extra = max(n_extra, int(rng.poisson(conf.weather.keypoints)) - len(ids))
            extra_uv = rng.uniform([0, 0], [conf.width, conf.height], (n_extra, 2)).astype(np.float32)
            order = rng.permutation(len(ids) + n_extra)  # keypoint files are not sorted by kind
            kps = np.r_[np.c_[uv, 4.0 + 20.0 / depth], np.c_[extra_uv, rng.uniform(2, 8, n_extra)]][order]
            look = conf.weather.distractor_look if query else 0.0
            descs = np.r_[desc, distractor_descriptors(n_extra, conf, rng, look)][order]
            kp_of_det = np.argsort(order)[: len(ids)]
            kpath = Path(get_keypoints_fullpath("r2d2", str(folder), name))
            kpath.parent.mkdir(parents=True, exist_ok=True)
            image_keypoints_to_file(str(kpath), kps.astype(np.float32))
            dpath = Path(get_descriptors_fullpath("r2d2", str(folder), name))
            dpath.parent.mkdir(parents=True, exist_ok=True)
            image_descriptors_to_file(str(dpath), descs.astype(np.float32))
            records[ts, f"cam{cam}"] = name
            poses[ts, f"cam{cam}"] = _pose(centre, R)
            meta.append((name, centre, cam, s, np.bincount(world.cls[ids], minlength=len(CLASSES))))
            on_image(name, ids, kp_of_det, depth, centre)
    return meta


def _write_kapture(folder, sensors, records, poses, meta, conf, seed, **reconstruction):
    """The kapture of sessions whose features ``_write_session_images`` wrote into ``folder``: their
    sensors, records, poses, feature configs, global features and ``reconstruction`` (map only)."""
    import kapture
    import kapture.io.csv as kcsv

    names = {m[0] for m in meta}
    kd = kapture.Kapture(
        sensors=sensors,
        records_camera=records,
        trajectories=poses,
        keypoints={"r2d2": kapture.Keypoints("r2d2", np.float32, 3, names)},
        descriptors={"r2d2": kapture.Descriptors("r2d2", np.float32, DIM, "r2d2", "L2", names)},
        global_features={GLOBAL_TYPE: _global_config(conf, names)},
        **reconstruction,
    )
    kcsv.kapture_to_dir(str(folder), kd)
    _write_global_features(folder, meta, conf, seed)
    (folder / "sensors" / "records_data").mkdir(parents=True, exist_ok=True)  # COLMAP checks it exists


def generate_slice(out, conf: WorldConfig, seed: int):
    """Write one slice (map, query, pairs, truth) into the fresh folder ``out``."""
    import kapture
    from scipy.spatial import cKDTree

    out = Path(out)
    world = make_world(conf, np.random.default_rng([seed, 0]))
    tree = cKDTree(world.xyz)
    textures = foliage_textures(world, conf, seed)
    n_map = len(conf.map_seasons)
    sensors = kapture.Sensors()
    for cam in (0, 1):
        sensors[f"cam{cam}"] = kapture.Camera(
            kapture.CameraType.PINHOLE,
            [conf.width, conf.height, conf.focal, conf.focal, conf.width / 2, conf.height / 2],
            name=f"camera looking at the {'left' if cam == 0 else 'right'} side",
        )

    # Map sessions: write features now, remember which keypoint saw which world point.
    map_dir = out / "map"
    records, poses = kapture.RecordsCamera(), kapture.Trajectories()
    seen = []  # (world id, image name, keypoint index) arrays per image

    depth_sum = np.zeros(len(world.xyz))
    x_min, x_max = np.full(len(world.xyz), np.inf), np.full(len(world.xyz), -np.inf)

    def remember(name, ids, kp, depth, centre):
        seen.append((name, ids, kp))
        np.add.at(depth_sum, ids, depth)
        x_min[ids] = np.minimum(x_min[ids], centre[0])
        x_max[ids] = np.maximum(x_max[ids], centre[0])

    map_meta = _write_session_images(map_dir, world, tree, conf, range(n_map), seed, textures, records, poses, remember)
    world_ids = np.concatenate([ids for _, ids, _ in seen])
    counts = np.bincount(world_ids, minlength=len(world.xyz))
    in_map = np.flatnonzero(counts >= 2)  # triangulable: seen at least twice
    map_row = np.full(len(world.xyz), -1)
    map_row[in_map] = np.arange(len(in_map))
    observations = kapture.Observations()
    for name, ids, kp in seen:
        rows = map_row[ids]
        for r, k in zip(rows[rows >= 0].tolist(), kp[rows >= 0].tolist()):
            observations.add(r, "r2d2", name, k)
    rng = np.random.default_rng([seed, 3])
    # triangulation error: depth^2 x pixel noise / (focal x baseline), large for short tracks
    depth = depth_sum[in_map] / counts[in_map]
    baseline = np.maximum(x_max[in_map] - x_min[in_map], 0.5 * conf.frame_spacing)
    sigma = np.maximum(conf.map_position_noise, depth**2 * conf.pixel_noise / (conf.focal * baseline))
    sigma = np.maximum(sigma, conf.depth_noise * depth)
    xyz_map = world.xyz[in_map] + rng.normal(0, 1, (len(in_map), 3)) * sigma[:, None]
    points3d = kapture.Points3d(np.c_[xyz_map, np.full((len(in_map), 3), 128.0)])
    reconstruction = dict(points3d=points3d, observations=observations)
    _write_kapture(map_dir, sensors, records, poses, map_meta, conf, seed, **reconstruction)

    # Query sessions: features and ground-truth poses, no reconstruction.
    query_dir = out / "query"
    q_records, q_poses = kapture.RecordsCamera(), kapture.Trajectories()
    query_meta = _write_session_images(
        query_dir,
        world,
        tree,
        conf,
        range(n_map, len(world.seasons)),
        seed,
        textures,
        q_records,
        q_poses,
        lambda *a: None,
    )
    _write_kapture(query_dir, sensors, q_records, q_poses, query_meta, conf, seed)

    def arrays(meta):
        return [m[0] for m in meta], np.array([m[1] for m in meta]), np.array([m[2] for m in meta])

    mn, mc, mcam = arrays(map_meta)
    qn, qc, qcam = arrays(query_meta)
    look = conf.retrieval
    if look.pairs == "poses":
        query_pairs = _pairs(qn, qc, qcam, mn, mc, mcam, look.query_topk)
        map_pairs = _pairs(mn, mc, mcam, mn, mc, mcam, look.map_topk, exclude_self=True)
        (out / "pairs_query_map.txt").write_text(query_pairs)
        (out / "pairs_map.txt").write_text(map_pairs)
    else:  # kapture-localization's retrieval on the global features just written
        pairs.write_table(out / "pairs_query_map.txt", pairs.retrieve(query_dir, map_dir, look.query_topk))
        pairs.write_table(out / "pairs_map.txt", pairs.retrieve(map_dir, map_dir, look.map_topk))
    near = pairs.has_near_pair(out / "pairs_query_map.txt", dict(zip(qn, qc)), dict(zip(mn, mc)), 5.0)

    truth = out / "truth"
    truth.mkdir()
    np.savez_compressed(
        truth / "world.npz",
        xyz=world.xyz,
        cls=world.cls,
        alive=world.alive,
        crowns=world.crowns,
        saliency=world.saliency,
        map_point_world_id=in_map,
        map_obs_count=counts[in_map],
    )
    (truth / "README.txt").write_text(
        "Ground truth of the synthetic world, for analysis and plots only: no method may read it.\n"
        f"classes: {list(CLASSES)}; alive[point, session]; map_point_world_id[map point row] = world id\n"
    )
    return dict(
        n_world_points=len(world.xyz),
        n_map_points=len(in_map),
        n_map_images=len(mn),
        n_query_images=len(qn),
        n_map_observations=int((map_row[world_ids] >= 0).sum()),
        # share of query images (per camera) whose pairs hold a map image within 5 m of them
        retrieval_success={f"cam{c}": float(np.mean([near[n] for n, q in zip(qn, qcam) if q == c])) for c in (0, 1)},
        map_points_per_class={c: int((world.cls[in_map] == i).sum()) for i, c in enumerate(CLASSES)},
        mean_map_obs_per_class={
            c: float(counts[in_map][world.cls[in_map] == i].mean()) if (world.cls[in_map] == i).any() else 0.0
            for i, c in enumerate(CLASSES)
        },
    )
