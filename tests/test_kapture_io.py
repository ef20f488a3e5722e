"""kapture_io's vectorized observations reader against kapture's own reader: the same arrays on
every sample and synthetic map, on awkward but valid files, and the same errors on bad ones.

The expected arrays come from kapture.io.csv.observations_from_file, flattened here in the
dict's order and sorted with np.lexsort, independently of kapture_io's own kapture path
(read_observations(..., reader="kapture")), whose errors the fast reader must repeat word for word.
"""

import kapture
import kapture.io.csv as kcsv
import numpy as np
import pytest

from dglmapsparse import kapture_io
from dglmapsparse.io_utils import InputError
from dglmapsparse.kapture_io import observations_text
from dglmapsparse.kapture_io.features import _all_finite

NAMES = ["a.jpg", "b.jpg", "my image.jpg", "café.jpg", "seven_7", "eight__8", "nine___9", "x" * 16, "y" * 17]


def kapture_arrays(kapture_dir, keypoints_type, names):
    """(point, image, keypoint) as read_observations returns them, through kapture's reader."""
    observations = kcsv.observations_from_file(str(kapture_dir / "reconstruction" / "observations.txt"))
    index = {n: i for i, n in enumerate(names)}
    rows = [(p, index[n], k) for p in observations for n, k in observations[p].get(keypoints_type, [])]
    point, image, keypoint = np.array(rows, dtype=np.int64).reshape(-1, 3).T
    order = np.lexsort((keypoint, image))
    return point[order], image[order], keypoint[order]


def assert_arrays_equal(got, expected):
    assert len(got) == len(expected) == 3
    for g, e in zip(got, expected):
        assert g.dtype == np.int64
        np.testing.assert_array_equal(g, e)


def write_observations(folder, content):
    """A kapture folder holding only reconstruction/observations.txt (str written as UTF-8, or bytes)."""
    obs_file = folder / "reconstruction" / "observations.txt"
    obs_file.parent.mkdir(parents=True, exist_ok=True)
    obs_file.write_bytes(content.encode("utf-8") if isinstance(content, str) else content)
    return folder


def read_fast(folder, keypoints_type="SIFT", names=NAMES):
    """True if the fast reader reads the file itself (or raises its own error), False if it hands
    the file to kapture's reader: the tests check both kinds are the ones meant."""
    try:
        return observations_text.read(folder / "reconstruction" / "observations.txt", keypoints_type, names)
    except InputError:
        return True


def both_readers(folder, keypoints_type="SIFT", names=NAMES, n_points=100):
    """What each reader returns, arrays or the error message."""
    out = []
    for reader in ("fast", "kapture"):
        try:
            out.append(kapture_io.read_observations(folder, keypoints_type, names, n_points, reader=reader))
        except InputError as e:
            out.append(str(e))
    return out


@pytest.fixture(params=[None, 40], ids=["4MB-chunks", "40B-chunks"])
def chunk_bytes(request, monkeypatch):
    """The file parsed in one chunk, and in a chunk every line or two (the chunk joins)."""
    if request.param:
        monkeypatch.setattr(observations_text, "CHUNK_BYTES", request.param)
    return request.param


@pytest.fixture(params=["maupertuis", "vg_map", "synth_map"])
def sample_map(request, tmp_path_factory):
    if request.param == "synth_map":
        return request.getfixturevalue("synth_tiny") / "slice0" / "map"
    return request.getfixturevalue(request.param)


def test_sample_maps_give_kapture_arrays(sample_map, chunk_bytes):
    kd = kapture_io.read_kapture(sample_map)
    names = kapture_io.image_set(kd, sample_map).names
    keypoints_type, _ = kapture_io.feature_types(kd, sample_map, None)
    expected = kapture_arrays(sample_map, keypoints_type, names)
    assert len(expected[0]) > 1000
    assert read_fast(sample_map, keypoints_type, names) is not None
    assert_arrays_equal(kapture_io.read_observations(sample_map, keypoints_type, names, len(kd.points3d)), expected)
    kapture_path = kapture_io.read_observations(sample_map, keypoints_type, names, len(kd.points3d), reader="kapture")
    assert_arrays_equal(kapture_path, expected)


def test_camera_centers_are_kaptures_inverse_bit_for_bit(sample_map):
    kd = kapture_io.read_kapture(sample_map)
    trajectories = kd.trajectories
    if kd.rigs:
        trajectories = kapture.rigs_remove(trajectories, kd.rigs)
    records = sorted(kapture.flatten(kd.records_camera), key=lambda r: r[2])
    expected = [trajectories[ts, s].inverse().t.ravel() if (ts, s) in trajectories else [np.nan] * 3
                for ts, s, _ in records]  # fmt: skip
    np.testing.assert_array_equal(kapture_io.image_set(kd, sample_map).center, np.array(expected))


VALID = {
    "comments, blank lines, extra whitespace": (
        "# kapture format: 1.1\n# point3d_id, keypoints_type, [image_path, feature_id]*\n\n"
        "0, SIFT, a.jpg, 5, b.jpg, 7\n   \t\n# a comment, with, commas, 9\n"
        "1 ,SIFT,b.jpg,3   ,  a.jpg ,\t9\t\n2,\x0b SIFT \x0c,\x1cb.jpg\x1f, 4\n#\n  \n"
    ),
    "names with spaces and non-ASCII": "3, SIFT, my image.jpg, 1, café.jpg, 2\n4, SIFT,  my image.jpg ,3\n",
    "names across 8-byte words": "".join(f"{i}, SIFT, {n}, {i}\n" for i, n in enumerate(NAMES)),
    "another keypoint type": "0, ORB, a.jpg, 1\n1, SIFT, a.jpg, 2\n0, SIFT, b.jpg, 3\n2, ORB, b.jpg, 4, nope, 5\n",
    # kapture's dict keeps points in order of their first line with a pair, of any type: point 7
    # comes before point 4, whose line is first; ties on (image, keypoint) keep that order
    "points out of order": "7, ORB, a.jpg, 1\n4, SIFT, a.jpg, 1, b.jpg, 2\n7, SIFT, a.jpg, 1\n3, SIFT, b.jpg, 2\n",
    # a line without a pair does not enter the dict (point 8 comes after point 3)
    "lines without pairs": "8, SIFT\n8, SIFT, a.jpg\n3, SIFT, a.jpg, 2\n8, SIFT, a.jpg, 2, b.jpg\n",
    "unpaired last field, any text": "5, SIFT, a.jpg, 1, not an image\n6, SIFT, b.jpg, 1, \n7, SIFT, b.jpg\n",
    "signs and leading zeros": "+3, SIFT, a.jpg, 007\n-0, SIFT, b.jpg, +1\n000000000000000012, SIFT, a.jpg, 0\n",
    "CRLF": "# header\r\n0, SIFT, a.jpg, 1\r\n1, SIFT, b.jpg, 2\r\n",
    "CR": "# header\r0, SIFT, a.jpg, 1\r1, SIFT, b.jpg, 2\r",
    "CR inside a line": "0, SIFT, a.jpg, 1, b.jpg\r2, 5\n",
    "no newline at the end": "0, SIFT, a.jpg, 1\n1, SIFT, b.jpg, 2",
    "one line": "99, SIFT, y" + "y" * 16 + ", 12345678901",
}
# forms only kapture's reader handles (the fast reader hands them over): still the same arrays
KAPTURE_ONLY = {
    "underscores in an id": "1_0, SIFT, a.jpg, 1\n",
    "non-ASCII digits": "\u0663, SIFT, a.jpg, \uff11\n",
    "non-ASCII whitespace": "3,\u00a0SIFT, a.jpg\u2003, 1\n",
    "a 19-digit keypoint id": "3, SIFT, a.jpg, 0000000000000000001\n",
}


@pytest.mark.parametrize("content", [*VALID.values(), *KAPTURE_ONLY.values()], ids=[*VALID, *KAPTURE_ONLY])
def test_awkward_but_valid_files(tmp_path, content, chunk_bytes):
    folder = write_observations(tmp_path, content)
    assert (read_fast(folder) is not None) == (content in VALID.values())
    expected = kapture_arrays(folder, "SIFT", NAMES)
    fast, kapture_path = both_readers(folder)
    assert_arrays_equal(fast, expected)
    assert_arrays_equal(kapture_path, expected)


BAD = {
    "non-integer point id": ("0, SIFT, a.jpg, 1\nx, SIFT, a.jpg, 2\n", "kapture could not read it: ValueError"),
    "non-integer keypoint id": ("0, SIFT, a.jpg, 1.5\n", "kapture could not read it: ValueError"),
    "bad id of another type": ("0, SIFT, a.jpg, 1\n1, ORB, a.jpg, x\n", "kapture could not read it: ValueError"),
    "empty keypoint id": ("0, SIFT, a.jpg, \n", "kapture could not read it: ValueError"),
    "one field": ("0, SIFT, a.jpg, 1\n17\n", "kapture could not read it: ValueError"),
    "indented comment": ("0, SIFT, a.jpg, 1\n # not a comment\n", "kapture could not read it: ValueError"),
    "not UTF-8": (b"0, SIFT, \xff.jpg, 1\n", "kapture could not read it: UnicodeDecodeError"),
    "unknown image": ("0, SIFT, a.jpg, 1\n1, SIFT, nope.jpg, 2\n", "point 1 is observed in image 'nope.jpg', which"),
    "unknown image, first in kapture's order": (
        "7, ORB, a.jpg, 1\n4, SIFT, bad1.jpg, 1\n7, SIFT, bad2.jpg, 1\n",
        "point 7 is observed in image 'bad2.jpg'",
    ),
    "a name longer than every image's": ("0, SIFT, " + "x" * 24 + ", 1\n", "which is not in records_camera.txt"),
    "a known name's prefix": ("0, SIFT, a.jp, 1\n", "'a.jp', which is not in records_camera.txt"),
    "point id out of range": ("0, SIFT, a.jpg, 1\n100, SIFT, a.jpg, 2\n", "point id 100 does not exist"),
    "negative point id": ("-1, SIFT, a.jpg, 1\n", "point id -1 does not exist"),
    "no observations of the type": ("0, ORB, a.jpg, 1\n", "no observations of keypoint type 'SIFT'"),
    "only comments": ("# kapture format: 1.1\n\n", "no observations of keypoint type 'SIFT'"),
    "empty": ("", "no observations of keypoint type 'SIFT'"),
}


@pytest.mark.parametrize("content, problem", BAD.values(), ids=BAD.keys())
def test_bad_files_give_kaptures_error(tmp_path, content, problem, chunk_bytes):
    folder = write_observations(tmp_path, content)
    fast, kapture_path = both_readers(folder)
    assert isinstance(fast, str), fast
    assert fast == kapture_path
    obs_file = folder / "reconstruction" / "observations.txt"
    assert fast.startswith(f"{obs_file}: ") and problem in fast
    assert (read_fast(folder) is None) == ("kapture could not read it" in problem)


def test_missing_or_unreadable_file(tmp_path):
    assert both_readers(tmp_path) == [f"{tmp_path / 'reconstruction' / 'observations.txt'}: missing: the kapture "
                                      "has no observations"] * 2  # fmt: skip
    (tmp_path / "reconstruction" / "observations.txt").mkdir(parents=True)
    assert both_readers(tmp_path)[0] == both_readers(tmp_path)[1] and "missing" in both_readers(tmp_path)[0]
    with pytest.raises(ValueError, match="reader must be"):
        kapture_io.read_observations(tmp_path, "SIFT", NAMES, 100, reader="pandas")


def random_file(rng, names, n_lines):
    """A valid observations file with kapture's freedoms drawn at random."""
    space = [" ", "", "  ", "\t", " \x0b"]
    lines = ["# kapture format: 1.1"]
    for _ in range(n_lines):
        roll = rng.random()
        if roll < 0.05:
            lines.append(rng.choice(["", "   ", "# a comment, 1, 2", "#"]))
            continue
        fields = [str(rng.integers(0, 60)), rng.choice(["SIFT", "SIFT", "ORB"])]
        for _ in range(rng.integers(0, 6)):
            fields += [rng.choice(names), str(rng.integers(0, 3000))]
        if rng.random() < 0.1:
            fields.append(rng.choice(names + ["unpaired"]))
        lines.append(",".join(rng.choice(space) + f + rng.choice(space) for f in fields))
    return rng.choice(["\n", "\r\n"]).join(lines) + rng.choice(["\n", ""])


@pytest.mark.parametrize("seed", range(20))
def test_random_files(tmp_path, seed, chunk_bytes):
    rng = np.random.default_rng(seed)
    folder = write_observations(tmp_path, random_file(rng, NAMES, int(rng.integers(1, 200))))
    assert read_fast(folder) is not None
    fast, kapture_path = both_readers(folder)
    if isinstance(kapture_path, str):  # a file without any SIFT observation
        assert fast == kapture_path and "no observations" in fast
    else:
        assert_arrays_equal(fast, kapture_arrays(folder, "SIFT", NAMES))
        assert_arrays_equal(kapture_path, fast)


def test_all_finite():
    assert _all_finite(np.full((4, 3), 3e38, dtype=np.float32))  # the sum overflows
    for bad in (np.inf, -np.inf, np.nan):
        a = np.ones((4, 3), dtype=np.float32)
        a[2, 1] = bad
        assert not _all_finite(a)


def test_numpy_huge_pages_setting_is_restored(tmp_path):
    set_hugepage = np.core.multiarray._set_madvise_hugepage
    folder = write_observations(tmp_path, "0, SIFT, a.jpg, 1\n")
    for setting in (True, False):
        previous = set_hugepage(setting)
        try:
            kapture_io.read_observations(folder, "SIFT", NAMES, 100)
            assert set_hugepage(setting) is setting
        finally:
            set_hugepage(previous)
