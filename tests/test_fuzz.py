"""Property-based fuzzing of the commands that read a kapture map: graph, sparsify and localize.

A small valid synthetic world (8 map images, 314 points, 4 queries) is mutated one way per example
(hypothesis picks the file and the mutation: a line deleted, duplicated or swapped, a number
replaced by nan / inf / -1 / a huge int / a float / garbage, a text file truncated; a binary
feature file truncated, extended or with bytes flipped; a file deleted), then each command runs
in-process through ``cli.main``. Each must either succeed with an output that reads back and is
consistent with the mutated map, or exit 2 with exactly one stderr line naming a file under the
mutated map (or the selection or pairs file). Never an exception escaping ``cli.main``, never an
output or temporary folder left behind by a failure, never a modified input.
"""

import json
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import NamedTuple

import kapture
import kapture.io.csv as kcsv
import numpy as np
import pytest
from conftest import ROOT, snapshot
from hypothesis import given, settings
from hypothesis import strategies as st
from test_bad_input import run_in_process  # stderr as a user sees it: printed, warned and logged lines

from dglmapsparse import graph, sparsify, synth

sys.path.insert(0, str(ROOT / "experiments"))
import bench_fuzz_world  # noqa: E402

# 8 map images (2 sessions x 2 cameras x 2 frames), 4 queries, about 300 points: the benchmark's
# world, so that its times are this test's (docs/measurements.md)
SMALL_WORLD = bench_fuzz_world.SMALL_WORLD
# 140 s here on one core (taskset -c 0): 75 ms per example (the copy, the three commands, the checks)
MAX_EXAMPLES = 1800

# the largest files first: hypothesis draws the first entries of a list more often
TEXT_FILES = (
    "reconstruction/observations.txt",
    "reconstruction/points3d.txt",
    "sensors/trajectories.txt",
    "sensors/records_camera.txt",
    "reconstruction/keypoints/r2d2/keypoints.txt",
    "reconstruction/descriptors/r2d2/descriptors.txt",
    "sensors/sensors.txt",
)
TEXT_OPS = ("delete_line", "duplicate_line", "swap_lines", "replace_field", "truncate")
BINARY_OPS = ("truncate", "append", "flip")
# what replaces a number: non-finite, negative, beyond int64, beyond float64, a float where an int
# is expected, text, nothing
VALUES = ("nan", "inf", "-inf", "-1", "9223372036854775808", "1e400", "2.5", "x!", "")


class Mutation(NamedTuple):
    kind: str  # "text", "binary" or "delete"
    target: object  # a TEXT_FILES entry, or an index into the binary feature files / all files
    op: str
    a: int  # line, field or byte position (taken modulo the file's size)
    b: int
    value: object  # the text of a replaced field, or the bytes appended or xored


POSITION = st.integers(0, 1 << 20)
TEXT = st.builds(Mutation, st.just("text"), st.sampled_from(TEXT_FILES), st.sampled_from(TEXT_OPS), POSITION,
                 POSITION, st.sampled_from(VALUES))  # fmt: skip
BINARY = st.builds(Mutation, st.just("binary"), POSITION, st.sampled_from(BINARY_OPS), POSITION, POSITION,
                   st.binary(min_size=1, max_size=16))  # fmt: skip
DELETE = st.builds(Mutation, st.just("delete"), POSITION, st.just("delete"), st.just(0), st.just(0), st.just(None))
# half of the mutations in the text files, which have the most ways to go wrong
MUTATIONS = st.sampled_from(("text", "text", "binary", "delete")).flatmap(
    {"text": TEXT, "binary": BINARY, "delete": DELETE}.get
)


def _is_number(field):
    try:
        float(field)
        return True
    except ValueError:
        return False


def mutate(root: Path, m: Mutation):
    """Apply ``m`` to the kapture at ``root``; returns the file it changed (relative to root)."""
    if m.kind == "text":
        path = root / m.target
        if not path.is_file():
            return None
        lines = path.read_text().splitlines(keepends=True)
        data = [i for i, line in enumerate(lines) if line.strip() and not line.startswith("#")]
        if m.op == "truncate":
            text = "".join(lines)
            path.write_text(text[: m.a % (len(text) + 1)])
        elif m.op == "replace_field" and data:
            i = data[m.a % len(data)]
            fields = lines[i].rstrip("\n").split(",")
            numbers = [j for j, f in enumerate(fields) if _is_number(f)] or list(range(len(fields)))
            fields[numbers[m.b % len(numbers)]] = " " + m.value
            lines[i] = ",".join(fields) + "\n"
            path.write_text("".join(lines))
        elif lines and m.op != "replace_field":
            i, j = m.a % len(lines), m.b % len(lines)
            if m.op == "delete_line":
                del lines[i]
            elif m.op == "duplicate_line":
                lines.insert(j, lines[i])
            else:
                lines[i], lines[j] = lines[j], lines[i]
            path.write_text("".join(lines))
        return m.target
    if m.kind == "binary":
        files = sorted(p for p in root.rglob("*") if p.suffix in (".kpt", ".desc"))
        path = files[m.target % len(files)]
        raw = bytearray(path.read_bytes())
        if m.op == "truncate":
            raw = raw[: m.a % (len(raw) + 1)]
        elif m.op == "append":
            raw += m.value
        elif raw:
            for k, byte in enumerate(m.value):
                raw[(m.a + k * (m.b % 97 + 1)) % len(raw)] ^= byte or 0xFF
        path.write_bytes(bytes(raw))
        return str(path.relative_to(root))
    files = sorted(p for p in root.rglob("*") if p.is_file())
    path = files[m.target % len(files)]
    path.unlink()
    return str(path.relative_to(root))


def run_command(cmd, args):
    return run_in_process(cmd, *args)


def check_graph_output(out, map_dir):
    import torch

    g, meta = graph.load_graph(out)
    kd = kcsv.kapture_from_dir(str(map_dir))  # kapture reads a map we accepted
    n_k = g.num_nodes("keypoint")
    assert g.num_edges("visibility") == g.num_edges("containing") == n_k > 0
    assert g.num_nodes("point") == len(kd.points3d)
    assert g.num_nodes("image") == len(meta["image_names"]) == len(list(kapture.flatten(kd.records_camera)))
    assert int(g.nodes["point"].data["n_obs"].sum()) == n_k
    for ntype, key in (("keypoint", "desc"), ("keypoint", "xy"), ("point", "xyz")):
        assert torch.isfinite(g.nodes[ntype].data[key].float()).all(), key
    image = g.nodes["keypoint"].data["image"]
    assert (g.nodes["keypoint"].data["kp_index"] < g.nodes["image"].data["n_kpts_file"][image]).all()
    assert torch.isfinite(g.nodes["image"].data["center"][image.unique()]).all()  # observing images are posed


def check_sparsify_output(out, map_dir, selected):
    kd = kcsv.kapture_from_dir(str(out))
    source = kcsv.kapture_from_dir(str(map_dir))
    assert np.array_equal(np.loadtxt(out / "source_point_ids.txt", dtype=np.int64, ndmin=1), selected)
    # colours are not checked (nothing reads them): a NaN one is copied as it is
    assert np.array_equal(np.asarray(kd.points3d), np.asarray(source.points3d)[selected], equal_nan=True)
    n_obs = sum(len(kd.observations[p][t]) for p in kd.observations for t in kd.observations[p])
    assert json.loads((out / sparsify.PROVENANCE).read_text())["n_kpts"] == n_obs


def check_localize_output(out, query_dir, n_map_points):
    # its observations name the map's points, which kapture_from_dir cannot load without points3d
    kd = kcsv.kapture_from_dir(str(out), skip_list=[kapture.Observations])
    query = kcsv.kapture_from_dir(str(query_dir))
    assert sorted(r[2] for r in kapture.flatten(kd.records_camera)) == sorted(
        r[2] for r in kapture.flatten(query.records_camera)
    )
    for ts, sensor in kd.trajectories.key_pairs() if kd.trajectories else []:
        pose = kd.trajectories[ts, sensor]
        assert np.isfinite(pose.t_raw).all() and np.isfinite(pose.r_raw).all()
    obs_file = out / "reconstruction" / "observations.txt"
    if obs_file.is_file():  # absent when no query was localized
        assert all(0 <= p < n_map_points for p in kcsv.observations_from_file(str(obs_file)))


@pytest.fixture(scope="module")
def small_world(tmp_path_factory):
    out = tmp_path_factory.mktemp("fuzz") / "world"
    synth.main("tiny", 0, out, overrides=SMALL_WORLD)
    slice0 = out / "slice0"
    for p in slice0.rglob("*"):  # the examples' inputs are read-only, as a user's data may be
        p.chmod(0o555 if p.is_dir() else 0o444)
    return slice0


def test_graph_on_the_small_world(small_world, tmp_path):
    """The fuzz's world: 8 map images and a few hundred points (its commands' times are measured by
    experiments/bench_fuzz_world.py on the same world, not asserted here)."""
    rc, lines = run_command("graph", ["--map", small_world / "map", "--out", tmp_path / "g"])
    assert rc == 0, lines
    g, _ = graph.load_graph(tmp_path / "g")
    assert g.num_nodes("image") == 8 and 200 <= g.num_nodes("point") <= 500


def test_fuzz_kapture_inputs(small_world, tmp_path, capsys):
    map_src, query, pairs = small_world / "map", small_world / "query", small_world / "pairs_query_map.txt"
    n_points = len(kcsv.points3d_from_file(str(map_src / "reconstruction" / "points3d.txt")))
    shared = snapshot(small_world)
    tried, outcomes = Counter(), Counter()

    @settings(max_examples=MAX_EXAMPLES, deadline=None, database=None, derandomize=True)
    @given(mutation=MUTATIONS, seed=st.integers(0, 1 << 16))
    def one_example(mutation, seed):
        work = Path(tempfile.mkdtemp(dir=tmp_path))
        try:
            map_dir = work / "map"
            shutil.copytree(map_src, map_dir)
            for p in map_dir.rglob("*"):
                p.chmod(0o755 if p.is_dir() else 0o644)
            changed = mutate(map_dir, mutation)
            tried[mutation.kind, mutation.op, mutation.target if mutation.kind == "text" else Path(changed).suffix] += 1
            rng = np.random.default_rng(seed)
            selected = np.sort(rng.choice(n_points, int(rng.integers(1, n_points)), replace=False))
            selection = sparsify.write_selection(
                work / "selection.json", sparsify.Selection(selected, "random", len(selected), seed, n_points)
            )
            before = snapshot(map_dir), selection.read_bytes()
            commands = {
                "graph": ["--map", map_dir],
                "sparsify": ["--map", map_dir, "--select", selection],
                "localize": ["--map", map_dir, "--query", query, "--pairs", pairs],
            }
            for cmd, args in commands.items():
                out = work / f"out_{cmd}" / cmd
                rc, lines = run_command(cmd, [*args, "--out", out])
                outcomes[cmd, rc] += 1
                assert rc in (0, 2), (cmd, mutation, lines)
                left = sorted(p.name for p in out.parent.iterdir()) if out.parent.exists() else []
                assert left == ([cmd] if rc == 0 else []), (cmd, mutation, left, lines)
                if rc == 2:
                    assert len(lines) == 1 and lines[0].startswith(f"dglmapsparse {cmd}: error: "), (mutation, lines)
                    assert any(str(p) in lines[0] for p in (map_dir, selection, pairs)), (mutation, lines)
                elif cmd == "graph":
                    check_graph_output(out, map_dir)
                elif cmd == "sparsify":
                    check_sparsify_output(out, map_dir, selected)
                else:
                    check_localize_output(out, query, n_points)
            assert (snapshot(map_dir), selection.read_bytes()) == before, ("an input was modified", mutation)
        finally:
            shutil.rmtree(work, ignore_errors=True)

    t0 = time.perf_counter()
    one_example()
    seconds = time.perf_counter() - t0
    assert snapshot(small_world) == shared, "the shared world was modified"
    n = sum(tried.values())
    by_kind, by_file = Counter(), Counter()
    for (kind, op, target), count in tried.items():
        by_kind[kind, op] += count
        by_file[Path(target).name if kind == "text" else f"{kind} {target}"] += count
    with capsys.disabled():
        print(
            f"\nfuzz: {n} mutations in {seconds:.0f} s; by kind: "
            + ", ".join(f"{k}/{o} {c}" for (k, o), c in sorted(by_kind.items()))
        )
        print("fuzz: by file: " + ", ".join(f"{f} {c}" for f, c in sorted(by_file.items())))
        print(
            "fuzz: outcomes (command, exit code): "
            + ", ".join(f"{c} {r}: {k}" for (c, r), k in sorted(outcomes.items()))
        )
    # the mutations reach every kind, and both outcomes happen for each command
    assert n >= MAX_EXAMPLES * 0.9
    assert {kind for kind, _ in by_kind} == {"text", "binary", "delete"}
    for cmd in ("graph", "sparsify", "localize"):
        assert outcomes[cmd, 0] > 0 and outcomes[cmd, 2] > 0
