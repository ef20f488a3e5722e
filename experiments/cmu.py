"""Extended CMU Seasons slices, as the user downloads and extracts them, into the study's slices.

    run_experiment.sh slice4 [slice3 slice6 ...] [--data data/cmu] [--quick]
    python experiments/cmu.py synthetic --out DATA [--slice slice4] [--preset tiny]

Expected under ``data/cmu/`` (docs/cmu.md), per slice::

    sliceN/mapping/   kapture (kapture_import_Extended_CMU_Seasons.py from the release, or
                      kapture_download_dataset.py: Extended-CMU-Seasons_sliceN_mapping)
    sliceN/query/     kapture (Extended-CMU-Seasons_sliceN_query), with ground-truth poses
                      in sensors/trajectories.txt
    each holding reconstruction/keypoints/<LF>/, reconstruction/descriptors/<LF>/ (local features,
    e.g. naver/r2d2's extract_kapture.py: LF = r2d2_WASF_N8_big) and
    reconstruction/global_features/<GF>/ (e.g. AP-GeM-LM18), for every image.

Per slice: the images of both kaptures are grouped into sessions by capture date (UTC day of the
µs timestamp, chronological); sessions 0–5 are the map and 6–11 the queries (the paper's split).
The map sessions' images are triangulated with kapture-localization + COLMAP (``triangulate``,
retrieval pairs from GF); each query image is paired with its GF top-5 map images. The result is
``OUT/world/sliceN/{map,query,pairs_query_map.txt,sessions.json}``, the layout the synthetic
benchmark writes, so the study runs on it unchanged: camera c0 trains, camera 1 of slice 3
validates, camera 1 of the other slices is tested.

``synthetic`` writes a synthetic slice as the dataset's release (text files: intrinsics.txt with
distorted OPENCV cameras, the database list with poses, the test-image list, camera-poses/ for
half of the queries; CMU image names, dated sessions) and imports it with kapture's
``kapture_import_Extended_CMU_Seasons.py``, then adds features as a user's extractors write
them, so the real-data path runs end to end, from what the importer writes, without the images.

May import: dglmapsparse.
"""

import argparse
import datetime
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import kapture
import kapture.io.csv as kcsv
import numpy as np
from kapture.io.features import get_features_fullpath

from dglmapsparse import pairs, synth, triangulate
from dglmapsparse.io_utils import InputError, atomic_dir, run_tool, script_path
from dglmapsparse.kapture_io import FEATURE_KINDS, read_kapture, read_structure, write_image_subset

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "cmu"


@dataclass
class CMUConfig:
    local_features: str = "r2d2_WASF_N8_big"  # r2d2's extract_kapture.py names them after the model file
    global_features: str = "AP-GeM-LM18"
    map_sessions: int = 6  # the paper: sessions 0-5 build the map, 6-11 are queries
    cameras: tuple = ("c0", "c1")  # train, held out (kapture's CMU importer keeps the dataset's ids)
    validation_slice: str = "slice3"
    topk: int = 5  # retrieval pairs per image, mapping and queries


HOW_TO = """How to get there (docs/cmu.md):
  from the dataset's release (intrinsics.txt, {s}/ground-truth-database-images-{s}.txt,
  {s}/test-images-{s}.txt, {s}/camera-poses/), with kapture's importer:
    kapture_import_Extended_CMU_Seasons.py -i Extended-CMU-Seasons -o {data} --slice-range {n}
  or kapture's dataset index:
    kapture_download_dataset.py update
    kapture_download_dataset.py install Extended-CMU-Seasons_{s}_mapping Extended-CMU-Seasons_{s}_query
    then move or symlink the two kaptures it unpacks to {data}/{s}/mapping and {data}/{s}/query
  query/sensors/trajectories.txt must hold the query images' ground-truth poses (where the release has them)
  local features in each kapture, e.g. naver/r2d2:
    python extract_kapture.py --model models/r2d2_WASF_N8_big.pt --kapture-root {data}/{s}/mapping
    (and --kapture-root {data}/{s}/query) -> reconstruction/{{keypoints,descriptors}}/r2d2_WASF_N8_big/
  global features in each kapture: reconstruction/global_features/{gf}/ (e.g. naver/deep-image-retrieval's
    AP-GeM-LM18, or any kapture global features)
  features under other names: --local-features NAME --global-features NAME"""


def problems(data, name, conf):
    """What is missing for one slice, one line each (empty when the slice is ready)."""
    root = Path(data) / name
    if not root.is_dir():
        return [f"{root}: no such folder"]
    out = []
    for part in ("mapping", "query"):
        k = root / part
        if not (k / "sensors" / "sensors.txt").is_file():
            out.append(f"{k}: not a kapture (no sensors/sensors.txt)")
            continue
        for f in ("records_camera.txt", "trajectories.txt"):
            if not (k / "sensors" / f).is_file():
                out.append(f"{k / 'sensors' / f}: missing" + (" (ground-truth poses)" if "traj" in f else ""))
        for kind, ftype, conf_file in (
            ("keypoints", conf.local_features, "keypoints.txt"),
            ("descriptors", conf.local_features, "descriptors.txt"),
            ("global_features", conf.global_features, "global_features.txt"),
        ):
            folder = k / "reconstruction" / kind / ftype
            if not (folder / conf_file).is_file():
                out.append(f"{folder}: missing ({kind} of type {ftype})")
    return out


def check(data, slices, conf):
    """Raise before any work when a slice is not ready, listing everything missing and how to fix it."""
    missing = {name: problems(data, name, conf) for name in slices}
    bad = {n: p for n, p in missing.items() if p}
    if bad:
        lines = [f"the Extended CMU Seasons data is not ready under {data}:"]
        for name, p in bad.items():
            lines += [f"  {x}" for x in p]
        name = next(iter(bad))
        lines.append(HOW_TO.format(s=name, n=name.removeprefix("slice"), data=data, gf=conf.global_features))
        raise InputError(data, "\n".join(lines))


def session_of(timestamps_us):
    """Session index of each µs timestamp: its UTC capture day, numbered in chronological order."""
    days = np.asarray(timestamps_us, dtype=np.int64) // (86_400 * 10**6)
    unique, index = np.unique(days, return_inverse=True)
    return index, [datetime.datetime.utcfromtimestamp(int(d) * 86_400).date().isoformat() for d in unique]


def split_sessions(data, name, conf):
    """(map image names, query image names, sessions.json content) of one slice."""
    names, stamps = [], []
    for part in ("mapping", "query"):
        kd = read_structure(Path(data) / name / part)
        for ts, sid, image in kapture.flatten(kd.records_camera):
            if kd.trajectories is not None and (ts, sid) in kd.trajectories:
                names.append(image)
                stamps.append(ts)
    session, days = session_of(stamps)
    if len(days) <= conf.map_sessions:
        need = f"more than {conf.map_sessions} (map sessions 0-{conf.map_sessions - 1}, then queries)"
        raise InputError(Path(data) / name, f"{len(days)} capture days with poses; the split needs {need}")
    is_map = session < conf.map_sessions
    doc = dict(rule="UTC capture day, chronological", map_sessions=conf.map_sessions,
               sessions=[dict(index=i, day=d, role="map" if i < conf.map_sessions else "query",
                              images=int((session == i).sum())) for i, d in enumerate(days)])  # fmt: skip
    return [n for n, m in zip(names, is_map) if m], [n for n, m in zip(names, is_map) if not m], doc


def prepare_slice(data, name, out_slice, conf, stage, timings):
    """``out_slice``/{mapping_input, query, map, pairs_query_map.txt, sessions.json}: each reused when there."""
    out_slice = Path(out_slice)
    sources = [Path(data) / name / "mapping", Path(data) / name / "query"]
    if not (out_slice / "sessions.json").is_file():
        map_images, query_images, doc = split_sessions(data, name, conf)
        for sub, images in (("mapping_input", map_images), ("query", query_images)):
            with atomic_dir(out_slice / sub) as tmp:
                write_image_subset(tmp, sources, images, link=True)
        (out_slice / "sessions.json").write_text(json.dumps(doc, indent=1) + "\n")
    lf = out_slice / "mapping_input" / "reconstruction"
    stage(
        f"triangulate {name} (kapture-localization + COLMAP)",
        out_slice / "map",
        lambda: triangulate.main(
            out_slice / "mapping_input", out_slice / "map",
            keypoints=lf / "keypoints" / conf.local_features, descriptors=lf / "descriptors" / conf.local_features,
            global_features=lf / "global_features" / conf.global_features,
            conf=triangulate.MappingConfig(topk=conf.topk),
        ),  # fmt: skip
        timings,
    )
    gf = "reconstruction/global_features/" + conf.global_features
    stage(
        f"pairs {name} (query -> map, global features top {conf.topk})",
        out_slice / "pairs_query_map.txt",
        lambda: pairs.write_table(
            out_slice / "pairs_query_map.txt",
            pairs.retrieve(out_slice / "query", out_slice / "mapping_input", conf.topk,
                           out_slice / "query" / gf, out_slice / "mapping_input" / gf),
        ),  # fmt: skip
        timings,
    )
    return out_slice


# ---------------------------------------------------------------------------------------------
# a synthetic slice as the dataset's release, imported by kapture's importer

# The release's camera model with a barrel distortion (OpenCV's k1 k2 p1 p2), made up but of the
# kind the dataset's intrinsics.txt gives, so that every stage has to honour the distortion.
DISTORTION = (-0.12, 0.03, 2e-4, -1e-4)


def _distorted(keypoints, pinhole, opencv):
    """Keypoints of an undistorted pinhole image as the distorted camera sees them (pycolmap)."""
    xy = opencv.img_from_cam(pinhole.cam_from_img(keypoints[:, :2].astype(np.float64)))
    return np.c_[xy, keypoints[:, 2:]].astype(keypoints.dtype)


def write_release(root, name, frames, sensors, posed_share=0.5, seed=0):
    """``root``/intrinsics.txt and ``root``/<name>/{ground-truth-database-images-<name>.txt,
    test-images-<name>.txt, camera-poses/<name>_poses_session_NN.txt} in the release's text
    layout. ``frames``: (session, image name, pose) rows; session 0 is the database, the others
    the queries, of which a random ``posed_share`` (per session) get their pose published."""
    root = Path(root)
    lines = ["# Camera ID, Distortion model, image width, image height, fx, fy, cx, cy, k1, k2, p1, p2"]
    lines += [f"{cid} OPENCV " + " ".join(f"{v:.9g}" for v in params) for cid, params in sensors.items()]
    (root / name / "camera-poses").mkdir(parents=True)
    (root / "intrinsics.txt").write_text("\n".join(lines) + "\n")

    def line(image, pose):  # name qw qx qy qz cx cy cz: R world-to-camera, C the camera centre
        return image + " " + " ".join(f"{v:.9g}" for v in np.r_[pose.r_raw, pose.inverse().t_raw])

    rng = np.random.default_rng([seed, 7])
    database = [line(image, pose) for session, image, pose in frames if session == 0]
    (root / name / f"ground-truth-database-images-{name}.txt").write_text("\n".join(database) + "\n")
    queries = sorted({session for session, _, _ in frames} - {0})
    (root / name / f"test-images-{name}.txt").write_text(
        "\n".join(image for session, image, _ in frames if session != 0) + "\n"
    )
    for session in queries:
        rows = [(image, pose) for s, image, pose in frames if s == session]
        posed = rng.random(len(rows)) < posed_share
        text = "\n".join(line(image, pose) for (image, pose), p in zip(rows, posed) if p) + "\n"
        (root / name / "camera-poses" / f"{name}_poses_session_{session:02d}.txt").write_text(text)


def add_features(kapture_root, features, conf):
    """Features beside an imported kapture, as a user's extractors write them (r2d2's
    extract_kapture.py, a global-feature extractor): each type's config file and one file per
    image, with kapture's writers. ``features(image name)``: {kind: array}."""
    from kapture.io.csv import get_feature_csv_fullpath
    from kapture.io.features import (
        image_descriptors_to_file,
        image_global_features_to_file,
        image_keypoints_to_file,
    )

    kd = kcsv.kapture_from_dir(str(kapture_root))
    names = sorted(n for _, _, n in kapture.flatten(kd.records_camera))
    dims = {attr: array.shape[-1] for attr, array in features(names[0]).items()}
    lf, gf = conf.local_features, conf.global_features
    configs = {
        kapture.Keypoints: (lf, kapture.Keypoints("r2d2", np.float32, dims["keypoints"], names),
                            image_keypoints_to_file, kcsv.keypoints_to_file),
        kapture.Descriptors: (lf, kapture.Descriptors("r2d2", np.float32, dims["descriptors"], lf, "L2", names),
                              image_descriptors_to_file, kcsv.descriptors_to_file),
        kapture.GlobalFeatures: (gf, kapture.GlobalFeatures("AP-GeM", np.float32, dims["global_features"], "L2",
                                                            names), image_global_features_to_file,
                                 kcsv.global_features_to_file),
    }  # fmt: skip
    for image in names:
        feats = features(image)
        for kind, (ftype, _, write_image, _) in configs.items():
            dst = Path(get_features_fullpath(kind, ftype, str(kapture_root), image))
            dst.parent.mkdir(parents=True, exist_ok=True)
            write_image(str(dst), feats[FEATURE_KINDS[kind]].astype(np.float32))
    for kind, (ftype, config, _, write_config) in configs.items():
        write_config(get_feature_csv_fullpath(kind, ftype, str(kapture_root)), config)


def _read_features(root, kd, image):
    """{kind: array} of one image of a synthetic kapture, with kapture's readers."""
    from kapture.io.features import (
        image_descriptors_from_file,
        image_global_features_from_file,
        image_keypoints_from_file,
    )

    read = {kapture.Keypoints: image_keypoints_from_file, kapture.Descriptors: image_descriptors_from_file,
            kapture.GlobalFeatures: image_global_features_from_file}  # fmt: skip
    out = {}
    for kind, attr in FEATURE_KINDS.items():
        ftype, config = next(iter(getattr(kd, attr).items()))
        path = get_features_fullpath(kind, ftype, str(root), image)
        out[attr] = read[kind](path, config.dtype, config.dsize)
    return out


def synthetic(out, name="slice4", preset="tiny", seed=0, conf=None):
    """One synthetic slice as a user gets it: written as the Extended CMU Seasons release
    (``out/<name>/release/``: intrinsics.txt with an OPENCV camera, the database list with its
    poses, the query list, camera-poses/ for half of the queries; image names
    ``img_<frame>_<camera>_<µs>us.jpg``, each session on its synthetic date), imported
    by kapture's ``kapture_import_Extended_CMU_Seasons.py`` into ``out/<name>/{mapping,query}``,
    then given its features under the configured type names (keypoints distorted by the lens)."""
    import pycolmap

    conf = conf or CMUConfig()
    out = Path(out)
    number = int(name.removeprefix("slice"))
    cams = dict(cam0=conf.cameras[0], cam1=conf.cameras[1])
    with atomic_dir(out / name) as tmp:
        synth.main(preset, seed, tmp / "_synth")
        src = tmp / "_synth" / "slice0"
        frames, sources, sensors, lenses = [], {}, {}, {}
        for root in (src / "map", src / "query"):
            kd = read_kapture(root, skip=(kapture.Observations, kapture.Matches, kapture.Points3d))
            for sid, sensor in kd.sensors.items():
                w, h, fx, fy, cx, cy = sensor.camera_params
                sensors[cams[sid]] = [int(w), int(h), fx, fy, cx, cy, *DISTORTION]
                lenses[sid] = (pycolmap.Camera(model="PINHOLE", width=int(w), height=int(h), params=[fx, fy, cx, cy]),
                               pycolmap.Camera(model="OPENCV", width=int(w), height=int(h),
                                               params=sensors[cams[sid]][2:]))  # fmt: skip
            for ts, sid, image in kapture.flatten(kd.records_camera):
                # session_SS/camC/FFFFFF.png, dated in its season (µs since 1970, as CMU's names are)
                session, frame = int(image.split("/")[0].removeprefix("session_")), int(Path(image).stem)
                new = f"img_{frame:05d}_{cams[sid]}_{int(ts)}us.jpg"
                frames.append((session, new, kd.trajectories[ts, sid]))
                sources[new] = (root, kd, image, sid)

        def features(new):  # as an extractor would find them on the distorted image
            root, kd, image, sid = sources[new]
            feats = _read_features(root, kd, image)
            feats["keypoints"] = _distorted(feats["keypoints"], *lenses[sid])
            return feats

        write_release(tmp / "release", name, frames, sensors, seed=seed)
        importer = script_path("kapture_import_Extended_CMU_Seasons.py")
        run_tool([sys.executable, importer, "-v", "info", "-i", tmp / "release", "-o", tmp / "imported",
                  "--slice-range", number], tmp / "import.log")  # fmt: skip
        for part in ("mapping", "query"):
            (tmp / "imported" / name / part).rename(tmp / part)
            add_features(tmp / part, features, conf)
            (tmp / part / "sensors" / "records_data").mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp / "imported")
        shutil.rmtree(tmp / "_synth")
    print(f"{out / name}: a synthetic slice ({preset}, seed {seed}) from the Extended CMU Seasons release layout")
    return out / name


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("synthetic", help="write a synthetic slice in the Extended CMU Seasons layout")
    p.add_argument("--out", type=Path, default=DATA)
    p.add_argument("--slice", default="slice4")
    p.add_argument("--preset", default="tiny", choices=sorted(synth.PRESETS))
    p.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    try:
        synthetic(args.out, args.slice, args.preset, args.seed)
    except InputError as e:
        sys.exit(f"cmu: error: {e}")
