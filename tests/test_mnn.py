"""Exact mutual nearest neighbours (localize.mnn): the same matches as the batched float32 reference
on the synthetic worlds, exact decisions on ties and near ties, every precision the same matches,
the fast localizer's results the same on 1 and 2 workers, and on a GPU where there is one."""

from fractions import Fraction

import numpy as np
import pytest
import torch

from dglmapsparse import localize
from dglmapsparse.localize import LocalizeConfig, mnn, rounding
from dglmapsparse.pairs import read_pairs


def world_inputs(world):
    for sl in sorted(p for p in world.iterdir() if (p / "map").is_dir()):
        m = localize.read_map(sl / "map")
        q = localize.read_queries(sl / "query", m.feature_types)
        yield sl.name, localize.matching_inputs(m, q, read_pairs(sl / "pairs_query_map.txt", q.names, m.names))


def args(x):
    return x.q_desc, x.q_start, x.m_desc, x.m_start, x.pair_q, x.pair_m_local


def reference(q_desc, q_start, m_desc, m_start, pair_q, pair_m, max_scores=2**25):
    """The batched float32 reference, on the pairs with keypoints on both sides, sorted."""
    ok = np.flatnonzero((np.diff(q_start)[pair_q] > 0) & (np.diff(m_start)[pair_m] > 0))
    ref = localize.reference_mutual_matches(q_desc, q_start, m_desc, m_start, pair_q[ok], pair_m[ok], max_scores)
    ref[:, 0] = ok[ref[:, 0]]
    return ref[np.lexsort((ref[:, 1], ref[:, 0]))]


def brute_force(q_desc, q_start, m_desc, m_start, pair_q, pair_m, exact=False):
    """Mutual nearest neighbours from float64 products (exact for the small dyadic values used
    here), or from Fractions; ties to the lowest index."""
    out = []
    for p, (i, j) in enumerate(zip(pair_q, pair_m)):
        q, m = q_desc[q_start[i] : q_start[i + 1]], m_desc[m_start[j] : m_start[j + 1]]
        if not len(q) or not len(m):
            continue
        if exact:
            s = [[sum(Fraction(float(a)) * Fraction(float(b)) for a, b in zip(x, y)) for y in m] for x in q]
            row = [r.index(max(r)) for r in s]
            col = [[s[k][c] for k in range(len(q))] for c in range(len(m))]
            col = [c.index(max(c)) for c in col]
        else:
            s = q.astype(np.float64) @ m.astype(np.float64).T
            row, col = s.argmax(1), s.argmax(0)
        out += [(p, k, m_start[j] + row[k]) for k in range(len(q)) if col[row[k]] == k]
    return np.array(sorted(out), dtype=np.int64).reshape(-1, 3)


def problem(rng, q_sizes, m_sizes, dim=16, quantum=None, pairs_per_query=3):
    def draw(n):
        x = rng.normal(size=(n, dim))
        return (np.round(x / quantum) * quantum if quantum else x).astype(np.float32)

    q, m = [draw(n) for n in q_sizes], [draw(n) for n in m_sizes]
    pair_q, pair_m = [], []
    for i in range(len(q_sizes)):
        for j in rng.choice(len(m_sizes), size=min(pairs_per_query, len(m_sizes)), replace=False):
            pair_q.append(i), pair_m.append(j)
    return (np.concatenate(q), np.cumsum([0] + list(q_sizes)), np.concatenate(m), np.cumsum([0] + list(m_sizes)),
            np.array(pair_q), np.array(pair_m))  # fmt: skip


@pytest.mark.parametrize("world", ["synth_tiny", "synth_small"])
def test_matches_equal_the_float32_reference_on_the_synthetic_worlds(world, request):
    for name, x in world_inputs(request.getfixturevalue(world)):
        stats = mnn.MatchStats()
        got = localize.mutual_matches(*args(x), precision="float32", stats=stats)
        ref = reference(*args(x))
        assert len(ref) > 1000 and np.array_equal(got, ref), (world, name, len(got), len(ref))
        assert stats.pairs == len(x.pair_q) and stats.product_seconds > 0


@pytest.mark.parametrize("precision", ["bfloat16", "float16"])
def test_reduced_precisions_give_the_float32_matches(synth_tiny, precision):
    _, x = next(world_inputs(synth_tiny))
    stats = mnn.MatchStats()
    got = localize.mutual_matches(*args(x), precision=precision, stats=stats)
    assert np.array_equal(got, localize.mutual_matches(*args(x), precision="float32"))
    # their larger error bound sends many more rows to be decided again, in float64
    assert stats.precision == precision and stats.rechecked["float64"] > 1000


@pytest.mark.parametrize("precision", ["float32", "bfloat16", "float16"])
def test_exact_ties_go_to_the_lowest_index(precision):
    # quarter-integer descriptors: every product is exact in every type, and ties abound
    rng = np.random.default_rng(3)
    x = problem(rng, [30, 7, 1, 50], [40, 1, 12, 33], quantum=0.5)
    expected = brute_force(*x)
    assert len(expected) > 20
    assert np.array_equal(localize.mutual_matches(*x, precision=precision), expected)
    # torch's float32 max also takes the first index where the rounded values tie exactly
    assert np.array_equal(reference(*x), expected)


def test_near_ties_are_decided_in_exact_arithmetic():
    # map descriptors that differ by a few units in the last place: their similarities to a query
    # differ by far less than float32's rounding, so float32 alone cannot order them
    rng = np.random.default_rng(5)
    q = rng.normal(size=(6, 8)).astype(np.float32)
    m = np.repeat(q[:3], 3, axis=0)
    m = m + rng.integers(-3, 4, size=m.shape).astype(np.float32) * np.spacing(np.abs(m)).astype(np.float32)
    m = m.astype(np.float32)
    x = (q, np.array([0, 6]), m, np.array([0, 9]), np.array([0]), np.array([0]))
    stats = mnn.MatchStats()
    got = localize.mutual_matches(*x, precision="float32", stats=stats)
    assert np.array_equal(got, brute_force(*x, exact=True))
    assert stats.rechecked.get("float64", 0) > 0


def test_an_outlying_descriptor_does_not_send_its_pair_to_exact_arithmetic():
    # one map descriptor of norm ~1e16 (a damaged file's values, say) widens the pair's float32 bound
    # for every row; each float64 decision still uses its own entry's bound, so none needs Fractions
    rng = np.random.default_rng(13)
    q = rng.normal(size=(60, 32)).astype(np.float32)
    m = np.concatenate([q[:40] + 0.1 * rng.normal(size=(40, 32)), rng.normal(size=(20, 32))]).astype(np.float32)
    m[7] = -1e15 * np.sign(q.sum(axis=0))  # far below every row's best
    x = (q, np.array([0, 60]), m, np.array([0, 60]), np.array([0]), np.array([0]))
    stats = mnn.MatchStats()
    got = localize.mutual_matches(*x, precision="float32", stats=stats)
    assert np.array_equal(got, brute_force(*x)) and len(got) > 20
    assert stats.rechecked.get("float64", 0) > 0 and stats.rechecked.get("exact", 0) == 0


def test_a_descriptor_whose_float32_norm_overflows_is_matched_exactly():
    # a bit flip in a descriptor file's exponent (found by the fuzz test): values near 1e37-1e38,
    # finite, whose float32 norm overflows; the products still fit float32, the bounds are float64
    rng = np.random.default_rng(17)
    q = rng.normal(size=(40, 32)).astype(np.float32)
    m = (q + 0.1 * rng.normal(size=(40, 32))).astype(np.float32)
    m[3, :4] = np.float32(1.7e37) * np.sign(q[:, :4].sum(axis=0))  # first pair's best for many rows
    m[9, 0] = np.float32(-3e38)
    assert not np.isfinite(np.linalg.norm(m[3].astype(np.float32)) ** 2)
    x = (q, np.array([0, 40]), m, np.array([0, 40]), np.array([0]), np.array([0]))
    got = localize.mutual_matches(*x, precision="float32")
    assert np.array_equal(got, brute_force(*x)) and len(got) >= 5


def test_a_tie_float64_cannot_tell_is_decided_by_fractions():
    # 1 against 1 + 2^-80: equal in float32 and in float64, not exactly
    q = np.array([[1.0, 2.0**-40, 0.0, 0.0]], dtype=np.float32)
    m = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 2.0**-40, 0.0, 0.0]], dtype=np.float32)
    x = (q, np.array([0, 1]), m, np.array([0, 2]), np.array([0]), np.array([0]))
    stats = mnn.MatchStats()
    got = localize.mutual_matches(*x, precision="float32", stats=stats)
    assert got.tolist() == [[0, 0, 1]] == brute_force(*x, exact=True).tolist()
    assert stats.rechecked.get("exact", 0) > 0


def test_exact_ties_of_integer_descriptors_need_no_fractions():
    # byte-valued descriptors (as a uint8 feature file read as float): thousands of exact ties,
    # whose float64 dot products are exact, so they are compared as they are
    rng = np.random.default_rng(11)
    q = rng.integers(0, 4, size=(300, 128)).astype(np.float32)
    m = np.concatenate([q[:200], rng.integers(0, 4, size=(100, 128))]).astype(np.float32)
    m[:200] = m[rng.integers(0, 200, size=200)]  # repeated rows: ties within rows and columns
    x = (q, np.array([0, 300]), m, np.array([0, 300]), np.array([0]), np.array([0]))
    stats = mnn.MatchStats()
    got = localize.mutual_matches(*x, precision="float32", stats=stats)
    assert np.array_equal(got, brute_force(*x)) and len(got) > 50  # float64 is exact on these
    assert stats.rechecked.get("float64", 0) > 0 and stats.rechecked.get("exact", 0) == 0


def test_empty_and_single_keypoint_images_and_a_pair_larger_than_a_batch():
    rng = np.random.default_rng(7)
    x = problem(rng, [0, 1, 5, 300, 40], [1, 0, 250, 17, 3], dim=32, pairs_per_query=4)
    expected = reference(*x)
    for block in (16, 2**20):  # 16: every pair larger than a batch, alone; else small pairs batched
        stats = mnn.MatchStats()
        got = localize.mutual_matches(*x, precision="float32", block=block, stats=stats)
        assert np.array_equal(got, expected), block
        for precision in ("bfloat16", "float16"):
            assert np.array_equal(localize.mutual_matches(*x, precision=precision, block=block), expected)
    assert np.array_equal(expected, brute_force(*x))


def test_crowded_column_maxima_take_the_index_path():
    # map keypoints that are the same noisy copy of query keypoints: hundreds of column maxima
    # within the error bound of each other, which the sorted search would expand pairwise
    rng = np.random.default_rng(0)
    q = rng.normal(size=(400, 64)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    noise = rng.normal(size=(64,)).astype(np.float32)
    m = np.concatenate([q[:150] + 0.05 * noise / np.linalg.norm(noise), rng.normal(size=(100, 64))]).astype(np.float32)
    m /= np.linalg.norm(m, axis=1, keepdims=True)
    x = (q, np.array([0, 400]), m, np.array([0, 250]), np.array([0]), np.array([0]))
    stats = mnn.MatchStats()
    got = localize.mutual_matches(*x, precision="float32", stats=stats)
    assert stats.crowded == 1
    assert len(got) >= 150 and np.array_equal(got, reference(*x))


def test_auto_precision_times_a_reduced_type_where_the_cpu_has_units(synth_tiny, monkeypatch):
    _, x = next(world_inputs(synth_tiny))
    assert rounding.candidate_precisions("auto", "cpu") == ["float32"] + [
        p for p, flags in rounding.CPU_FLAGS.items() if set(flags) & rounding.cpu_flags()
    ]
    monkeypatch.setattr(rounding, "cpu_flags", lambda: {"avx512_bf16"})
    stats = mnn.MatchStats()
    got = localize.mutual_matches(*args(x), precision="auto", stats=stats)
    assert set(stats.calibration) == {"float32", "bfloat16"} and stats.precision in stats.calibration
    assert np.array_equal(got, reference(*args(x)))
    # the tiny world is fewer batches than two calibrations' worth: every batch was a calibration
    # batch, and the chosen precision's counts and times are the run's
    assert stats.product_seconds > 0 and stats.pass_seconds > 0 and stats.rechecked.get("float64", 0) > 0
    # products that leave their bound (here: bfloat16's columns reversed, as a faulty unit might) give
    # other matches than float32 on the calibration batches: an error, never a silent drop
    products = mnn._products

    def faulty(d, q_lo, q_hi, m_lo, m_hi, precision, buf):
        out = products(d, q_lo, q_hi, m_lo, m_hi, precision, buf)
        return out.copy_(out.flip(-1)) if precision == "bfloat16" else out

    monkeypatch.setattr(mnn, "_products", faulty)
    with pytest.raises(mnn.CertificateFailed, match="bfloat16 products on cpu gave other matches than float32"):
        localize.mutual_matches(*args(x), precision="auto")


def test_products_of_subnormal_size_are_matched_exactly():
    """float32 products below its normal range lose their relative precision: the bound's absolute
    term sends such rows to float64 (here row 0's products round up to twice row 1's)."""
    q = np.array([[2.0**-75, 2.0**-75]], np.float32)
    m = np.array([[0.6 * 2.0**-74, 0.6 * 2.0**-74], [1.4 * 2.0**-74, 0]], np.float32)
    assert (q @ m.T)[0, 0] > (q @ m.T)[0, 1]  # float32's own products disagree with the exact ones
    for precision in ("float32", "bfloat16", "float16"):
        got = localize.mutual_matches(q, np.array([0, 1]), m, np.array([0, 2]), [0], [0], precision=precision)
        assert got.tolist() == [[0, 0, 1]], precision
    assert rounding.error_bound("float32", 128)[1] > 0 and rounding.error_bound("float64", 128)[1] > 0


def test_cuda_flags_are_off_while_matching_and_restored_after():
    matmul = torch.backends.cuda.matmul
    saved = {name: getattr(matmul, name) for name in mnn.CUDA_FLAGS}
    try:
        for name in mnn.CUDA_FLAGS:
            setattr(matmul, name, True)
        with pytest.raises(ZeroDivisionError):
            with mnn.exact_cuda_products("cuda"):
                assert not any(getattr(matmul, name) for name in mnn.CUDA_FLAGS)
                1 / 0
        assert all(getattr(matmul, name) for name in mnn.CUDA_FLAGS)  # restored, also after an error
        with mnn.exact_cuda_products("cpu"):  # nothing to do off CUDA
            assert all(getattr(matmul, name) for name in mnn.CUDA_FLAGS)
    finally:
        for name, value in saved.items():
            setattr(matmul, name, value)


@pytest.mark.parametrize("ransac", ["pycolmap", "poselib"])
def test_one_and_two_workers_localize_identically(synth_tiny, ransac):
    s = synth_tiny / "slice0"
    runs = [
        localize.localize(s / "map", s / "query", s / "pairs_query_map.txt", conf=LocalizeConfig(ransac=ransac,
                          workers=workers), sensors=["cam1"])[0]  # fmt: skip
        for workers in (1, 2)
    ]
    one, two = runs
    assert one.info["workers"] == 1 and two.info["workers"] == 2
    assert len(one.poses) > 0.8 * len(one.names) and one.poses.keys() == two.poses.keys()
    for name in one.poses:
        assert np.array_equal(one.poses[name].r_raw, two.poses[name].r_raw), name
        assert np.array_equal(one.poses[name].t_raw, two.poses[name].t_raw), name
    assert one.n_matches == two.n_matches and one.n_inliers == two.n_inliers
    for key in ("query", "keypoint", "point"):
        assert np.array_equal(one.inliers[key], two.inliers[key])


def test_bad_workers_and_device_are_refused(synth_tiny, tmp_path):
    from conftest import run_cli

    s = synth_tiny / "slice0"
    base = ["localize", "--map", str(s / "map"), "--query", str(s / "query"), "--pairs",
            str(s / "pairs_query_map.txt"), "--out", str(tmp_path / "out")]  # fmt: skip
    bad = [["--workers", "-1"], ["--device", "tpu"]]
    if not torch.cuda.is_available():
        bad.append(["--device", "cuda"])
    for extra in bad:
        r = run_cli(*base, *extra)
        assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1, (extra, r.stderr)
        assert extra[1] in r.stderr and not (tmp_path / "out").exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_and_scores_equal_the_cpus(synth_tiny):
    from dglmapsparse import graph, kapture_io, model, schema

    _, x = next(world_inputs(synth_tiny))
    matmul = torch.backends.cuda.matmul
    before = {name: getattr(matmul, name) for name in mnn.CUDA_FLAGS}
    for precision in ("float32", "auto", "bfloat16", "float16"):
        got = localize.mutual_matches(*args(x), precision=precision, device="cuda")
        assert np.array_equal(got, localize.mutual_matches(*args(x), precision="float32")), precision
        assert {name: getattr(matmul, name) for name in mnn.CUDA_FLAGS} == before  # restored
    g, _, _ = graph.build_graph(kapture_io.load_map(synth_tiny / "slice0" / "map"))
    inputs = schema.scoring_inputs(g)
    net = model.build(inputs["desc_sum"].shape[1], model.ModelConfig(), 0)
    cpu = model.score_points(net, inputs["desc_sum"], inputs["knn"])
    cuda = model.score_points(net, inputs["desc_sum"], inputs["knn"], device="cuda")
    assert torch.allclose(torch.as_tensor(cpu), torch.as_tensor(cuda).cpu(), atol=1e-5)
