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

The parts: ``presets`` (every parameter, the presets), ``street`` (the world and what a camera
sees of it), ``retrieval`` (global descriptors, pose-based pairs), ``slices`` (one slice as
kapture); here, ``main`` (every slice of a preset, and world.json) and the command line. Every
name is importable from ``dglmapsparse.synth``.

May import: io_utils, triangulate; within synth: presets, street, retrieval, slices.
"""

import argparse
import json
import logging
from dataclasses import asdict
from pathlib import Path

from ..io_utils import InputError, atomic_dir, to_json
from .presets import (
    CAR,
    CLASSES,
    DIM,
    FACADE,
    FOLIAGE,
    GLOBAL_TYPE,
    GROUND,
    POLE,
    PRESETS,
    WORLD_VERSION,
    Appearance,
    Preset,
    Retrieval,
    Season,
    Weather,
    WorldConfig,
    check,
    session_starts,
    world_config,
)
from .retrieval import global_descriptors
from .slices import generate_slice
from .street import (
    World,
    base_descriptors,
    detect,
    distractor_descriptors,
    foliage_textures,
    image_weather,
    make_world,
    observed_descriptors,
    session_cameras,
    weather_change,
)

__all__ = [
    "CAR", "CLASSES", "DIM", "FACADE", "FOLIAGE", "GLOBAL_TYPE", "GROUND", "POLE", "PRESETS", "WORLD_VERSION",
    "Appearance", "Preset", "Retrieval", "Season", "Weather", "WorldConfig", "check", "session_starts", "world_config",
    "global_descriptors", "generate_slice", "World", "base_descriptors", "detect", "distractor_descriptors",
    "foliage_textures", "make_world",
    "observed_descriptors", "session_cameras", "weather_change", "image_weather", "check_same_world", "main",
    "add_arguments", "run",
]  # fmt: skip

logger = logging.getLogger(__name__)


def check_same_world(world_dir, preset, seed, config=None, overrides=None):
    """Stop when an existing world folder was generated with another version, seed or config
    than the one asked for: a rerun must not silently reuse a different world."""
    info_file = Path(world_dir) / "world.json"
    info = json.loads(info_file.read_text())
    asked = dict(
        version=WORLD_VERSION, preset=preset, seed=seed, config=asdict(world_config(preset, overrides, config))
    )
    asked = json.loads(json.dumps(asked))  # as world.json holds it: tuples become lists
    if isinstance(info.get("config"), dict):  # a knob added since draws nothing at its default: as if given
        info["config"] = _with_defaults(info["config"], json.loads(json.dumps(asdict(WorldConfig()))))
    differ = [k for k in asked if asked[k] != info.get(k)]
    if differ:
        raise InputError(
            info_file, f"this world differs from the one asked for ({', '.join(differ)}): use another --out"
        )


def _with_defaults(stored, default):
    """``stored`` with every key it lacks (at any depth) taken from ``default``."""
    out = dict(stored)
    for key, value in default.items():
        if key not in out:
            out[key] = value
        elif isinstance(value, dict) and isinstance(out[key], dict) and key != "seasons":
            out[key] = _with_defaults(out[key], value)
    return out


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
                from .. import triangulate as tri

                tri.main(slice_dir / "map", slice_dir / "map_colmap", pairs=slice_dir / "pairs_map.txt")
            logger.info("slice %d: %s", k, summary[f"slice{k}"])
        seasons = tuple(conf.map_seasons) + tuple(conf.query_seasons)
        sessions = [dict(season=name, start=start.isoformat(), map=k < len(conf.map_seasons))
                    for k, (name, start) in enumerate(zip(seasons, session_starts(conf)))]  # fmt: skip
        info = dict(version=WORLD_VERSION, preset=preset, seed=seed, config=asdict(conf), sessions=sessions,
                    slices=summary)  # fmt: skip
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
    parser.add_argument(
        "--seed", type=int, default=0, help="world seed: same seed, same world (byte-identical with the same BLAS"
        " kernels and threads; otherwise the pairs file's scores differ in their last digits, not its pairs)"
    )  # fmt: skip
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
