"""Build a kapture SfM map with kapture-localization's real mapping pipeline (COLMAP).

``kapture_pipeline_mapping.py`` computes image pairs (global features or a pairs file),
matches, COLMAP geometric verification and ``point_triangulator`` from known poses. We then read
the COLMAP model with pycolmap and write a self-contained kapture map: the input's sensors and
poses, its keypoints/descriptors, and ``reconstruction/points3d.txt`` + ``observations.txt``.
The COLMAP workspace is kept in ``OUT/colmap`` so that queries can later be registered
against the same model; ``OUT/colmap/point3d_ids.txt`` maps kapture point rows to COLMAP ids.

May import: io_utils, kapture_io.
"""

import argparse
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import kapture
import numpy as np

from .io_utils import InputError, atomic_dir, run_tool, script_path
from .kapture_io import feature_type, read_structure, write_kapture

logger = logging.getLogger(__name__)


@dataclass
class MappingConfig:
    topk: int = 5  # retrieval pairs per image, as in kapture-localization's tutorial
    triangulator_config: int = 0  # kapture_pipeline_mapping.py --config


def _features_dir(mapping, given, kind):
    if given:
        return Path(given)
    folder = Path(mapping) / "reconstruction" / kind
    types = sorted(p for p in folder.glob("*") if p.is_dir()) if folder.is_dir() else []
    if len(types) != 1:
        raise InputError(folder, f"expected exactly one {kind} type here, found {len(types)}: pass it explicitly")
    return types[0]


def main(
    mapping,
    out,
    keypoints=None,
    descriptors=None,
    global_features=None,
    pairs=None,
    conf: Optional[MappingConfig] = None,
):
    """Triangulate ``mapping`` (a kapture with poses) into a kapture map at ``out``."""
    import pycolmap

    conf = conf or MappingConfig()
    mapping = Path(mapping)
    base = read_structure(mapping)
    kpt_dir = _features_dir(mapping, keypoints, "keypoints")
    desc_dir = _features_dir(mapping, descriptors, "descriptors")
    if not global_features and not pairs:
        raise InputError(mapping, "need --global-features or --pairs to choose image pairs")
    with atomic_dir(out) as tmp:
        colmap = tmp / "colmap"
        colmap.mkdir()
        cmd = [
            sys.executable,
            script_path("kapture_pipeline_mapping.py"),
            "-v",
            "info",
            "-i",
            mapping.absolute(),
            "-kpt",
            kpt_dir.absolute(),
            "-desc",
            desc_dir.absolute(),
            "-matches",
            colmap / "matches",
            "-matches-gv",
            colmap / "matches_gv",
            "--colmap-map",
            colmap,
            "--topk",
            conf.topk,
            "--config",
            conf.triangulator_config,
            "--auto-python-binary",
            "--remove-intermediate",
        ]
        cmd += (
            ["-gfeat", Path(global_features).absolute()]
            if global_features
            else ["--pairsfile-path", Path(pairs).absolute()]
        )
        run_tool(cmd, tmp / "mapping.log")

        rec = pycolmap.Reconstruction(str(colmap / "reconstruction"))
        if rec.num_points3D() == 0:
            raise RuntimeError(f"COLMAP triangulated no point; see {Path(out) / 'mapping.log'}")
        ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
        xyzrgb = np.array([np.r_[rec.points3D[i].xyz, rec.points3D[i].color] for i in ids], dtype=np.float64)
        kp_type = feature_type(kpt_dir)
        observations = kapture.Observations()
        for row, pid in enumerate(ids):
            for el in rec.points3D[pid].track.elements:
                # COLMAP's point2D index is the row in the image's kapture keypoint file:
                # kapture exports every keypoint, in file order, to the COLMAP database.
                observations.add(row, kp_type, rec.images[el.image_id].name, int(el.point2D_idx))
        image_names = [name for _, _, name in kapture.flatten(base.records_camera)]
        write_kapture(tmp, base, image_names, kpt_dir, desc_dir, kapture.Points3d(xyzrgb), observations)
        np.savetxt(colmap / "point3d_ids.txt", ids, fmt="%d")
    n_obs = sum(len(el) for types in observations.values() for el in types.values())
    print(f"{out}: kapture map with {len(ids)} points, {n_obs} observations")
    return Path(out)


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--mapping", required=True, help="kapture with mapping images, poses (and features)")
    parser.add_argument("--out", required=True, help="output kapture map folder")
    parser.add_argument("--keypoints", help="keypoints folder (holding keypoints.txt); default: the kapture's own")
    parser.add_argument(
        "--descriptors", help="descriptors folder (holding descriptors.txt); default: the kapture's own"
    )
    parser.add_argument("--global-features", help="global features folder, for retrieval pairs")
    parser.add_argument("--pairs", help="image pairs file (kapture pairsfile), instead of global features")
    parser.add_argument("--topk", type=int, default=MappingConfig.topk)


def run(args):
    main(
        args.mapping,
        args.out,
        args.keypoints,
        args.descriptors,
        args.global_features,
        args.pairs,
        MappingConfig(topk=args.topk),
    )
