"""The street itself and what a camera sees of it: the world's points (facades, poles, tree crowns
and trunks, parked cars, ground) with their lifetimes, base descriptors and saliency, the
sessions' camera paths, detection with occlusion by crowns, and per-observation descriptors
(foliage's seasonal textures).

May import: synth.presets.
"""

from dataclasses import dataclass
from typing import Tuple

import numpy as np

from .presets import CAR, CLASSES, DIM, FACADE, FOLIAGE, GROUND, POLE, Appearance, WorldConfig

# ---------------------------------------------------------------------------------------------
# the world


@dataclass
class World:
    xyz: np.ndarray  # (N, 3)
    cls: np.ndarray  # (N,) index into CLASSES
    alive: np.ndarray  # (N, n_sessions) bool: present in that session
    base: np.ndarray  # (N, DIM) float32 unit descriptors
    crowns: np.ndarray  # (T, 4) centre xyz, radius
    own_crown: np.ndarray  # (N,) crown index of foliage points, -1 otherwise
    seasons: Tuple[str, ...]
    saliency: np.ndarray  # (N,) per-point repeatability, relative to its class's mean


def _unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def base_descriptors(cls, look: Appearance, rng):
    """Unit descriptors: ``strength`` x a texture word (one of the class's own with probability
    ``preferred``, else any) plus a per-point part orthogonal to it in expectation."""
    words = _unit(np.random.default_rng([len(CLASSES), look.words, 104729]).normal(size=(look.words, DIM)))
    word = rng.integers(0, look.words, len(cls))
    own_word = rng.random(len(cls)) < look.preferred
    for c, name in enumerate(CLASSES):
        pick = np.flatnonzero(own_word & (cls == c))
        word[pick] = np.asarray(look.class_words[name])[rng.integers(0, len(look.class_words[name]), len(pick))]
    own = _unit(rng.normal(size=(len(cls), DIM)))
    return _unit(look.strength * words[word] + np.sqrt(1 - look.strength**2) * own)


def _along(rng, length, spacing):
    """Positions every ``spacing`` m (jittered) along the street."""
    x = np.arange(spacing / 2, length, spacing)
    return x + rng.uniform(-0.25, 0.25, len(x)) * spacing


def make_world(conf: WorldConfig, rng) -> World:
    seasons = tuple(conf.map_seasons) + tuple(conf.query_seasons)
    n_sessions = len(seasons)
    parts = []  # (xyz, cls, alive or None, own_crown)
    crowns = []
    for side in (1.0, -1.0):
        # facades: buildings side by side, each at its own setback
        x0 = 0.0
        while x0 < conf.street_length:
            w = rng.uniform(*conf.building_width)
            h = rng.uniform(*conf.building_height)
            y = side * rng.uniform(*conf.facade_setback)
            n = rng.poisson(conf.facade_density * w * h)
            xs = rng.uniform(x0, min(x0 + w, conf.street_length), n)
            parts.append((np.c_[xs, np.full(n, y), rng.uniform(0, h, n)], FACADE, None, -1))
            x0 += w
        for x in _along(rng, conf.street_length, conf.pole_spacing):
            n = rng.poisson(conf.pole_density * conf.pole_height)
            p = np.c_[np.full(n, x), np.full(n, side * conf.pole_offset), rng.uniform(0, conf.pole_height, n)]
            parts.append((p + rng.normal(0, 0.05, p.shape) * [1, 1, 0], POLE, None, -1))
        for x in _along(rng, conf.street_length, conf.tree_spacing):
            r = rng.uniform(*conf.crown_radius)
            c = np.array([x, side * (conf.tree_offset + rng.uniform(-0.5, 0.5)), conf.crown_height])
            crowns.append(np.r_[c, r])
            d = _unit(rng.normal(size=(conf.crown_points, 3))).astype(np.float64)
            p = c + d * r * rng.uniform(0.85, 1.0, (conf.crown_points, 1))
            parts.append((p, FOLIAGE, None, len(crowns) - 1))
            # the trunk is wood: as stable as a pole
            n = rng.poisson(conf.pole_density * (conf.crown_height - r))
            parts.append(
                (np.c_[np.full(n, x), np.full(n, c[1]), rng.uniform(0, conf.crown_height - r, n)], POLE, None, -1)
            )
        # parked cars, a new set in every session
        for x in _along(rng, conf.street_length, conf.parking_spacing):
            for s in range(n_sessions):
                if rng.random() < conf.parking_occupancy:
                    n = conf.car_points
                    p = np.c_[
                        x + rng.uniform(-2.2, 2.2, n),
                        np.full(n, side * (conf.parking_offset - 0.9)),
                        rng.uniform(0.3, 1.5, n),
                    ]
                    alive = np.zeros(n_sessions, bool)
                    alive[s] = True
                    parts.append((p, CAR, alive, -1))
    n = rng.poisson(conf.ground_density * conf.street_length * 2 * conf.ground_halfwidth)
    g = np.c_[
        rng.uniform(0, conf.street_length, n),
        rng.uniform(-conf.ground_halfwidth, conf.ground_halfwidth, n),
        np.zeros(n),
    ]
    parts.append((g, GROUND, None, -1))

    xyz = np.concatenate([p[0] for p in parts])
    cls = np.concatenate([np.full(len(p[0]), p[1]) for p in parts]).astype(np.int64)
    own_crown = np.concatenate([np.full(len(p[0]), p[3]) for p in parts]).astype(np.int64)
    alive = np.ones((len(xyz), n_sessions), bool)
    offset = 0
    for p, c, a, _ in parts:
        if a is not None:
            alive[offset : offset + len(p)] = a
        offset += len(p)
    # foliage lifetime: each leaf point is present in a season with that season's leaf share
    leaves = np.array([conf.seasons[s].leaves for s in seasons])
    is_leaf = cls == FOLIAGE
    alive[is_leaf] = rng.random((is_leaf.sum(), n_sessions)) < leaves

    base = base_descriptors(cls, conf.appearance, rng)
    # ground: near-duplicates of a few prototypes (which carry ground's appearance), ambiguous
    is_ground = cls == GROUND
    prototypes = base_descriptors(np.full(conf.ground_prototypes, GROUND), conf.appearance, rng)
    own = _unit(rng.normal(size=(is_ground.sum(), DIM)))
    base[is_ground] = _unit(
        prototypes[rng.integers(0, conf.ground_prototypes, is_ground.sum())] + conf.ground_spread * own
    )
    saliency = np.empty(len(xyz))
    for c, name in enumerate(CLASSES):  # relative to the class's mean: 1 = a typical point
        a, b = conf.saliency[name]
        saliency[cls == c] = rng.beta(a, b, (cls == c).sum()) * (a + b) / a
    return World(xyz, cls, alive, base, np.array(crowns).reshape(-1, 4), own_crown, seasons, saliency)


# ---------------------------------------------------------------------------------------------
# cameras and what they see


def rotation(yaw, pitch, side):
    """World-to-camera rotation of a camera looking at the street side ``side`` (+1: +y)."""
    fwd = np.array([np.sin(yaw) * side, side * np.cos(yaw) * np.cos(pitch), np.sin(pitch)])
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd])


def session_cameras(conf: WorldConfig, rng):
    """(centre, R_world_to_cam, camera index) of every frame of one session."""
    x = np.arange(conf.frame_spacing / 2, conf.street_length, conf.frame_spacing)
    x = x + rng.uniform(-0.3, 0.3, len(x)) * conf.frame_spacing
    lane = conf.lane_offset * rng.choice([-1, 1]) + rng.normal(0, conf.lane_jitter)
    frames = []
    for xi in x:
        centre = np.array([xi, lane + rng.normal(0, 0.1), conf.cam_height])
        for cam, side in enumerate((1.0, -1.0)):
            yaw = np.deg2rad(rng.normal(0, conf.yaw_jitter_deg))
            frames.append((centre, rotation(yaw, np.deg2rad(conf.pitch_deg), side), cam))
    return frames


def _occluded_by_crowns(world, centre, idx, opacity, rng):
    """Which of the points ``idx`` a tree crown hides from ``centre`` (ray-sphere tests)."""
    if len(world.crowns) == 0 or opacity <= 0:
        return np.zeros(len(idx), bool)
    c, r = world.crowns[:, :3], world.crowns[:, 3]
    d = world.xyz[idx] - centre
    length = np.linalg.norm(d, axis=1)
    u = d / length[:, None]
    oc = c - centre  # (T, 3)
    t = u @ oc.T  # (n, T) distance along the ray to the crown centre's foot
    dist2 = (oc**2).sum(1)[None, :] - t**2
    crosses = (dist2 < r[None, :] ** 2) & (t > 0) & (t < length[:, None] - r[None, :] * 0.5)
    # leaves are seen through the gaps of their own crown, but not through other crowns
    crosses[np.arange(len(idx)), np.maximum(world.own_crown[idx], 0)] &= world.own_crown[idx] < 0
    hidden = crosses.any(1) & (rng.random(len(idx)) < opacity)
    return hidden


def detect(world, tree, conf: WorldConfig, centre, R, session, rng):
    """World ids and pixel positions of the points this camera detects."""
    season = conf.seasons[world.seasons[session]]
    idx = np.array(tree.query_ball_point(centre, conf.max_range), dtype=np.int64)
    idx = idx[world.alive[idx, session]] if len(idx) else idx
    pc = (world.xyz[idx] - centre) @ R.T
    front = pc[:, 2] > 0.5
    idx, pc = idx[front], pc[front]
    uv = conf.focal * pc[:, :2] / pc[:, 2:3] + [conf.width / 2, conf.height / 2]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < conf.width) & (uv[:, 1] >= 0) & (uv[:, 1] < conf.height)
    idx, pc, uv = idx[inside], pc[inside], uv[inside]
    cls = world.cls[idx]
    rng_dist = np.linalg.norm(pc, axis=1)
    rate = np.array([conf.detect[c] for c in CLASSES])[cls]
    p = np.minimum(1.0, rate * world.saliency[idx])
    # Resolution: beyond resolution_depth a texture's detail shrinks below the detector's finest
    # scale, so fewer of its keypoints are found. The footprint of a frame grows with depth too,
    # so the two cancel and how often a point is observed no longer grows with its distance.
    p = p * np.minimum(1.0, conf.resolution_depth / np.maximum(rng_dist, 1e-6))
    p = np.where(cls == GROUND, p * season.ground * (rng_dist < conf.ground_range), p)
    keep = rng.random(len(idx)) < p
    keep[keep] &= ~_occluded_by_crowns(world, centre, idx[keep], season.crown_opacity, rng)
    uv = uv[keep] + rng.normal(0, conf.pixel_noise, (keep.sum(), 2))
    return idx[keep], uv.astype(np.float32), rng_dist[keep]


def observed_descriptors(world, ids, session, textures, conf: WorldConfig, rng):
    """Per-observation descriptors: the point's own, its season's for foliage, plus noise."""
    d = world.base[ids].copy()
    leaf = world.cls[ids] == FOLIAGE
    if leaf.any():
        row, by_texture = textures
        d[leaf] = by_texture[conf.seasons[world.seasons[session]].texture][row[ids[leaf]]]
    return _unit(d + conf.desc_noise / np.sqrt(DIM) * rng.normal(size=d.shape))


def foliage_textures(world, conf: WorldConfig, seed):
    """Leaf descriptors per texture id: (rows by world id, descriptors of the leaves only)."""
    leaf = np.flatnonzero(world.cls == FOLIAGE)
    row = np.full(len(world.xyz), -1)
    row[leaf] = np.arange(len(leaf))
    out = {}
    for texture in sorted({conf.seasons[s].texture for s in world.seasons}):
        rng = np.random.default_rng([seed, 7919, texture])
        drift = rng.normal(size=(len(leaf), DIM)) / np.sqrt(DIM)
        out[texture] = _unit(world.base[leaf] + conf.season_drift * drift) if texture else world.base[leaf]
    return row, out
