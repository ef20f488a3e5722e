"""Global descriptors of the synthetic images (the place's stable appearance, the season's, the
street's repeated style, noise) written as kapture global features, and pose-based image pairs
(``Retrieval.pairs = "poses"``).

May import: synth.presets, synth.street.
"""

from pathlib import Path

import numpy as np

from .presets import CAR, FACADE, FOLIAGE, GLOBAL_TYPE, GROUND, POLE, WorldConfig
from .street import _unit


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
