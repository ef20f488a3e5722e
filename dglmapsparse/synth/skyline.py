"""Far structure behind the street's own buildings (``WorldConfig.skyline_density``, version 4):
taller buildings 40-80 m back, seen above the near roofs through the top of the image, and the
test of whether a near building hides a far point from a camera.

Why it is physical: a far building's corners and rooflines against the sky are coarse-scale
features that a detector finds at every distance, and a camera driving along the street keeps
them in view over a stretch as long as their distance, so they hold the map's longest tracks.
Seen from far, they fix a camera's orientation well and its position poorly, so a pose from them
alone is coarse where a pose from the near facades is precise.

May import: synth.presets.
"""

import numpy as np

from .presets import WorldConfig

# a point is seen along the street as far as 0.64 of its distance to either side (half the
# horizontal field of view of 640 px at f = 500 px is 32.6°); the far rows are built that much
# past the street's ends, so that the end frames see as much skyline as the middle ones
ALONG = 0.7


def skyline_points(conf: WorldConfig, lo, hi, rng):
    """(n, 3) points on the faces of far buildings on both sides of the street, ``skyline_density``
    a metre of street on each side, uniform in setback and height."""
    reach = ALONG * conf.skyline_setback[1]
    x_lo, x_hi = lo - reach, hi + reach
    rows = []
    for side in (1.0, -1.0):
        n = rng.poisson(conf.skyline_density * (x_hi - x_lo))
        x = rng.uniform(x_lo, x_hi, n)
        rows.append(np.c_[x, side * rng.uniform(*conf.skyline_setback, n), rng.uniform(*conf.skyline_height, n)])
    return np.concatenate(rows)


def hidden_by_buildings(buildings, centre, xyz):
    """(n,) bool: the ray from ``centre`` to each point of ``xyz`` passes through the facade of one
    of ``buildings`` ((B, 4): x from, x to, the facade's y, its height), below its roof."""
    if not len(xyz) or not len(buildings):
        return np.zeros(len(xyz), bool)
    d = xyz - centre
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (buildings[None, :, 2] - centre[1]) / d[:, 1:2]  # (n, B): where the ray meets each facade's plane
    x = centre[0] + t * d[:, :1]
    z = centre[2] + t * d[:, 2:3]
    hit = (t > 0) & (t < 1) & (x >= buildings[None, :, 0]) & (x < buildings[None, :, 1]) & (z < buildings[None, :, 3])
    return hit.any(axis=1)


def detection_range(conf: WorldConfig):
    """How far a camera looks for points: the far rows' farthest corner where there are any."""
    if conf.skyline_density <= 0:
        return conf.max_range
    return max(conf.max_range, float(np.hypot(conf.skyline_setback[1] * (1 + ALONG), conf.skyline_height[1])))
