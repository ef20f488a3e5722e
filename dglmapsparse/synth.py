"""A synthetic long-term street benchmark, written as real kapture (the embedded default).

The paper's problem in a street one can generate offline: a map from six old sessions, queries
from six new ones whose appearance changed, two cameras looking at the two sides of the street.
What makes the problem hard for ILP(map) is built into the world's physics, after the probe in
``shared/notes/synthetic-world-probe.md``: what the map saw most is what changes.

- Facades and poles are *stable*: present in every session, descriptors that stay close.
  Tree crowns hide facades in the leafy mapping seasons, so the map observes them less often.
- Foliage is texture-rich and well observed in the leafy mapping seasons (every leaf about
  equally repeatable), but every season change gives it a new texture (descriptors ~75 degrees
  away) and most leaves are gone in winter.
- Ground texture is seen by many consecutive frames (up to 12 m away), so its observation
  counts are high, but its descriptors are near-duplicates of a few prototypes: ambiguous.
- Parked cars are transient: each car exists in one session only; they fill every slot.
- Repeatability varies from point to point (a per-point saliency, the same in all sessions), so
  among stable points the map's counts do tell which ones a query will detect; short tracks are
  triangulated with errors of depth^2 x pixel noise / (focal x baseline).
- Detection falls with distance beyond ``resolution_depth`` (texture shrinks below the
  detector's scale) while a frame's footprint grows with it, so how often a point is observed
  does not depend on how far it is, nor on which lane the map sessions drove in (version 1's
  failing seed: its map drove mostly in one lane and ILP(map) kept the far side).
- Descriptors carry partial appearance (``Appearance``): class-preferred texture words plus a
  per-point part; a linear probe on a point's mean descriptor tells stable points from the
  rest well above chance, not perfectly (``experiments/probe_world.py``).
- Every image has a global descriptor (``Retrieval``: the place's stable appearance, the
  season's, the street's repeated style, noise), and the image pairs come from
  kapture-localization's retrieval on them, which can fail under seasonal change.

Each slice is written as ``SLICE/map`` (sessions 0-5: sensors, poses, R2D2-like float32 x 128
keypoints/descriptors, global features, points3d = mapping points detected at least twice, with
position noise, and their observations), ``SLICE/query`` (sessions 6-11 with ground-truth poses
in ``sensors/trajectories.txt``, where kapture-localization's evaluation reads them, and their
features), retrieved image pairs ``SLICE/pairs_query_map.txt`` and ``SLICE/pairs_map.txt``, and
``SLICE/truth/``: each point's class and lifetime, which only analysis and plots may read.
Every parameter is a field of ``WorldConfig``; ``--config FILE.json`` overrides any of them.
"""

import argparse
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, Tuple

import numpy as np

from . import pairs
from .config import override, read_json
from .io_utils import InputError, atomic_dir, to_json

logger = logging.getLogger(__name__)

CLASSES = ("facade", "pole", "foliage", "ground", "car")
FACADE, POLE, FOLIAGE, GROUND, CAR = range(len(CLASSES))
DIM = 128
GLOBAL_TYPE = "place_season"  # the global features' type name in kapture
WORLD_VERSION = 2  # bumped whenever a preset's world changes


@dataclass(frozen=True)
class Season:
    leaves: float  # share of foliage points present
    texture: int  # foliage appearance: seasons sharing it share leaf descriptors
    crown_opacity: float  # chance that a tree crown hides what lies behind it
    ground: float  # ground detectability (snow hides it in winter, and changes how the street looks)


def _seasons():
    return {
        "summer": Season(1.0, 0, 0.9, 1.0),
        "late_summer": Season(1.0, 0, 0.85, 1.0),
        "autumn": Season(0.9, 1, 0.7, 1.0),
        "winter": Season(0.1, 2, 0.1, 0.3),
        "spring": Season(0.6, 3, 0.5, 1.0),
    }


@dataclass(frozen=True)
class Appearance:
    """Local descriptors: a shared dictionary of texture *words* (a window corner, a leaf blob, a
    kerb edge, ...) of which each class prefers a few, plus a per-point part that makes matching
    possible. What a descriptor says about its class is partial by construction: a point takes
    one of its class's words with probability ``preferred``, else any word, and cars share a word
    with facades (glass, corners)."""

    words: int = 16
    strength: float = 0.5  # norm of the word part of a unit base descriptor (0: no class information)
    preferred: float = 0.8
    class_words: Dict[str, Tuple[int, ...]] = field(
        default_factory=lambda: dict(
            facade=(0, 1, 2, 3), pole=(4, 5), foliage=(6, 7, 8, 9), ground=(10, 11), car=(12, 13, 1)
        )
    )


@dataclass(frozen=True)
class Retrieval:
    """Per-image global descriptors and the image pairs retrieved with them.

    An image's global descriptor is the mix of what it shows, weighted by its share of the
    image's keypoints: facades and poles give the place's stable appearance (a smooth random
    field along each side of the street, correlated over ``place_scale`` m), foliage its
    season's appearance of that place, the ground the street's (nearly the same everywhere,
    different under snow), parked cars a session's own; plus per-image noise. Under seasonal
    change only the stable part is shared with the map, so retrieval fails where the map saw
    mostly leaves."""

    pairs: str = "retrieval"  # pairs_*.txt from the global features ("retrieval") or from the true poses ("poses")
    dim: int = 256
    place_scale: float = 3.0
    aliasing: float = 0.7  # share of the stable appearance that is the street's style, correlated over style_scale m
    style_scale: float = 25.0
    ground_scale: float = 40.0
    noise: float = 0.25
    query_topk: int = 10  # map images per query
    map_topk: int = 5  # map images per map image (for the mapping pipeline)


@dataclass
class WorldConfig:
    street_length: float = 200.0  # m, per slice
    frame_spacing: float = 2.0  # m between consecutive frames of a session
    map_seasons: Tuple[str, ...] = ("summer", "summer", "late_summer", "summer", "late_summer", "summer")
    query_seasons: Tuple[str, ...] = ("autumn", "autumn", "winter", "winter", "spring", "winter")
    # cameras: one looking at each side of the street (cam0: +y, cam1: -y)
    width: int = 640
    height: int = 480
    focal: float = 500.0
    cam_height: float = 1.6
    lane_offset: float = 1.5
    lane_jitter: float = 0.4
    yaw_jitter_deg: float = 4.0
    pitch_deg: float = 8.0  # looking slightly up, at the facades
    max_range: float = 40.0
    ground_range: float = 12.0  # ground texture is resolvable only this close
    resolution_depth: float = 6.0  # m: detection probability falls as resolution_depth / depth beyond it
    pixel_noise: float = 0.7
    map_position_noise: float = 0.03  # m, on triangulated map points
    # structure (densities in points per m^2 or per m)
    facade_setback: Tuple[float, float] = (12.0, 20.0)
    building_width: Tuple[float, float] = (8.0, 30.0)
    building_height: Tuple[float, float] = (6.0, 16.0)
    facade_density: float = 1.0
    pole_spacing: float = 15.0
    pole_offset: float = 6.0
    pole_height: float = 6.0
    pole_density: float = 5.0
    tree_spacing: float = 11.0
    tree_offset: float = 8.0
    crown_height: float = 5.5
    crown_radius: Tuple[float, float] = (2.2, 3.2)
    crown_points: int = 160
    ground_density: float = 0.25
    ground_halfwidth: float = 10.0
    ground_prototypes: int = 12
    parking_spacing: float = 6.0
    parking_offset: float = 4.0
    parking_occupancy: float = 1.0
    car_points: int = 80
    # detection probability and descriptor behaviour per class
    detect: Dict[str, float] = field(
        default_factory=lambda: dict(facade=0.6, pole=0.65, foliage=0.8, ground=2.0, car=0.8)
    )
    desc_noise: float = 0.25  # norm of the per-observation descriptor perturbation
    ground_spread: float = 0.15  # a ground point's own part around its prototype
    season_drift: float = 4.0  # norm of foliage's per-texture change: a new leaf texture (~75 degrees)
    # Repeatability varies from point to point (salient corners vs faint texture), the same in
    # every session: what the map detected often, a query is likely to detect too.
    # Many points are faint (seen once or twice, like the short tracks of real SfM maps), a few
    # are salient. Detection rate = min(1, class rate x saliency / mean saliency).
    saliency: Dict[str, Tuple[float, float]] = field(
        default_factory=lambda: dict(
            facade=(0.5, 1.0), pole=(0.5, 1.0), foliage=(16.0, 16.0), ground=(0.5, 1.0), car=(0.5, 1.0)
        )
    )  # Beta(a, b) per class
    distractor_ratio: float = 0.15  # unmatched keypoints per detected one
    seasons: Dict[str, Season] = field(default_factory=_seasons)
    appearance: Appearance = field(default_factory=Appearance)
    retrieval: Retrieval = field(default_factory=Retrieval)


@dataclass
class Preset:
    n_slices: int
    world: WorldConfig


PRESETS = {
    "tiny": Preset(1, WorldConfig(street_length=24.0, frame_spacing=4.0)),
    "small": Preset(3, WorldConfig()),
    # the paper's appendix table for one CMU slice: ~1,400 map images, 420k points, 2.8M kpts
    "paper": Preset(
        1,
        WorldConfig(
            street_length=234.0,
            facade_density=43.5,
            crown_points=7000,
            ground_density=10.9,
            pole_density=219.0,
            car_points=510,
            # CMU maps hold many short tracks (6.7 observations per point in the paper's table)
            detect=dict(facade=0.23, pole=0.25, foliage=0.31, ground=0.77, car=0.3),
        ),
    ),
}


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


def _smooth_field(key, conf: WorldConfig, scale):
    """A random unit vector per position along the street, correlated over ``scale`` m:
    white noise on a grid, Gaussian-smoothed; returns f(x) -> (n, dim)."""
    from scipy.ndimage import gaussian_filter1d

    step = max(0.25, scale / 4)
    grid = np.arange(-3 * scale, conf.street_length + 3 * scale + step, step)
    noise = np.random.default_rng(key).normal(size=(len(grid), conf.retrieval.dim))
    values = gaussian_filter1d(noise, scale / step, axis=0, mode="nearest")

    def at(x):
        i = np.clip(np.searchsorted(grid, x) - 1, 0, len(grid) - 2)
        w = ((x - grid[i]) / step)[:, None]
        return _unit((1 - w) * values[i] + w * values[i + 1])

    return at


def global_descriptors(meta, conf: WorldConfig, seed):
    """One global descriptor per image of ``meta``: the appearance of what it shows (see
    ``Retrieval``), each class weighted by its share of the image's detections."""
    look = conf.retrieval
    x = np.array([m[1][0] for m in meta])
    cams, sessions = np.array([m[2] for m in meta]), np.array([m[3] for m in meta])
    share = np.array([m[4] for m in meta], dtype=np.float64)
    share /= np.maximum(share.sum(1, keepdims=True), 1)
    g = look.noise * _unit(np.random.default_rng([seed, 12, sessions.min()]).normal(size=(len(meta), look.dim)))
    g = g.astype(np.float64)
    for s in np.unique(sessions):
        season = conf.seasons[(tuple(conf.map_seasons) + tuple(conf.query_seasons))[s]]
        snow = int(season.ground < 1)
        at_s = sessions == s
        g[at_s] += share[at_s, GROUND, None] * _smooth_field([seed, 13, snow], conf, look.ground_scale)(x[at_s])
        for cam in np.unique(cams):
            i = np.flatnonzero(at_s & (cams == cam))
            stable = share[i, FACADE] + share[i, POLE]
            # a street's buildings repeat their style: part of what a place looks like is shared
            # with the places around it (aliasing), the rest is its own
            place = np.sqrt(1 - look.aliasing) * _smooth_field([seed, 14, cam], conf, look.place_scale)(x[i])
            place += np.sqrt(look.aliasing) * _smooth_field([seed, 17, cam], conf, look.style_scale)(x[i])
            g[i] += stable[:, None] * place
            leaves = _smooth_field([seed, 15, cam, season.texture], conf, look.place_scale)(x[i])
            g[i] += share[i, FOLIAGE, None] * leaves
            g[i] += share[i, CAR, None] * _smooth_field([seed, 16, cam, s], conf, look.place_scale)(x[i])
    return _unit(g)


def _write_global_features(folder, meta, conf, seed):
    from kapture.io.features import get_global_features_fullpath, image_global_features_to_file

    for m, g in zip(meta, global_descriptors(meta, conf, seed)):
        path = Path(get_global_features_fullpath(GLOBAL_TYPE, str(folder), m[0]))
        path.parent.mkdir(parents=True, exist_ok=True)
        image_global_features_to_file(str(path), g.astype(np.float32))


# ---------------------------------------------------------------------------------------------
# writing kapture


def _pose(centre, R):
    import kapture
    import quaternion

    return kapture.PoseTransform(r=quaternion.from_rotation_matrix(R), t=-R @ centre)


def _pairs(names_a, centres_a, cams_a, names_b, centres_b, cams_b, k, exclude_self=False):
    """Pose-based retrieval: each image of A with the k nearest images of B of the same camera."""
    from scipy.spatial import cKDTree

    lines = []
    for cam in np.unique(cams_a):
        ia, ib = np.flatnonzero(cams_a == cam), np.flatnonzero(cams_b == cam)
        kk = min(k + exclude_self, len(ib))
        dist, nn = cKDTree(centres_b[ib]).query(centres_a[ia], k=kk)
        dist, nn = dist.reshape(len(ia), kk), nn.reshape(len(ia), kk)
        for row, a in enumerate(ia):
            pairs = [
                (ib[j], d) for j, d in zip(nn[row], dist[row]) if not (exclude_self and names_b[ib[j]] == names_a[a])
            ]
            lines += [f"{names_a[a]}, {names_b[b]}, {1.0 / (1.0 + d):.6f}" for b, d in pairs[:k]]
    return "# kapture format: 1.1\n# query_image, map_image, score\n" + "\n".join(lines) + "\n"


def _global_config(conf, names):
    import kapture

    return kapture.GlobalFeatures(GLOBAL_TYPE, np.float32, conf.retrieval.dim, "L2", set(names))


def _write_session_images(folder, world, tree, conf, sessions, seed, textures, records, poses, on_image):
    """Detect and write keypoints/descriptors image by image (streamed: nothing kept but ids)."""
    from kapture.io.features import (
        get_descriptors_fullpath,
        get_keypoints_fullpath,
        image_descriptors_to_file,
        image_keypoints_to_file,
    )

    meta = []
    for s in sessions:
        cam_rng = np.random.default_rng([seed, 1, s])
        for f, (centre, R, cam) in enumerate(session_cameras(conf, cam_rng)):
            name = f"session_{s:02d}/cam{cam}/{f // 2:06d}.png"
            ts = s * 1_000_000 + f // 2
            rng = np.random.default_rng([seed, 2, s, f])
            ids, uv, depth = detect(world, tree, conf, centre, R, s, rng)
            desc = observed_descriptors(world, ids, s, textures, conf, rng)
            n_extra = rng.poisson(conf.distractor_ratio * len(ids))
            extra_uv = rng.uniform([0, 0], [conf.width, conf.height], (n_extra, 2)).astype(np.float32)
            order = rng.permutation(len(ids) + n_extra)  # keypoint files are not sorted by kind
            kps = np.r_[np.c_[uv, 4.0 + 20.0 / depth], np.c_[extra_uv, rng.uniform(2, 8, n_extra)]][order]
            descs = np.r_[desc, _unit(rng.normal(size=(n_extra, DIM)))][order]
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


def generate_slice(out, conf: WorldConfig, seed: int):
    """Write one slice (map, query, pairs, truth) into the fresh folder ``out``."""
    import kapture
    import kapture.io.csv as kcsv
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
    xyz_map = world.xyz[in_map] + rng.normal(0, 1, (len(in_map), 3)) * sigma[:, None]
    map_names = [m[0] for m in map_meta]
    kd = kapture.Kapture(
        sensors=sensors,
        records_camera=records,
        trajectories=poses,
        keypoints={"r2d2": kapture.Keypoints("r2d2", np.float32, 3, set(map_names))},
        descriptors={"r2d2": kapture.Descriptors("r2d2", np.float32, DIM, "r2d2", "L2", set(map_names))},
        global_features={GLOBAL_TYPE: _global_config(conf, map_names)},
        points3d=kapture.Points3d(np.c_[xyz_map, np.full((len(in_map), 3), 128.0)]),
        observations=observations,
    )
    kcsv.kapture_to_dir(str(map_dir), kd)
    _write_global_features(map_dir, map_meta, conf, seed)
    (map_dir / "sensors" / "records_data").mkdir(parents=True, exist_ok=True)  # COLMAP checks it exists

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
    q_names = [m[0] for m in query_meta]
    kq = kapture.Kapture(
        sensors=sensors,
        records_camera=q_records,
        trajectories=q_poses,
        keypoints={"r2d2": kapture.Keypoints("r2d2", np.float32, 3, set(q_names))},
        descriptors={"r2d2": kapture.Descriptors("r2d2", np.float32, DIM, "r2d2", "L2", set(q_names))},
        global_features={GLOBAL_TYPE: _global_config(conf, q_names)},
    )
    kcsv.kapture_to_dir(str(query_dir), kq)
    _write_global_features(query_dir, query_meta, conf, seed)
    (query_dir / "sensors" / "records_data").mkdir(parents=True, exist_ok=True)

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


def world_config(preset="tiny", overrides=None, config=None) -> WorldConfig:
    """The preset's WorldConfig with a JSON config file's fields, then ``overrides``, applied."""
    if preset not in PRESETS:
        raise InputError(preset, f"unknown preset; choose from {sorted(PRESETS)}")
    conf = PRESETS[preset].world
    if config is not None:
        conf = check(override(conf, read_json(config), config), config)
    return check(override(conf, overrides or {}, "overrides"), "overrides")


def check(conf: WorldConfig, source) -> WorldConfig:
    """Values that have the right type but make no world."""
    for s in tuple(conf.map_seasons) + tuple(conf.query_seasons):
        if s not in conf.seasons:
            raise InputError(source, f"season {s!r} is not defined; seasons: {', '.join(conf.seasons)}")
    if conf.retrieval.pairs not in ("retrieval", "poses"):
        raise InputError(source, f"retrieval.pairs: {conf.retrieval.pairs!r}, expected 'retrieval' or 'poses'")
    look = conf.appearance
    if not (0 <= look.strength < 1 and 0 <= look.preferred <= 1):
        raise InputError(source, "appearance.strength must lie in [0, 1), appearance.preferred in [0, 1]")
    for name, words in look.class_words.items():
        if not words or min(words) < 0 or max(words) >= look.words:
            raise InputError(source, f"appearance.class_words.{name}: word ids must lie in 0..{look.words - 1}")
    return conf


def check_same_world(world_dir, preset, seed, config=None):
    """Stop when an existing world folder was generated with another version, seed or config
    than the one asked for: a rerun must not silently reuse a different world."""
    info_file = Path(world_dir) / "world.json"
    info = json.loads(info_file.read_text())
    asked = dict(version=WORLD_VERSION, preset=preset, seed=seed, config=asdict(world_config(preset, config=config)))
    asked = json.loads(json.dumps(asked))  # as world.json holds it: tuples become lists
    differ = [k for k in asked if asked[k] != info.get(k)]
    if differ:
        raise InputError(
            info_file, f"this world differs from the one asked for ({', '.join(differ)}): use another --out"
        )


def main(preset="tiny", seed=0, out="data/synthetic", triangulate=False, overrides=None, config=None):
    """Write every slice of a preset into ``out`` (atomically) and a world.json describing it:
    the world version, preset, seed and the full effective configuration."""
    conf = world_config(preset, overrides, config)
    summary = {}
    with atomic_dir(out) as tmp:
        for k in range(PRESETS[preset].n_slices):
            slice_dir = tmp / f"slice{k}"
            summary[f"slice{k}"] = generate_slice(slice_dir, conf, seed * 1000 + k)
            if triangulate:
                from . import triangulate as tri

                tri.main(slice_dir / "map", slice_dir / "map_colmap", pairs=slice_dir / "pairs_map.txt")
            logger.info("slice %d: %s", k, summary[f"slice{k}"])
        info = dict(version=WORLD_VERSION, preset=preset, seed=seed, config=asdict(conf), slices=summary)
        (tmp / "world.json").write_text(to_json(info, indent=1) + "\n")
    for name, s in summary.items():
        print(
            f"{out}/{name}: {s['n_map_images']} map images, {s['n_query_images']} query images, "
            f"{s['n_map_points']} map points, {s['n_map_observations']} map observations; "
            f"map points per class {s['map_points_per_class']}; retrieval within 5 m {s['retrieval_success']}"
        )
    return summary


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    parser.add_argument("--seed", type=int, default=0, help="world seed: same seed, byte-identical output")
    parser.add_argument("--out", required=True, help="output folder (one sub-folder per slice)")
    parser.add_argument(
        "--config",
        help="JSON file of WorldConfig fields to change on top of the preset, nested ones included "
        '(e.g. {"appearance": {"strength": 0.3}, "detect": {"foliage": 0.8}})',
    )
    parser.add_argument(
        "--triangulate",
        action="store_true",
        help="also triangulate each slice's map with kapture-localization + COLMAP (SLICE/map_colmap)",
    )


def run(args):
    main(args.preset, args.seed, args.out, args.triangulate, config=args.config)
