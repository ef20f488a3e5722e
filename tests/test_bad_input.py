"""Bad input: one line naming the file and the problem, non-zero exit, no output left behind.

``CASES`` is a table of damaged kaptures (case id, mutation, the file the error must name, the
problem it must state, the entry points it applies to); ``test_bad_kapture`` runs each case
through each kapture-reading command in-process (``cli.main``): ``graph`` and ``sparsify`` on a copy
of the maupertuis sample, ``localize`` and ``evaluate`` on a copy of the tiny synthetic world's map,
``graph --queries`` on a localized query kapture, ``evaluate`` on a copy of the world's queries
(whose poses are its ground truth). A few cases also run as real processes.
"""

import io
import logging
import re
import shutil
import warnings
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from functools import partial

import numpy as np
import pytest
from conftest import run_cli, snapshot

from dglmapsparse import cli


@pytest.fixture
def bad_map(maupertuis, tmp_path):
    return writable_copy(maupertuis, tmp_path / "map")


def writable_copy(src, dst):
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("matches", "records_data"))
    for p in dst.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)  # the shared samples are read-only
    return dst


def rewrite(path, old, new):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def expect_error(kapture_dir, tmp_path, names_file, problem):
    before = snapshot(kapture_dir)
    out = tmp_path / "out" / "graph"
    result = run_cli("graph", "--map", kapture_dir, "--out", out)
    lines = result.stderr.strip().splitlines()
    assert result.returncode != 0
    assert len(lines) == 1, result.stderr
    assert str(names_file) in lines[0] and problem in lines[0], lines[0]
    assert not out.exists() and not any(out.parent.glob(".graph*")), "half-written output left behind"
    assert snapshot(kapture_dir) == before, "the input was modified"


@contextmanager
def stderr_lines():
    """The lines a user would see on stderr while the block runs in-process: what is printed, the
    warnings Python shows by default (not libraries' DeprecationWarnings), and log records of
    level WARNING and above (kapture gives the root logger a stderr handler when imported)."""
    lines, records = [], []
    handler = logging.Handler(logging.WARNING)
    handler.emit = records.append
    root = logging.getLogger()
    root.addHandler(handler)
    err = io.StringIO()
    try:
        with warnings.catch_warnings(record=True) as shown, redirect_stderr(err), redirect_stdout(io.StringIO()):
            warnings.resetwarnings()
            warnings.simplefilter("always")
            for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                warnings.simplefilter("ignore", category)
            yield lines
    finally:
        root.removeHandler(handler)
    lines += err.getvalue().splitlines()
    lines += [f"warning: {w.category.__name__}: {w.message}" for w in shown]
    lines += [f"log: {r.levelname}: {r.getMessage()}" for r in records]


def run_in_process(cmd, *args):
    """(exit code, stderr lines) of ``dglmapsparse CMD ARGS`` run by cli.main in this process; an
    exception escaping cli.main (a traceback for the user) fails the test."""
    with stderr_lines() as lines:
        rc = cli.main([cmd, *map(str, args)])
    return rc, lines


# ---- mutations of a kapture folder (maupertuis: SIFT, uint8 descriptors; synthetic: r2d2, float32)


def feature_dir(k, kind):
    """reconstruction/keypoints/TYPE (kind "keypoints") or reconstruction/descriptors/TYPE."""
    (folder,) = [p for p in (k / "reconstruction" / kind).iterdir() if p.is_dir()]
    return folder


def feature_files(k, kind):
    return sorted(feature_dir(k, kind).rglob("*.kpt" if kind == "keypoints" else "*.desc"))


def config(k, kind):
    """(config file, dtype, dsize) of the keypoints or descriptors."""
    path = feature_dir(k, kind) / f"{kind}.txt"
    fields = [f.strip() for f in data_lines(path)[0][1].split(",")]
    return path, np.dtype(fields[1]), int(fields[2])


def data_lines(path):
    lines = path.read_text().splitlines(keepends=True)
    return [(i, line) for i, line in enumerate(lines) if line.strip() and not line.startswith("#")]


def set_fields(relpath, values, k, line=0):
    """Replace fields of the ``line``-th data line of ``relpath``: values = {field index: text}."""
    path = relpath(k) if callable(relpath) else k / relpath
    lines = path.read_text().splitlines(keepends=True)
    i = data_lines(path)[line][0]
    fields = lines[i].rstrip("\n").split(",")
    for j, value in values.items():
        fields[j] = " " + value if j else value
    lines[i] = ",".join(fields) + "\n"
    path.write_text("".join(lines))


def keep_header(relpath, k):
    path = k / relpath
    path.write_text("".join(line for line in path.read_text().splitlines(keepends=True) if line.startswith("#")))


def delete_line(relpath, i, k):
    path = k / relpath
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:i] + lines[i + 1 :]))


def delete_data_line(relpath, k, line=0, duplicate=False):
    path = k / relpath
    lines = path.read_text().splitlines(keepends=True)
    i = data_lines(path)[line][0]
    lines[i : i + 1] = [lines[i]] * 2 if duplicate else []
    path.write_text("".join(lines))


def first_observation(k):
    """(point, keypoints type, image, keypoint) of the first pair of observations.txt."""
    fields = [f.strip() for f in data_lines(k / "reconstruction" / "observations.txt")[0][1].split(",")]
    return int(fields[0]), fields[1], fields[2], int(fields[3])


def n_points(k):
    return len(data_lines(k / "reconstruction" / "points3d.txt"))


def add_observation(k, point=None, keypoint=None):
    """A line observing ``point`` (default: another point than the first observation's) at the
    first observation's image and keypoint (default: the same keypoint)."""
    p, ktype, image, kp = first_observation(k)
    point = (p - 1 if p else p + 1) if point is None else point(k)
    with open(k / "reconstruction" / "observations.txt", "a") as f:
        f.write(f"{point}, {ktype}, {image}, {kp if keypoint is None else keypoint}\n")


def not_a_kapture(k):
    shutil.rmtree(k)
    k.mkdir()


def delete(relpath, k):
    (k / relpath).unlink()


def delete_features_of_first_observation(kind, k):
    image = first_observation(k)[2]
    (feature_dir(k, kind) / (image + (".kpt" if kind == "keypoints" else ".desc"))).unlink()


def resize_files(kind, k, rows=0, extra=0):
    """Every feature file of ``kind`` ``rows`` whole rows and ``extra`` bytes longer (or shorter)."""
    _, dtype, dsize = config(k, kind)
    for f in feature_files(k, kind):
        raw = f.read_bytes()
        delta = rows * dsize * dtype.itemsize + extra
        f.write_bytes(raw[:delta] if delta < 0 else raw + bytes(delta))


def set_config(kind, values, k):
    set_fields(lambda k: config(k, kind)[0], values, k=k)


def float_descriptors(k, fill):
    """Every descriptor file rewritten as float32 (and descriptors.txt saying so), then ``fill``
    applied to each (N, D) array."""
    path, dtype, dsize = config(k, "descriptors")
    for f in feature_files(k, "descriptors"):
        d = np.fromfile(f, dtype=dtype).reshape(-1, dsize).astype(np.float32)
        fill(d)
        d.tofile(f)
    set_fields(path, {1: "float32"}, k)


def keypoint_value(k, value):
    _, dtype, dsize = config(k, "keypoints")
    for f in feature_files(k, "keypoints"):
        kps = np.fromfile(f, dtype=dtype).reshape(-1, dsize)
        kps[0, 0] = value
        kps.tofile(f)


def first_row_nan(d):
    d[0, 0] = np.nan


def too_large_for_float16(d):
    d[:, 0] = 1e6


TRAJECTORIES, RECORDS, SENSORS = "sensors/trajectories.txt", "sensors/records_camera.txt", "sensors/sensors.txt"
POINTS, OBSERVATIONS = "reconstruction/points3d.txt", "reconstruction/observations.txt"
MAP_ENTRIES = ("graph", "sparsify", "localize", "evaluate")
HUGE = "9223372036854775808"  # 2**63, one more than int64 holds

# (case id, mutation of a kapture folder, the path the error names ({keypoints} / {descriptors}:
# the feature folders), the problem it states, the entry points). Cases marked "fuzz" are
# regressions of what tests/test_fuzz.py's mutations found before these checks: an exception
# escaping cli.main (a traceback), or a damaged map accepted, giving a graph with non-finite
# values or unposed images.
CASES = [
    ("not_a_kapture", not_a_kapture, "", "not a kapture folder", MAP_ENTRIES),
    ("sensors_without_header", partial(delete_line, SENSORS, 0), SENSORS, "no kapture format header",
     MAP_ENTRIES),
    ("old_kapture_format", lambda k: rewrite(k / SENSORS, "format: 1.1", "format: 1.0"), SENSORS,
     "kapture format 1.0", MAP_ENTRIES),
    ("no_images", partial(keep_header, RECORDS), RECORDS, "missing or empty", MAP_ENTRIES),
    ("timestamp_not_an_int", partial(set_fields, RECORDS, {0: "2.5"}), RECORDS, "kapture could not read it",
     MAP_ENTRIES),
    ("timestamp_beyond_int64 (fuzz)", partial(set_fields, RECORDS, {0: HUGE}), RECORDS, "does not fit in 64 bits",
     MAP_ENTRIES),
    ("no_points3d_file", partial(delete, POINTS), POINTS, "the map has no points3d", MAP_ENTRIES),
    ("no_points", partial(keep_header, POINTS), POINTS, "the map has no points3d", MAP_ENTRIES),
    ("point_nan", partial(set_fields, POINTS, {0: "nan"}), POINTS, "NaN or infinite coordinates", MAP_ENTRIES),
    ("point_inf", partial(set_fields, POINTS, {2: "-inf"}), POINTS, "NaN or infinite coordinates", MAP_ENTRIES),
    ("point_garbage", partial(set_fields, POINTS, {1: "x!"}), POINTS, "kapture could not read it", MAP_ENTRIES),
    ("pose_nan", partial(set_fields, TRAJECTORIES, {2: "nan"}), TRAJECTORIES, "is not finite", MAP_ENTRIES),
    ("pose_inf", partial(set_fields, TRAJECTORIES, {6: "inf"}), TRAJECTORIES, "is not finite", MAP_ENTRIES),
    ("pose_zero_rotation", partial(set_fields, TRAJECTORIES, {2: "0", 3: "0", 4: "0", 5: "0"}), TRAJECTORIES,
     "is not finite", MAP_ENTRIES),
    ("pose_without_rotation (fuzz)", partial(set_fields, TRAJECTORIES, {2: ""}), TRAJECTORIES, "is incomplete",
     MAP_ENTRIES),
    ("pose_without_translation (fuzz)", partial(set_fields, TRAJECTORIES, {7: ""}), TRAJECTORIES, "is incomplete",
     MAP_ENTRIES),
    ("image_without_pose (fuzz)", partial(delete_data_line, TRAJECTORIES), TRAJECTORIES,
     "observes points but has no pose", MAP_ENTRIES),
    ("no_trajectories", partial(delete, TRAJECTORIES), TRAJECTORIES, "observes points but has no pose",
     MAP_ENTRIES),
    ("no_observations", partial(keep_header, OBSERVATIONS), OBSERVATIONS, "no observations of keypoint type",
     MAP_ENTRIES),
    ("observation_of_a_missing_image", partial(set_fields, OBSERVATIONS, {2: "missing.jpg"}), OBSERVATIONS,
     "'missing.jpg', which is not in records_camera.txt", MAP_ENTRIES),
    ("observation_of_a_missing_keypoint", partial(set_fields, OBSERVATIONS, {3: "999999"}), OBSERVATIONS,
     "keypoint 999999 of image", MAP_ENTRIES),
    ("observation_of_a_negative_keypoint", partial(set_fields, OBSERVATIONS, {3: "-1"}), OBSERVATIONS,
     "keypoint -1 of image", MAP_ENTRIES),
    ("observation_of_a_missing_point", partial(add_observation, point=lambda k: n_points(k) + 7, keypoint=0),
     OBSERVATIONS, "does not exist (the map has", MAP_ENTRIES),
    ("keypoint_observes_two_points", add_observation, OBSERVATIONS, "observes two points", MAP_ENTRIES),
    ("observation_listed_twice", partial(delete_data_line, OBSERVATIONS, duplicate=True), OBSERVATIONS,
     "is listed twice", MAP_ENTRIES),
    ("keypoint_file_missing", partial(delete_features_of_first_observation, "keypoints"), "{keypoints}",
     "missing, but observations name keypoints of image", MAP_ENTRIES),
    ("descriptor_file_missing", partial(delete_features_of_first_observation, "descriptors"), "{descriptors}",
     "missing, but observations name descriptors of image", MAP_ENTRIES),
    ("keypoint_files_not_whole_rows", partial(resize_files, "keypoints", extra=1), "{keypoints}",
     "not a whole number of keypoints", MAP_ENTRIES),
    ("descriptor_files_truncated", partial(resize_files, "descriptors", extra=-1), "{descriptors}",
     "not a whole number of descriptors", MAP_ENTRIES),
    ("descriptor_files_one_row_short", partial(resize_files, "descriptors", rows=-1), "{descriptors}",
     "descriptors but", MAP_ENTRIES),
    ("keypoints_dtype_differs_from_header", partial(set_config, "keypoints", {1: "uint8"}), "{keypoints}",
     "descriptors but", MAP_ENTRIES),
    ("keypoints_dsize_1", partial(set_config, "keypoints", {2: "1"}), "{keypoints}/keypoints.txt",
     "dsize 1 is not a size of keypoints", MAP_ENTRIES),
    ("keypoints_dsize_negative (fuzz)", partial(set_config, "keypoints", {2: "-1"}), "{keypoints}/keypoints.txt",
     "dsize -1 is not a size of keypoints", MAP_ENTRIES),
    ("descriptors_dsize_negative (fuzz)", partial(set_config, "descriptors", {2: "-1"}),
     "{descriptors}/descriptors.txt", "dsize -1 is not a size of descriptors", MAP_ENTRIES),
    ("descriptors_dsize_beyond_int64 (fuzz)", partial(set_config, "descriptors", {2: HUGE}),
     "{descriptors}/descriptors.txt", "is not a size of descriptors", MAP_ENTRIES),
    ("keypoints_dtype_unknown", partial(set_config, "keypoints", {1: "foo"}), "{keypoints}/keypoints.txt",
     "kapture could not read it: NameError", MAP_ENTRIES),
    ("descriptors_dtype_bool", partial(set_config, "descriptors", {1: "bool"}), "{descriptors}/descriptors.txt",
     "dtype bool is not a number type", MAP_ENTRIES),
    ("descriptors_nan", partial(float_descriptors, fill=first_row_nan), "{descriptors}",
     "descriptors contain NaN or infinite values", MAP_ENTRIES),
    ("keypoints_inf (fuzz)", partial(keypoint_value, value=np.inf), "{keypoints}",
     "keypoints contain NaN or infinite values", MAP_ENTRIES),
    # only graph keeps descriptors as float16; localize's float32 holds them
    ("descriptors_beyond_float16 (fuzz)", partial(float_descriptors, fill=too_large_for_float16), "{descriptors}",
     "beyond float16's range", ("graph",)),
    # a localized query kapture (graph --queries): its observations name the map's points
    ("query_observation_listed_twice", partial(delete_data_line, OBSERVATIONS, duplicate=True), OBSERVATIONS,
     "is listed twice", ("graph-queries",)),
    ("query_keypoint_observes_two_points", add_observation, OBSERVATIONS, "observes two points", ("graph-queries",)),
    ("query_observation_of_a_missing_point", partial(add_observation, point=lambda k: 10**6, keypoint=0),
     OBSERVATIONS, "point id 1000000 does not exist", ("graph-queries",)),
    # the query kapture's ground truth, which evaluate compares the poses with
    ("query_pose_nan", partial(set_fields, TRAJECTORIES, {2: "nan"}), TRAJECTORIES, "is not finite",
     ("evaluate-query",)),
]  # fmt: skip
CASE = {case[0]: case for case in CASES}


@pytest.fixture(scope="module")
def localized_queries(synth_tiny, tmp_path_factory):
    """The tiny world's cam1 queries localized on its map: a localized query kapture."""
    from dglmapsparse import localize

    s = synth_tiny / "slice0"
    out = tmp_path_factory.mktemp("bad_input") / "queries"
    localize.main(s / "map", s / "query", s / "pairs_query_map.txt", out, sensors=["cam1"])
    return out


def damaged(request, tmp_path, case_id, entry):
    """(the damaged kapture, the command line that reads it) for one case and entry point."""
    from dglmapsparse import sparsify

    if entry in ("graph", "sparsify"):
        base = request.getfixturevalue("maupertuis")
    elif entry == "graph-queries":
        base = request.getfixturevalue("localized_queries")
    elif entry == "evaluate-query":
        base = request.getfixturevalue("synth_tiny") / "slice0" / "query"
    else:
        base = request.getfixturevalue("synth_tiny") / "slice0" / "map"
    k = writable_copy(base, tmp_path / "kapture")
    if entry == "sparsify":  # every point of the undamaged map: the damage, not the selection, is at fault
        n = n_points(k)
        selection = sparsify.write_selection(tmp_path / "sel.json", sparsify.Selection(np.arange(n), "all", n, None, n))
    CASE[case_id][1](k)
    out = tmp_path / "out" / entry
    s = request.getfixturevalue("synth_tiny") / "slice0" if entry not in ("graph", "sparsify") else None
    argv = {
        "graph": lambda: ["graph", "--map", k],
        "graph-queries": lambda: ["graph", "--map", s / "map", "--queries", k],
        "sparsify": lambda: ["sparsify", "--map", k, "--select", selection],
        "localize": lambda: ["localize", "--map", k, "--query", s / "query", "--pairs", s / "pairs_query_map.txt"],
        "evaluate": lambda: ["evaluate", "--map", k, "--query", s / "query", "--pairs", s / "pairs_query_map.txt"],
        "evaluate-query": lambda: ["evaluate", "--map", s / "map", "--query", k, "--pairs", s / "pairs_query_map.txt"],
    }[entry]()
    return k, argv + ["--out", out], out


def expected_path(k, where):
    if not where:
        return k
    for kind in ("keypoints", "descriptors"):
        if "{" + kind + "}" in where and (k / "reconstruction" / kind).is_dir():
            where = where.replace("{" + kind + "}", str(feature_dir(k, kind).relative_to(k)))
    return k / where


@pytest.mark.parametrize(
    "case_id, entry", [(case[0], entry) for case in CASES for entry in case[4]], ids=lambda v: v.split(" ")[0]
)
def test_bad_kapture(request, tmp_path, case_id, entry):
    _, _, where, problem, _ = CASE[case_id]
    k, argv, out = damaged(request, tmp_path, case_id, entry)
    names = expected_path(k, where)  # before the run: not_a_kapture has no feature folders
    before = snapshot(k)
    rc, lines = run_in_process(*argv)
    assert rc == 2, lines
    assert len(lines) == 1 and lines[0].startswith(f"dglmapsparse {argv[0]}: error: "), lines
    assert str(names) in lines[0] and problem in lines[0], lines[0]
    assert not out.exists() and not (out.parent.exists() and any(out.parent.iterdir())), "output left behind"
    assert snapshot(k) == before, "the input was modified"


@pytest.mark.parametrize(
    "case_id, entry",
    [("pose_without_rotation (fuzz)", "graph"), ("keypoint_observes_two_points", "sparsify"),
     ("descriptors_dsize_beyond_int64 (fuzz)", "localize"), ("image_without_pose (fuzz)", "evaluate")],
    ids=lambda v: v.split(" ")[0],
)  # fmt: skip
def test_bad_kapture_in_a_real_process(request, tmp_path, case_id, entry):
    """The real command prints the same single line (nothing else reaches stderr: no warning, no
    log line, no traceback) and exits 2."""
    _, _, where, problem, _ = CASE[case_id]
    k, argv, out = damaged(request, tmp_path, case_id, entry)
    result = run_cli(*argv)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert re.match(f"dglmapsparse {argv[0]}: error: {re.escape(str(expected_path(k, where)))}", lines[0])
    assert problem in lines[0] and not out.exists(), lines[0]


def test_not_a_kapture(tmp_path):
    (tmp_path / "empty").mkdir()
    expect_error(tmp_path / "empty", tmp_path, tmp_path / "empty", "not a kapture folder")


def test_keypoints_and_descriptors_counts_differ(bad_map, tmp_path):
    desc = bad_map / "reconstruction" / "descriptors" / "SIFT" / "01.jpg.desc"
    desc.write_bytes(desc.read_bytes()[:-128])  # one descriptor (uint8 x 128) short
    expect_error(bad_map, tmp_path, desc, "5919 descriptors but 5920 keypoints")


def test_every_stage_reads_feature_files_through_one_reader(bad_map, tmp_path):
    """graph, sparsify and localize read feature files with kapture_io.read_image_features: a
    truncated descriptor file gives each the same error naming it, and no output."""
    import kapture.io.csv as kcsv

    from dglmapsparse import kapture_io, localize, sparsify
    from dglmapsparse.io_utils import InputError

    desc = bad_map / "reconstruction" / "descriptors" / "SIFT" / "01.jpg.desc"
    desc.write_bytes(desc.read_bytes()[:-128])
    problem = "5919 descriptors but 5920 keypoints"
    expect_error(bad_map, tmp_path, desc, problem)
    kd = kcsv.kapture_from_dir(str(bad_map))
    n_points = len(kd.points3d)
    sel = sparsify.write_selection(tmp_path / "sel.json", sparsify.Selection(np.arange(n_points), "random", n_points))
    with pytest.raises(InputError, match=problem) as e:
        sparsify.main(bad_map, sel, tmp_path / "sparse")
    assert e.value.path == str(desc) and not (tmp_path / "sparse").exists()
    m = localize.read_map(bad_map)
    with pytest.raises(InputError, match=problem) as e:
        localize.inputs._read_map_features(m, [m.names.index("01.jpg")])
    assert e.value.path == str(desc)
    sift = bad_map / "reconstruction"
    kps, descs = kapture_io.read_image_features(
        sift / "keypoints" / "SIFT" / "02.jpg.kpt", sift / "descriptors" / "SIFT" / "02.jpg.desc",
        kd.keypoints["SIFT"], kd.descriptors["SIFT"], "02.jpg",
    )  # fmt: skip
    assert len(kps) == len(descs) > 0 and descs.shape[1] == 128
    with pytest.raises(InputError, match="missing: the keypoints of image 'x.jpg'"):
        kapture_io.read_image_features(tmp_path / "x.kpt", desc, kd.keypoints["SIFT"], kd.descriptors["SIFT"], "x.jpg")


def test_valid_kaptures_pass_every_check(bad_map, synth_tiny, localized_queries, tmp_path):
    """The checks refuse only damage: the undamaged bases of CASES go through every entry point,
    with nothing on stderr."""
    from dglmapsparse import sparsify

    s = synth_tiny / "slice0"
    n = n_points(bad_map)
    selection = sparsify.write_selection(tmp_path / "sel.json", sparsify.Selection(np.arange(n), "all", n, None, n))
    localizer_args = ["--map", s / "map", "--query", s / "query", "--pairs", s / "pairs_query_map.txt"]
    for argv in (
        ["graph", "--map", bad_map],
        ["sparsify", "--map", bad_map, "--select", selection],
        ["localize", *localizer_args, "--query-sensors", "cam1"],
        ["evaluate", *localizer_args, "--query-sensors", "cam1"],
        ["graph", "--map", s / "map", "--queries", localized_queries],
    ):
        out = tmp_path / f"out{len(list(tmp_path.iterdir()))}"
        assert run_in_process(*argv, "--out", out) == (0, []), argv
        assert out.is_dir()


def test_bad_graph_folder(tmp_path):
    result = run_cli("sample", "--graph", tmp_path, "--image", "0")
    assert result.returncode == 2 and str(tmp_path) in result.stderr and "not a graph folder" in result.stderr


def test_every_subcommand_has_help():
    from dglmapsparse.cli import COMMANDS

    for name in COMMANDS:
        result = run_cli(name, "--help")
        assert result.returncode == 0 and "usage: dglmapsparse " + name in result.stdout


def test_output_folder_of_someone_else_is_never_replaced(maupertuis, tmp_path):
    out = tmp_path / "precious"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    result = run_cli("graph", "--map", maupertuis, "--out", out)
    assert result.returncode == 2 and "was not written by dglmapsparse" in result.stderr
    assert (out / "thesis.tex").read_text() == "years of work"
    # our own output is replaced on a rerun
    assert run_cli("graph", "--map", maupertuis, "--out", tmp_path / "g").returncode == 0
    assert run_cli("graph", "--map", maupertuis, "--out", tmp_path / "g").returncode == 0
