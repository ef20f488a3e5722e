"""The street itself and what a camera sees of it: the world's points (facades, poles, tree crowns
and trunks, parked cars, ground) with their lifetimes, base descriptors and saliency, the
sessions' camera paths, detection with occlusion by crowns, and per-observation descriptors
(foliage's seasonal textures); and the query side's knobs of issue 36: each query session's
weather (descriptor change, repeatability, saliency), view-dependent descriptors, repeated
facade motifs and far structure (all neutral by default: they draw nothing then).

May import: synth.presets, synth.skyline.
"""

import functools
from dataclasses import dataclass, replace
from typing import Optional, Tuple

import numpy as np

from .presets import CAR, CLASSES, DIM, FACADE, FOLIAGE, GROUND, POLE, Appearance, WorldConfig
from .skyline import detection_range, hidden_by_buildings, skyline_points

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
    # (N, n query sessions) the saliency in each query session (Weather.saliency_change), None: saliency
    query_saliency: Optional[np.ndarray] = None
    # (N, 4) rows of view_table() that turn each point's descriptor with the viewing direction (view_change)
    view_words: Optional[np.ndarray] = None
    motif: Optional[np.ndarray] = None  # (N,) motif point of each repeated facade point, -1: none (facade_repeat)
    far: Optional[np.ndarray] = None  # (N,) bool: a point of the far rows (skyline_density), None: none
    buildings: Optional[np.ndarray] = None  # (B, 4) the near facades: x from, x to, y, height (skyline_density)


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
    crowns, buildings = [], []
    # the street goes on past the slice's ends (street_margin), where the cameras stop
    lo, hi = -conf.street_margin, conf.street_length + conf.street_margin
    for side in (1.0, -1.0):
        # facades: buildings side by side, each at its own setback
        x0 = lo
        while x0 < hi:
            w = rng.uniform(*conf.building_width)
            h = rng.uniform(*conf.building_height)
            y = side * rng.uniform(*conf.facade_setback)
            n = rng.poisson(conf.facade_density * w * h)
            xs = rng.uniform(x0, min(x0 + w, hi), n)
            parts.append((np.c_[xs, np.full(n, y), rng.uniform(0, h, n)], FACADE, None, -1))
            buildings.append((x0, min(x0 + w, hi), y, h))
            x0 += w
        for x in lo + _along(rng, hi - lo, conf.pole_spacing):
            n = rng.poisson(conf.pole_density * conf.pole_height)
            p = np.c_[np.full(n, x), np.full(n, side * conf.pole_offset), rng.uniform(0, conf.pole_height, n)]
            parts.append((p + rng.normal(0, 0.05, p.shape) * [1, 1, 0], POLE, None, -1))
        for x in lo + _along(rng, hi - lo, conf.tree_spacing):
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
        for x in lo + _along(rng, hi - lo, conf.parking_spacing):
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
    n = rng.poisson(conf.ground_density * (hi - lo) * 2 * conf.ground_halfwidth)
    g = np.c_[
        rng.uniform(lo, hi, n),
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
    saliency, query_saliency = _saliency(cls, conf.saliency, rng), None
    mix = conf.weather.saliency_change
    if mix > 0:  # drawn after everything else, so that a world without it is as before
        redrawn = np.stack([_saliency(cls, conf.saliency, rng) for _ in conf.query_seasons], axis=1)
        query_saliency = (1 - mix) * saliency[:, None] + mix * redrawn
    view_words = rng.integers(0, N_VIEW_WORDS, (len(xyz), 4)) if conf.view_change > 0 else None
    motif = motif_points(xyz, cls, conf, rng) if conf.facade_repeat > 0 else None
    if motif is not None:
        base = repeated_facades(base, motif, conf, rng)
    if conf.saliency_patch > 0 and conf.saliency_patch_share > 0:  # the last draw, as above
        field_ = smooth_field(xyz, conf.saliency_patch, rng)
        saliency = patched_saliency(saliency, cls, field_, conf)
        if query_saliency is not None:
            query_saliency = (1 - mix) * saliency[:, None] + mix * redrawn
    crowns = np.array(crowns).reshape(-1, 4)
    world = World(xyz, cls, alive, base, crowns, own_crown, seasons, saliency, query_saliency, view_words, motif)
    if conf.skyline_density > 0:  # drawn after everything else, so that a world without it is as before
        world = with_skyline(world, skyline_points(conf, lo, hi, rng), np.array(buildings), conf, rng)
    return world


def with_skyline(world, far_xyz, buildings, conf: WorldConfig, rng):
    """The world with the far rows' points appended: facades of every session, with no motif."""
    n, cls, old = len(far_xyz), np.full(len(far_xyz), FACADE), len(world.xyz)
    grow = dict(xyz=np.r_[world.xyz, far_xyz], cls=np.r_[world.cls, cls], own_crown=np.r_[world.own_crown, [-1] * n])
    grow.update(alive=np.r_[world.alive, np.ones((n, world.alive.shape[1]), bool)], buildings=buildings.reshape(-1, 4))
    grow.update(base=np.r_[world.base, base_descriptors(cls, conf.appearance, rng)], far=np.arange(old + n) >= old)
    grow["saliency"] = np.r_[world.saliency, _saliency(cls, conf.saliency, rng)]
    if world.query_saliency is not None:
        redrawn = np.stack([_saliency(cls, conf.saliency, rng) for _ in conf.query_seasons], axis=1)
        mix = conf.weather.saliency_change
        grow["query_saliency"] = np.r_[world.query_saliency, (1 - mix) * grow["saliency"][old:, None] + mix * redrawn]
    if world.view_words is not None:
        grow["view_words"] = np.r_[world.view_words, rng.integers(0, N_VIEW_WORDS, (n, 4))]
    if world.motif is not None:
        grow["motif"] = np.r_[world.motif, np.full(n, -1)]
    return replace(world, **grow)


REPEAT_CELL = 0.3  # m: facade points this close to the same place of their period share a motif point


def motif_points(xyz, cls, conf: WorldConfig, rng):
    """(N,) motif point of each facade point that repeats (-1: none, and every other class): the
    facade's side, its height and its place within the period, each to REPEAT_CELL, so that the
    copies lie facade_period apart along the street."""
    facade = np.flatnonzero(cls == FACADE)
    joins = facade[rng.random(len(facade)) < conf.facade_repeat]
    slots = int(np.ceil(conf.facade_period / REPEAT_CELL))
    u = np.minimum((np.mod(xyz[joins, 0], conf.facade_period) / REPEAT_CELL).astype(np.int64), slots - 1)
    key = ((xyz[joins, 1] > 0) * 1000 + (xyz[joins, 2] / REPEAT_CELL).astype(np.int64)) * slots + u
    motif = np.full(len(xyz), -1)
    motif[joins] = np.unique(key, return_inverse=True)[1]
    return motif


def repeated_facades(base, motif, conf: WorldConfig, rng):
    """Base descriptors where every copy of a motif point is its motif's descriptor plus a small
    own part (``repeat_spread``): windows that look alike along the facade."""
    copies = np.flatnonzero(motif >= 0)
    shared = base_descriptors(np.full(motif.max() + 1, FACADE), conf.appearance, rng)
    own = _unit(rng.normal(size=(len(copies), DIM)))
    base = base.copy()
    base[copies] = _unit(shared[motif[copies]] + conf.repeat_spread * own)
    return base


def smooth_field(xyz, length, rng, features=256, chunk=65536):
    """(N,) a zero-mean, unit-variance Gaussian field at the points, with a squared-exponential
    correlation of length ``length`` m (random Fourier features: cov = exp(-d^2 / (2 length^2)))."""
    omega = rng.normal(0.0, 1.0 / length, (3, features))
    phase = rng.uniform(0.0, 2 * np.pi, features)
    out = np.empty(len(xyz))
    for lo in range(0, len(xyz), chunk):  # chunks keep the (points x features) product small
        out[lo : lo + chunk] = np.cos(xyz[lo : lo + chunk] @ omega + phase).sum(axis=1)
    return out * np.sqrt(2.0 / features)


def patched_saliency(saliency, cls, field_, conf: WorldConfig):
    """Each point's saliency with ``saliency_patch_share`` of its Gaussian copula taken from the
    field: its class's Beta is kept, neighbours become alike."""
    from scipy import special

    share = conf.saliency_patch_share
    out = saliency.copy()
    for c, name in enumerate(CLASSES):
        a, b = conf.saliency[name]
        pick = cls == c
        u = np.clip(special.betainc(a, b, saliency[pick] * a / (a + b)), 1e-12, 1 - 1e-12)
        z = np.sqrt(1 - share) * special.ndtri(u) + np.sqrt(share) * field_[pick]
        out[pick] = special.betaincinv(a, b, special.ndtr(z)) * (a + b) / a
    return out


def _saliency(cls, beta, rng):
    """A per-point repeatability, relative to its class's mean (1 = a typical point)."""
    saliency = np.empty(len(cls))
    for c, name in enumerate(CLASSES):
        a, b = beta[name]
        saliency[cls == c] = rng.beta(a, b, (cls == c).sum()) * (a + b) / a
    return saliency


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
            # rotation() turns side -1's camera backward for a positive yaw: ahead is side x yaw
            yaw = np.deg2rad(side * conf.camera_yaw_deg + rng.normal(0, conf.yaw_jitter_deg))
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
    idx = np.array(tree.query_ball_point(centre, detection_range(conf)), dtype=np.int64)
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
    k = session - len(conf.map_seasons)  # the query session's index in Weather's tuples (< 0: a map session)
    saliency = world.saliency[idx] if k < 0 or world.query_saliency is None else world.query_saliency[idx, k]
    if k >= 0 and conf.weather.repeatability:
        rate = rate * conf.weather.repeatability[k]
    p = np.minimum(1.0, rate * saliency)
    # Resolution: beyond resolution_depth a texture's detail shrinks below the detector's finest
    # scale, so fewer of its keypoints are found. The footprint of a frame grows with depth too,
    # so the two cancel and how often a point is observed no longer grows with its distance.
    p = p * np.minimum(1.0, conf.resolution_depth / np.maximum(rng_dist, 1e-6))
    p = np.where(cls == GROUND, p * season.ground * (rng_dist < conf.ground_range), p)
    if world.far is not None and world.far[idx].any():
        # the far rows' coarse corners: no resolution falloff, and hidden behind the near roofs
        far = np.flatnonzero(world.far[idx])
        rep = conf.weather.repeatability[k] if k >= 0 and conf.weather.repeatability else 1.0
        seen = ~hidden_by_buildings(world.buildings, centre, world.xyz[idx[far]])
        p[far] = np.minimum(1.0, conf.skyline_detect * rep * saliency[far]) * seen
    keep = rng.random(len(idx)) < p
    keep[keep] &= ~_occluded_by_crowns(world, centre, idx[keep], season.crown_opacity, rng)
    uv = uv[keep] + rng.normal(0, conf.pixel_noise, (keep.sum(), 2))
    return idx[keep], uv.astype(np.float32), rng_dist[keep]


N_VIEW_WORDS = 8192


@functools.lru_cache(maxsize=1)
def view_table():
    """Directions a descriptor turns in as the view changes: each point combines four of them, so
    that no two points turn alike (a table, not an (N, DIM) array per point); drawn on first use."""
    words = np.random.default_rng([DIM, N_VIEW_WORDS]).normal(size=(N_VIEW_WORDS, DIM)).astype(np.float32)
    return words / np.linalg.norm(words, axis=1, keepdims=True)


GOLDEN = (1 + 5**0.5) / 2  # the second turn's rate: incommensurate, so that no two directions look alike


def view_change(world, ids, centre, conf: WorldConfig):
    """(n, DIM): how the descriptors of points ``ids`` change seen from ``centre``: a smooth turn
    with the azimuth of the viewing ray, of norm about ``view_change``."""
    ray = centre[None, :2] - world.xyz[ids, :2]
    phi = (np.arctan2(ray[:, 1], ray[:, 0]) / np.deg2rad(conf.view_scale_deg))[:, None]
    w = view_table()[world.view_words[ids]]  # (n, 4, DIM)
    turn = (
        w[:, 0] * np.cos(phi) + w[:, 1] * np.sin(phi) + w[:, 2] * np.cos(GOLDEN * phi) + w[:, 3] * np.sin(GOLDEN * phi)
    )
    return (conf.view_change / np.sqrt(2)) * turn


def observed_descriptors(
    world, ids, session, textures, conf: WorldConfig, rng, weather=None, centre=None, image_weather=None
):
    """Per-observation descriptors: the point's own, its season's for foliage, turned by the
    viewing direction from ``centre`` (``view_change``), changed by the session's weather
    (``weather_change``, (N, DIM)) and this image's share of it (``image_weather``, (len(ids), DIM)),
    plus noise."""
    d = world.base[ids].copy()
    leaf = world.cls[ids] == FOLIAGE
    if leaf.any():
        row, by_texture = textures
        d[leaf] = by_texture[conf.seasons[world.seasons[session]].texture][row[ids[leaf]]]
    if world.view_words is not None and centre is not None:
        d = _unit(d + view_change(world, ids, centre, conf))
    if weather is not None or image_weather is not None:
        d = _unit(d + (0 if weather is None else weather[ids]) + (0 if image_weather is None else image_weather))
    return _with_noise(d, conf, rng)


def _with_noise(d, conf: WorldConfig, rng):
    """Unit descriptors ``d`` plus one observation's noise (``desc_noise``)."""
    return _unit(d + conf.desc_noise / np.sqrt(DIM) * rng.normal(size=d.shape))


def distractor_descriptors(n, conf: WorldConfig, rng, look=0.0):
    """(n, DIM) descriptors of keypoints that no map point explains. Version 3's are isotropic
    noise, far from every real descriptor, so they match nothing. A share ``look`` of them looks
    like real texture instead (a random class's words and own part, as ``base_descriptors`` draws
    them, plus observation noise): the snow, wet pavement and new clutter a winter query detects
    resemble what the map holds, so they can be a map keypoint's nearest neighbour."""
    out = _unit(rng.normal(size=(n, DIM)))
    if look > 0:
        real = np.flatnonzero(rng.random(n) < look)
        d = base_descriptors(rng.integers(0, len(CLASSES), len(real)), conf.appearance, rng)
        out[real] = _with_noise(d, conf, rng)
    return out


def weather_change(world, conf: WorldConfig, seed, session):
    """(N, DIM) float32: every point's descriptor change in this query session (``Weather``), the
    same for all its observations in the session; None for a map session or a calm one."""
    k = session - len(conf.map_seasons)
    if k < 0 or not conf.weather.change or conf.weather.change[k] == 0:
        return None
    if conf.weather.image_share == 1:
        return None
    ids = np.arange(len(world.cls))
    scale = _weather_scale(world, conf, seed, session, ids) * np.sqrt(1 - conf.weather.image_share)
    direction = np.random.default_rng([seed, 29, session]).standard_normal((len(world.cls), DIM), dtype=np.float32)
    return direction * (scale / np.sqrt(DIM)).astype(np.float32)[:, None]


def _weather_scale(world, conf: WorldConfig, seed, session, ids):
    """The norm of the points ``ids``' change in this query session: its class's, times the point's
    own log-normal factor (``point_spread``; E[factor²] = 1), drawn for every point of the world so
    that a point's factor does not depend on which ids are asked for."""
    k = session - len(conf.map_seasons)
    scale = conf.weather.change[k] * np.array([conf.weather.class_change[c] for c in CLASSES])[world.cls[ids]]
    if world.far is not None:  # the far rows' corners stand against a sky, which the weather changes most
        scale = np.where(world.far[ids], scale * conf.skyline_change, scale)
    sigma = conf.weather.point_spread
    if sigma > 0:
        scale = scale * np.exp(sigma * _point_draws(seed, session, len(world.cls))[ids] - sigma**2)
    return scale


@functools.lru_cache(maxsize=2)
def _point_draws(seed, session, n):
    """Every point's standard normal draw for ``point_spread`` in one session, drawn once: each
    query image of the session asks for its points' factors (image_weather)."""
    return np.random.default_rng([seed, 37, session]).standard_normal(n)


def image_weather(world, ids, conf: WorldConfig, seed, session, frame):
    """(len(ids), DIM) float32: this query image's own share of its session's weather
    (``Weather.image_share``), drawn anew per image; None where there is none."""
    k = session - len(conf.map_seasons)
    if k < 0 or not conf.weather.change or conf.weather.change[k] == 0 or conf.weather.image_share == 0:
        return None
    scale = _weather_scale(world, conf, seed, session, ids) * np.sqrt(conf.weather.image_share)
    direction = np.random.default_rng([seed, 31, session, frame]).standard_normal((len(ids), DIM), dtype=np.float32)
    return direction * (scale / np.sqrt(DIM)).astype(np.float32)[:, None]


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
