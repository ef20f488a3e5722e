"""Matching and full-map localization at the paper's density, measured in one run.

    python experiments/bench_matching.py [--world DIR] [--slice slice0] [--cameras cam1] [--out DIR]
        [--runs fast,fast-poselib,fast-reference,kapture] [--repeats 3] [--reference-queries 100]

1. Matching: the slice's queries (cameras ``--cameras``) against their retrieved map images on the
   full map. Each repeat times, back to back, the float32 floor (``localize.product_floor``: the
   plain products of the same shapes and batches, nothing else) and the exact matcher
   (``localize.mutual_matches``, float32 and ``auto``), reporting the medians and the ratios
   matching / its own products and matching / floor; then the batched float32 matcher it
   replaced (``reference_mutual_matches``, on the first ``--reference-queries`` queries: it is
   slow) and whether the two give the same matches, and if not, how close to a tie each
   differing decision is (float64 margins, against float32's rounding bound).
2. Localization of the same queries on the full map with each run of ``--runs``: the fast
   localizer (``fast``: pycolmap RANSAC, the default; ``fast-poselib``; ``fast-reference``: the
   float32 reference matcher, i.e. the fast localizer before the exact matcher) and
   kapture-localization's scripts (``kapture``), each through ``dglmapsparse evaluate``: wall
   time, recall, speed-up over ``kapture``, and the share of queries whose poses agree with it.

Generates the ``paper`` world (seed 0, 1,404 map images, 2.8 M kpts) when DIR holds none. Writes
``bench_matching.json`` and ``bench_matching.md`` in ``--out``; experiments/benchmark.py runs the
same two parts as its ``match`` and ``localize-full`` stages.

May import: dglmapsparse.
"""

import argparse
import json
import os
import platform
import shutil
import statistics
import time
from pathlib import Path

import numpy as np

from dglmapsparse import evaluate, localize, synth
from dglmapsparse.localize import LocalizeConfig, mnn
from dglmapsparse.localize.rounding import error_bound
from dglmapsparse.pairs import read_pairs

RUNS = {
    "fast": ("fast", LocalizeConfig()),
    "fast-poselib": ("fast", LocalizeConfig(ransac="poselib")),
    "fast-reference": ("fast", LocalizeConfig(matcher="reference")),
    "kapture": ("kapture", LocalizeConfig()),
}


def machine():
    cpu = next((x.split(":", 1)[1].strip() for x in open("/proc/cpuinfo") if x.startswith("model name")), "?")
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    flags = sorted(mnn_flags() & {"avx512f", "avx512_bf16", "amx_bf16", "avx512_fp16", "amx_fp16", "avx2"})
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GB, {platform.system()} {platform.release()}, flags {flags}"


def mnn_flags():
    from dglmapsparse.localize import rounding

    return rounding.cpu_flags()


def inputs(sl, cameras):
    m = localize.read_map(sl / "map")
    q = localize.read_queries(sl / "query", m.feature_types, sensors=cameras)
    return m, q, localize.matching_inputs(m, q, read_pairs(sl / "pairs_query_map.txt", q.names, m.names))


def near_tie(x, got, ref):
    """For the matches on one side only: the largest over them of the smaller float64 margin
    (best - second best) of the match's row in its pair and of its column over the query's rows."""
    worst = 0.0
    for p, i, j in {tuple(r) for r in got} ^ {tuple(r) for r in ref}:
        qi, mi = x.pair_q[p], x.pair_m_local[p]
        q = x.q_desc[x.q_start[qi] : x.q_start[qi + 1]].astype(np.float64)
        m = x.m_desc[x.m_start[mi] : x.m_start[mi + 1]].astype(np.float64)
        row, col = np.sort(m @ q[i])[::-1], np.sort(q @ x.m_desc[j].astype(np.float64))[::-1]
        margins = [v[0] - v[1] for v in (row, col) if len(v) > 1]
        worst = max(worst, min(margins) if margins else 0.0)
    return worst


def matching(sl, cameras, repeats=3, reference_queries=100):
    m, q, x = inputs(sl, cameras)
    args = (x.q_desc, x.q_start, x.m_desc, x.m_start, x.pair_q, x.pair_m_local)
    nq, nm = np.diff(x.q_start)[x.pair_q], np.diff(x.m_start)[x.pair_m_local]
    flop = 2.0 * x.q_desc.shape[1] * float((nq * nm).sum())
    runs = {"floor": [], "float32": [], "float32 products": [], "auto": []}
    for _ in range(repeats):
        runs["floor"].append(mnn.product_floor(*args))
        for precision in ("float32", "auto"):
            st = mnn.MatchStats()
            got = localize.mutual_matches(*args, precision=precision, stats=st)
            runs[precision].append(st.seconds)
            if precision == "float32":
                runs["float32 products"].append(st.product_seconds)
                stats = st
            else:
                auto = st
    med = {k: statistics.median(v) for k, v in runs.items()}
    n_ref = int(np.searchsorted(x.pair_q, min(reference_queries, len(q.names))))
    t = time.perf_counter()
    ok = (nq[:n_ref] > 0) & (nm[:n_ref] > 0)
    ref = localize.reference_mutual_matches(*args[:4], x.pair_q[:n_ref][ok], x.pair_m_local[:n_ref][ok])
    ref_seconds = time.perf_counter() - t
    ref[:, 0] = np.flatnonzero(ok)[ref[:, 0]]
    ref = ref[np.lexsort((ref[:, 1], ref[:, 0]))]
    mine = got[got[:, 0] < n_ref]
    differ = len({tuple(r) for r in mine} ^ {tuple(r) for r in ref})
    t = time.perf_counter()
    localize.mutual_matches(*args[:4], x.pair_q[:n_ref], x.pair_m_local[:n_ref], precision="float32")
    new_seconds = time.perf_counter() - t
    return dict(
        n_queries=len(q.names), n_pairs=len(x.pair_q), gflop=flop / 1e9, n_matches=len(got), repeats=repeats,
        seconds=med, runs=runs, gflops_floor=flop / med["floor"] / 1e9,
        ratio_to_products=med["float32"] / med["float32 products"], ratio_to_floor=med["float32"] / med["floor"],
        auto_precision=auto.precision, calibration=auto.calibration, rechecked=stats.rechecked,
        pass_seconds=stats.pass_seconds, recheck_seconds=stats.recheck_seconds, crowded=stats.crowded,
        reference=dict(n_queries=min(reference_queries, len(q.names)), seconds=ref_seconds, exact_seconds=new_seconds,
                       n_matches=len(ref), differing=differ, largest_margin_of_a_difference=near_tie(x, mine, ref),
                       float32_bound=2 * error_bound("float32", x.q_desc.shape[1])[0]),
    )  # fmt: skip


def read_poses(folder):
    import kapture
    import kapture.io.csv as kcsv

    poses = folder / "poses" / "sensors"
    records = kcsv.records_camera_from_file(str(poses / "records_camera.txt"))
    trajectories = kcsv.trajectories_from_file(str(poses / "trajectories.txt"))
    return {name: trajectories[ts, s] for ts, s, name in kapture.flatten(records) if (ts, s) in trajectories}


def localization(sl, cameras, runs, work):
    out = {}
    for name in runs:
        localizer, conf = RUNS[name]
        folder = work / f"eval-{name}"
        shutil.rmtree(folder, ignore_errors=True)
        t = time.perf_counter()
        rec = evaluate.main(sl / "map", sl / "query", sl / "pairs_query_map.txt", folder, localizer, conf=conf,
                            sensors=cameras)  # fmt: skip
        out[name] = dict(seconds=time.perf_counter() - t, recall=rec["recall"], n_queries=rec["n_queries"],
                         n_localized=rec["n_localized"], poses=read_poses(folder))  # fmt: skip
    names = [r["name"] for r in rec["queries"]]
    ref = out.get("kapture")
    for name, r in out.items():
        if ref and name != "kapture":
            r["speedup"] = ref["seconds"] / r["seconds"]
            r["recall_diff"] = max(abs(r["recall"][k] - v) for k, v in ref["recall"].items())
            r["poses_agree"] = float(np.mean(list(localize.poses_agree(r["poses"], ref["poses"], names).values())))
    for r in out.values():
        del r["poses"]
    return out


def markdown_rows(mt, lo):
    """Two tables: matching against its floor and the reference; localization against kapture."""
    s = mt["seconds"]
    lines = [
        f"| matching, {mt['n_queries']} queries, {mt['n_pairs']:,} pairs, {mt['gflop']:.0f} GFLOP (median of "
        f"{mt['repeats']}) | seconds | note |",
        "|---|---|---|",
        f"| float32 floor (plain products, same shapes) | {s['floor']:.1f} | {mt['gflops_floor']:.0f} GFLOP/s |",
        f"| exact matcher, float32 | {s['float32']:.1f} | {mt['ratio_to_floor']:.2f}x the floor, "
        f"{mt['ratio_to_products']:.2f}x its own products ({s['float32 products']:.1f} s); passes "
        f"{mt['pass_seconds']:.1f} s, rows decided again {sum(mt['rechecked'].values()):,} "
        f"({mt['recheck_seconds']:.1f} s) |",
        f"| exact matcher, auto | {s['auto']:.1f} | chose {mt['auto_precision']} {mt['calibration'] or ''} |",
    ]
    r = mt["reference"]
    lines.append(
        f"| batched float32 reference, first {r['n_queries']} queries | {r['seconds']:.1f} | exact matcher "
        f"{r['exact_seconds']:.1f} s on the same; {r['differing']} of {r['n_matches']:,} matches differ, "
        f"each a near tie: float64 margin <= {r['largest_margin_of_a_difference']:.1e} "
        f"(float32's bound {r['float32_bound']:.1e}) |"
    )
    lines += ["", "| localization, full map | seconds | recall | vs kapture |", "|---|---|---|---|"]
    for name, x in lo.items():
        rec = " / ".join(f"{v:.3f}" for v in x["recall"].values())
        vs = (f"{x['speedup']:.2f}x quicker, recall within {x['recall_diff']:.3f}, poses agree {x['poses_agree']:.3f}"
              if "speedup" in x else "")  # fmt: skip
        lines.append(f"| `{name}` | {x['seconds']:.1f} | {rec} | {vs} |")
    return lines


def markdown(doc):
    head = (
        f"Machine: {doc['machine']}. Date: {doc['date']}. World: {doc['world']}, {doc['slice']}, cameras "
        + ",".join(doc["cameras"])
    )
    return "\n".join([head + ".", ""] + markdown_rows(doc["matching"], doc["localization"]))


def main(world, slice_name="slice0", cameras=("cam1",), out="runs/bench_matching", runs=tuple(RUNS), repeats=3,
         reference_queries=100):  # fmt: skip
    world, out = Path(world), Path(out)
    if not (world / slice_name / "map").is_dir():
        synth.main("paper", 0, world)
    out.mkdir(parents=True, exist_ok=True)
    sl = world / slice_name
    doc = dict(machine=machine(), date=time.strftime("%Y-%m-%d"), world=str(world), slice=slice_name,
               cameras=list(cameras))  # fmt: skip
    doc["matching"] = matching(sl, list(cameras), repeats, reference_queries)
    doc["localization"] = localization(sl, list(cameras), runs, out)
    (out / "bench_matching.json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
    text = markdown(doc)
    (out / "bench_matching.md").write_text(text + "\n")
    print(text)
    return doc


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", default="runs/benchmark/scale-1/world")
    parser.add_argument("--slice", default="slice0")
    parser.add_argument("--cameras", default="cam1", help="comma-separated query cameras")
    parser.add_argument("--out", default="runs/bench_matching")
    parser.add_argument("--runs", default=",".join(RUNS), help=f"comma-separated, of {list(RUNS)}")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--reference-queries", type=int, default=100)
    a = parser.parse_args()
    unknown = sorted(set(a.runs.split(",")) - set(RUNS))
    if unknown:
        parser.error(f"unknown runs {unknown}; choose from {list(RUNS)}")
    main(a.world, a.slice, tuple(a.cameras.split(",")), a.out, tuple(a.runs.split(",")), a.repeats,
         a.reference_queries)  # fmt: skip
