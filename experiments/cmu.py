"""Extended CMU Seasons slices, as the user downloads and extracts them, into the study's slices.

    run_experiment.sh slice4 [slice3 slice6 ...] [--data data/cmu] [--quick]
    python experiments/cmu.py synthetic --out DATA [--slice slice4] [--preset tiny]

Expected under ``data/cmu/`` (docs/cmu.md), per slice::

    sliceN/mapping/   kapture (kapture_download_dataset.py: Extended-CMU-Seasons_sliceN_mapping)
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

``synthetic`` writes a synthetic slice in exactly that layout (CMU image names, dated sessions,
c0/c1 cameras, the reference session in mapping/, the other eleven in query/), so the real-data
path runs end to end without the real images.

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
from dglmapsparse.io_utils import InputError, atomic_dir
from dglmapsparse.kapture_io import FEATURE_KINDS, feature_subset, read_kapture, read_structure, write_image_subset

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
  kapture_download_dataset.py update
  kapture_download_dataset.py install Extended-CMU-Seasons_{s}_mapping Extended-CMU-Seasons_{s}_query
  then move or symlink the two kaptures it unpacks (mapping/ and query/ of {s}) to {data}/{s}/mapping and
  {data}/{s}/query; query/sensors/trajectories.txt must hold the query sessions' ground-truth poses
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
        lines.append(HOW_TO.format(s=name, data=data, gf=conf.global_features))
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
# a synthetic slice in the CMU layout


def synthetic(out, name="slice4", preset="tiny", seed=0, conf=None):
    """Write one synthetic slice as ``out/<name>/{mapping,query}`` in the Extended CMU layout:
    image names ``img_<frame>_<camera>_<µs>us.jpg``, session k captured 30 k days after
    2010-09-01, cameras c0/c1, session 0 in mapping/ and the others in query/ (as CMU's
    reference traversal and its other conditions), features under the configured type names."""
    conf = conf or CMUConfig()
    out = Path(out)
    cams = dict(cam0=conf.cameras[0], cam1=conf.cameras[1])
    types = {kapture.Keypoints: conf.local_features, kapture.Descriptors: conf.local_features,
             kapture.GlobalFeatures: conf.global_features}  # fmt: skip
    start = datetime.datetime(2010, 9, 1, 15, tzinfo=datetime.timezone.utc)
    with atomic_dir(out / name) as tmp:
        synth.main(preset, seed, tmp / "_synth")
        src = tmp / "_synth" / "slice0"
        parts = {"mapping": [], "query": []}
        for root in (src / "map", src / "query"):
            kd = read_kapture(root, skip=(kapture.Observations, kapture.Matches, kapture.Points3d))
            for ts, sid, image in kapture.flatten(kd.records_camera):
                session, frame = divmod(int(ts), 1_000_000)
                us = int((start + datetime.timedelta(days=30 * session, seconds=0.1 * frame)).timestamp() * 1e6)
                new = f"img_{frame:05d}_{cams[sid]}_{us}us.jpg"
                parts["mapping" if session == 0 else "query"].append((kd, root, ts, sid, image, us, new))
        for part, rows in parts.items():
            kd0, names = rows[0][0], [r[6] for r in rows]
            sensors = kapture.Sensors()
            for sid, sensor in kd0.sensors.items():
                sensors[cams[sid]] = sensor
            records, poses = kapture.RecordsCamera(), kapture.Trajectories()
            for kd, _, ts, sid, _, us, new in rows:
                records[us, cams[sid]] = new
                poses[us, cams[sid]] = kd.trajectories[ts, sid]
            feats = {attr: {types[kind]: feature_subset(next(iter(getattr(kd0, attr).values())), names,
                                                        conf.local_features)}
                     for kind, attr in FEATURE_KINDS.items()}  # fmt: skip
            kcsv.kapture_to_dir(str(tmp / part), kapture.Kapture(sensors=sensors, records_camera=records,
                                                                 trajectories=poses, **feats))  # fmt: skip
            (tmp / part / "sensors" / "records_data").mkdir(parents=True, exist_ok=True)
            for kd, root, _, _, image, _, new in rows:
                for kind, attr in FEATURE_KINDS.items():
                    old = next(iter(getattr(kd, attr)))
                    dst = Path(get_features_fullpath(kind, types[kind], str(tmp / part), new))
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(get_features_fullpath(kind, old, str(root), image), dst)
        shutil.rmtree(tmp / "_synth")
    print(f"{out / name}: a synthetic slice ({preset}, seed {seed}) in the Extended CMU Seasons layout")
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
