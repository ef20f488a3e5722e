"""Bird's-eye figure of one synthetic slice: map points by class, camera positions by session.

The kind of picture the paper's Fig. 2(b) shows. It reads the slice's ``truth/`` (allowed for
analysis and plots only) and the camera poses of its map and query kaptures.

May import: io_utils, synth.
"""

import argparse
from pathlib import Path

import numpy as np

from .io_utils import InputError
from .synth import CLASSES

COLOURS = dict(facade="tab:blue", pole="tab:purple", foliage="tab:green", ground="tab:gray", car="tab:orange")


def camera_centres(kapture_dir):
    import kapture
    import kapture.io.csv as kcsv

    traj = kcsv.trajectories_from_file(str(Path(kapture_dir) / "sensors" / "trajectories.txt"))
    records = kcsv.records_camera_from_file(str(Path(kapture_dir) / "sensors" / "records_camera.txt"))
    out = []
    for ts, sensor, name in kapture.flatten(records):
        out.append((name.split("/")[0], sensor, traj[ts, sensor].inverse().t.ravel()))
    return out


def main(slice_dir, out_png, x_range=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    slice_dir = Path(slice_dir)
    truth = slice_dir / "truth" / "world.npz"
    if not truth.is_file():
        raise InputError(slice_dir, "not a synthetic slice (no truth/world.npz)")
    with np.load(truth) as z:
        xyz, cls, in_map, counts = z["xyz"], z["cls"], z["map_point_world_id"], z["map_obs_count"]
    fig, (ax_top, ax_count) = plt.subplots(2, 1, figsize=(14, 8), gridspec_kw=dict(height_ratios=[3, 1]))
    for i, name in enumerate(CLASSES):
        m = in_map[cls[in_map] == i]
        ax_top.scatter(xyz[m, 0], xyz[m, 1], s=2, c=COLOURS[name], label=f"{name} ({len(m)})", alpha=0.6)
    cams = camera_centres(slice_dir / "map") + camera_centres(slice_dir / "query")
    sessions = sorted({c[0] for c in cams})
    cmap = plt.get_cmap("viridis", len(sessions))
    for k, s in enumerate(sessions):
        c = np.array([x[2] for x in cams if x[0] == s and x[1] == "cam0"])
        ax_top.plot(c[:, 0], c[:, 1], ".", ms=3, color=cmap(k), label=s if k in (0, len(sessions) - 1) else None)
    ax_top.set_aspect("equal")
    ax_top.set_xlabel("x (m, along the street)")
    ax_top.set_ylabel("y (m)")
    ax_top.set_title(f"{slice_dir.name}: map points by class (from above), camera centres by session")
    ax_top.legend(loc="upper right", fontsize=7, markerscale=4, ncol=2)
    if x_range:
        ax_top.set_xlim(*x_range)
    bins = np.arange(0, counts.max() + 2)
    for i, name in enumerate(CLASSES):
        sel = cls[in_map] == i
        ax_count.hist(counts[sel], bins=bins, histtype="step", color=COLOURS[name], label=name, log=True)
    ax_count.set_xlabel("map observations per point")
    ax_count.set_ylabel("points")
    ax_count.legend(fontsize=7)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_png.with_name(f".{out_png.stem}.tmp.png")
    fig.savefig(tmp, dpi=120)
    tmp.replace(out_png)
    plt.close(fig)
    print(f"{out_png}: {len(in_map)} map points, {len(sessions)} sessions")


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--slice", required=True, help="a slice folder written by `dglmapsparse synth`")
    parser.add_argument("--out", required=True, help="PNG file to write")
    parser.add_argument("--x-range", type=float, nargs=2, help="show only this stretch of the street (m)")


def run(args):
    main(args.slice, args.out, args.x_range)
