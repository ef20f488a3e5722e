"""World version 4's query side (``synth.Weather``) and depth-dependent map error: each knob does
what it says, a world without them is version 3's, and ``calibrate.py`` builds its table."""

import json
import subprocess
import sys
from dataclasses import asdict

import numpy as np
import pytest
from conftest import ROOT, run_cli
from scipy.spatial import cKDTree

from dglmapsparse import evaluate, sparsify, synth
from dglmapsparse.io_utils import InputError

sys.path.insert(0, str(ROOT / "experiments"))

N_MAP = 6  # map sessions of every preset: query session k is session N_MAP + k


def world(overrides, seed=5):
    conf = synth.world_config("tiny", overrides)
    return conf, synth.make_world(conf, np.random.default_rng([seed, 0]))


def query_cosines(conf, w, session, seed=5):
    """Cosine of every point's observation in ``session`` with its observation in map session 0."""
    ids = np.arange(len(w.xyz))
    textures = synth.foliage_textures(w, conf, seed)
    look = [synth.observed_descriptors(w, ids, s, textures, conf, np.random.default_rng([s]),
                                       synth.weather_change(w, conf, seed, s)) for s in (0, session)]  # fmt: skip
    return (look[0] * look[1]).sum(1)


def test_weather_changes_every_class_by_session_and_class():
    change = [0.0, 0.5, 1.5, 0.0, 0.0, 0.0]
    conf, w = world({"weather": {"change": change, "class_change": {"facade": 0.5, "ground": 1.0}}})
    calm, mild, harsh = (query_cosines(conf, w, N_MAP + k) for k in (0, 1, 2))
    facade, ground = w.cls == synth.FACADE, w.cls == synth.GROUND
    # a calm query session looks as version 3's: descriptor noise only
    assert calm[facade].mean() > 0.9 and synth.weather_change(w, conf, 5, N_MAP) is None
    # every class changes, more in a harsher session, facades less than the ground
    for cls in (facade, ground, w.cls == synth.POLE):
        assert calm[cls].mean() > mild[cls].mean() > harsh[cls].mean()
    assert mild[facade].mean() > mild[ground].mean() and harsh[facade].mean() < 0.9
    # the change is the point's, for the whole session: two observations in it agree closely
    textures = synth.foliage_textures(w, conf, 5)
    again = [synth.observed_descriptors(w, np.arange(len(w.xyz)), N_MAP + 2, textures, conf, np.random.default_rng([r]),
                                        synth.weather_change(w, conf, 5, N_MAP + 2)) for r in (1, 2)]  # fmt: skip
    assert (again[0] * again[1]).sum(1)[facade].mean() > 0.9
    assert synth.weather_change(w, conf, 5, 0) is None  # map sessions keep the map's appearance


def test_image_share_draws_part_of_the_weather_per_image():
    """With ``image_share`` the change's norm is kept (the cosine to the map as without it), but two
    images of one session no longer share it: their observations of a point agree less."""
    change = [0.0, 0.0, 1.2, 0.0, 0.0, 0.0]
    s = N_MAP + 2
    ids = None

    def looks(share):
        conf, w = world({"weather": {"change": change, "image_share": share}})
        nonlocal ids
        ids = np.flatnonzero(w.cls == synth.FACADE)
        textures = synth.foliage_textures(w, conf, 5)
        session = synth.weather_change(w, conf, 5, s)
        return [synth.observed_descriptors(w, ids, s, textures, conf, np.random.default_rng([f]), session, None,
                                           synth.image_weather(w, ids, conf, 5, s, f)) for f in (1, 2)] + [
            synth.observed_descriptors(w, ids, 0, textures, conf, np.random.default_rng([9]))]  # fmt: skip

    (a0, b0, m0), (a1, b1, m1), (ah, bh, mh) = looks(0.0), looks(1.0), looks(0.5)
    to_map = [(a * m).sum(1).mean() for a, m in ((a0, m0), (ah, mh), (a1, m1))]
    assert max(to_map) - min(to_map) < 0.02, to_map
    within = [(a * b).sum(1).mean() for a, b in ((a0, b0), (ah, bh), (a1, b1))]
    assert within[0] > within[1] + 0.05 > within[2] + 0.1, within
    conf, w = world({"weather": {"change": change}})
    assert synth.image_weather(w, ids, conf, 5, s, 1) is None  # image_share 0: version 3's files
    assert synth.image_weather(w, ids, conf, 5, 0, 1) is None  # no map session has weather


def test_descriptors_turn_with_the_viewing_direction():
    """Two views of a point match less well the further apart they are taken; without
    view_change the viewpoint does not matter (version 3)."""
    conf, w = world({"view_change": 1.0, "view_scale_deg": 15.0})
    ids = np.flatnonzero(w.cls == synth.FACADE)
    textures = synth.foliage_textures(w, conf, 5)
    x = w.xyz[ids, 0].mean()

    def seen(conf, w, dx, r):
        return synth.observed_descriptors(w, ids, 0, textures, conf, np.random.default_rng(r), None,
                                          np.array([x + dx, 0.0, 1.6]))  # fmt: skip

    cos = [(seen(conf, w, 0, 1) * seen(conf, w, dx, 2)).sum(1).mean() for dx in (0, 2, 4, 8)]
    assert cos[0] > 0.9 and cos[0] > cos[1] > cos[2] > cos[3] and cos[3] < 0.5, cos
    still, w0 = world({})
    assert w0.view_words is None
    same = [(seen(still, w0, 0, 1) * seen(still, w0, dx, 2)).sum(1).mean() for dx in (0, 8)]
    assert abs(same[0] - same[1]) < 0.01, same


def test_repeated_facades_alias_one_period_apart():
    """Copies of a motif point lie whole periods apart along the street, at one height and side,
    and look nearly alike; facade points outside motifs, and other classes, keep their own looks."""
    from dglmapsparse.synth import street

    dense = {"facade_density": 20.0, "street_length": 30.0}
    conf, w = world({**dense, "facade_repeat": 0.5, "facade_period": 3.0})
    motif = w.motif
    assert (motif[w.cls != synth.FACADE] == -1).all() and 0.4 < (motif[w.cls == synth.FACADE] >= 0).mean() < 0.6
    ids, groups = np.unique(motif[motif >= 0], return_counts=True)
    copies = np.flatnonzero(motif == ids[np.argmax(groups)])
    assert len(copies) >= 3 and np.ptp(w.xyz[copies, 0]) > 3.0  # in more than one period
    phase = np.mod(w.xyz[copies, 0], 3.0)
    assert np.ptp(phase) < street.REPEAT_CELL + 1e-9 and np.ptp(w.xyz[copies, 2]) < street.REPEAT_CELL + 1e-9
    facade = np.flatnonzero(w.cls == synth.FACADE)
    unrelated = (w.base[facade[:500]] * w.base[facade[500:1000]]).sum(1).mean()
    alike = [w.base[c[0]] @ w.base[c[1]] for c in (np.flatnonzero(motif == m) for m in ids[groups >= 2][:200])]
    assert unrelated < 0.5 and np.mean(alike) > 0.85, (unrelated, np.mean(alike))
    assert world(dense)[1].motif is None


def detections(conf, w, session, frames=6):
    tree, rng, total = cKDTree(w.xyz), np.random.default_rng(1), 0
    for centre, R, _ in synth.session_cameras(conf, np.random.default_rng(2))[:frames]:
        total += len(synth.detect(w, tree, conf, centre, R, session, rng)[0])
    return total


def test_repeatability_scales_query_detections_only():
    base_conf, base = world({})
    conf, w = world({"weather": {"repeatability": [1.0, 0.5, 1.0, 1.0, 1.0, 1.0]}})
    # summer map session 0 and query session 1 (autumn) of each; session 7 at half the rate
    assert detections(conf, w, 0) == detections(base_conf, base, 0)
    assert detections(conf, w, N_MAP) == detections(base_conf, base, N_MAP)
    ratio = detections(conf, w, N_MAP + 1) / detections(base_conf, base, N_MAP + 1)
    assert 0.4 < ratio < 0.65, ratio


def test_saliency_change_decorrelates_the_query_sessions_saliency():
    assert world({})[1].query_saliency is None
    _, w = world({"weather": {"saliency_change": 0.5}})
    assert w.query_saliency.shape == (len(w.xyz), 6)
    stable = w.cls == synth.FACADE
    corr = [np.corrcoef(w.saliency[stable], w.query_saliency[stable, k])[0, 1] for k in range(6)]
    between = np.corrcoef(w.query_saliency[stable, 0], w.query_saliency[stable, 1])[0, 1]
    # half the saliency drawn anew: correlation 1/sqrt(2) with the map's, 1/2 between two sessions
    assert all(0.6 < c < 0.8 for c in corr) and between < 0.6, (corr, between)
    for c in range(len(synth.CLASSES)):  # still relative to the class's mean
        assert w.query_saliency[w.cls == c].mean() == pytest.approx(1.0, abs=0.1)
    # the world itself is version 3's: the extra draws come after everything else
    _, base = world({})
    assert np.array_equal(base.base, w.base) and np.array_equal(base.saliency, w.saliency)


def test_saliency_patches_make_neighbours_alike_and_keep_each_class_beta():
    """saliency_patch / saliency_patch_share: neighbouring points share their saliency (a textured
    panel is salient as a whole), points far apart do not, and every class keeps its Beta."""
    more = {"facade_density": 6.0}  # enough facade points for the correlations
    _, base = world(more)
    conf, w = world({"saliency_patch": 2.0, "saliency_patch_share": 0.8, **more})
    assert np.array_equal(base.base, w.base) and np.array_equal(base.cls, w.cls)  # drawn last
    tree = cKDTree(w.xyz)
    probe = np.flatnonzero(w.cls == synth.FACADE)
    _, near = tree.query(w.xyz[probe], k=2)  # each facade point's nearest other point (a few dm away)
    keep = w.cls[near[:, 1]] == synth.FACADE
    far = np.random.default_rng(0).permutation(probe)
    for s, expect in ((base.saliency, (-0.1, 0.1)), (w.saliency, (0.5, 1.0))):
        rank = np.argsort(np.argsort(s))  # Spearman: the Beta's skew does not matter
        r = np.corrcoef(rank[probe[keep]], rank[near[keep, 1]])[0, 1]
        assert expect[0] < r < expect[1], r
        assert abs(np.corrcoef(rank[probe], rank[far])[0, 1]) < 0.1
    # the class's Beta, relative to its mean, is kept where the class spans many patches (a street's
    # few poles and cars sample the field at few places, so their mean moves from world to world)
    for name in ("facade", "foliage", "ground"):
        a, b = conf.saliency[name]
        pick = w.cls == synth.CLASSES.index(name)
        assert w.saliency[pick].mean() == pytest.approx(1.0, abs=0.1), name
        sd = np.sqrt(a * b / ((a + b) ** 2 * (a + b + 1))) * (a + b) / a
        assert w.saliency[pick].std() == pytest.approx(sd, rel=0.15), name


def test_inlier_spread_is_the_narrowest_extent():
    """analysis.py --recovered's spread: points on one line (a pole) have none, however long the
    line; a square of side a has a / sqrt(12) in every direction."""
    import analysis

    line = np.c_[np.linspace(0, 400, 20), np.linspace(100, 300, 20)]
    assert analysis.narrowest_sd(line) < 1e-6
    grid = np.stack(np.meshgrid(np.linspace(0, 120, 61), np.linspace(0, 120, 61)), -1).reshape(-1, 2)
    assert analysis.narrowest_sd(grid) == pytest.approx(120 / np.sqrt(12), rel=0.05)
    assert analysis.narrowest_sd(grid * [1, 0.25]) == pytest.approx(30 / np.sqrt(12), rel=0.05)


def test_foliage_saliency_spread_gives_leaves_long_tracks_too(tmp_path):
    """``saliency.foliage`` Beta(a, a): the spread of a leaf's repeatability around its class's mean
    (sd 1/sqrt(2a + 1)), the knob of probes Z15-Z17. The wider it is, the more of the map's longest
    tracks are leaves', which ILP(map) keeps and the query seasons do not match."""
    spread = {"saliency": {"foliage": [1.0, 1.0]}}
    _, narrow = world({})
    _, wide = world(spread)
    leaf = narrow.cls == synth.FOLIAGE
    assert np.array_equal(leaf, wide.cls == synth.FOLIAGE)
    assert narrow.saliency[leaf].std() == pytest.approx(1 / np.sqrt(33), rel=0.1)
    assert wide.saliency[leaf].std() == pytest.approx(1 / np.sqrt(3), rel=0.1)
    assert wide.saliency[leaf].mean() == pytest.approx(1.0, abs=0.05)
    stable = np.isin(narrow.cls, (synth.FACADE, synth.POLE))
    # facades' and poles' draws come before the leaves' and are kept
    assert np.array_equal(narrow.saliency[stable], wide.saliency[stable])

    def longest_tracks_foliage_share(overrides, out):
        # dense's detection rates, at which a facade's salient corner outlasts a typical leaf
        synth.main("tiny", 0, out, overrides=dict(frame_spacing=2.0, detect=synth.presets.DENSE_DETECT, **overrides))
        with np.load(out / "slice0" / "truth" / "world.npz") as z:
            cls, counts = z["cls"][z["map_point_world_id"]], z["map_obs_count"]
        top = np.argsort(-counts, kind="stable")[: len(counts) // 20]
        return (cls[top] == synth.FOLIAGE).mean()

    wide_top = longest_tracks_foliage_share(spread, tmp_path / "wide")
    narrow_top = longest_tracks_foliage_share({}, tmp_path / "narrow")
    assert wide_top > narrow_top + 0.15, (wide_top, narrow_top)  # measured: 0.82 against 0.52


def test_depth_noise_grows_the_map_error_with_depth(tmp_path):
    errors = {}
    for noise in (0.0, 0.02):
        out = tmp_path / f"d{noise}"
        synth.generate_slice(out, synth.world_config("tiny", {"depth_noise": noise}), 3)
        truth = np.load(out / "truth" / "world.npz")
        xyz = np.loadtxt(out / "map" / "reconstruction" / "points3d.txt", delimiter=",", comments="#")[:, :3]
        err = np.linalg.norm(xyz - truth["xyz"][truth["map_point_world_id"]], axis=1)
        depth = np.abs(truth["xyz"][truth["map_point_world_id"], 1])  # distance from the street's axis
        errors[noise] = (err[depth < 6].mean(), err[depth > 10].mean())
    near, far = errors[0.02]
    assert far > 2 * near and far > 3 * errors[0.0][1], errors  # 2 cm per m: ~0.3 m at 15 m


def test_any_number_of_query_sessions_is_calm_by_default():
    """The neutral weather is empty tuples, so a world with fewer query sessions needs none."""
    conf = synth.world_config("tiny", {"query_seasons": ["autumn"], "map_seasons": ["summer", "summer"]})
    assert conf.weather.change == () and conf.weather.repeatability == ()
    w = synth.make_world(conf, np.random.default_rng([5, 0]))
    assert synth.weather_change(w, conf, 5, 2) is None and detections(conf, w, 2) > 0


def test_point_spread_varies_each_points_change_per_session():
    """``point_spread``: within a session, points of one class change by different amounts, and a
    point's amount is drawn anew per session; the mean square is kept, and at 0 nothing is drawn."""
    change = [0.0, 0.0, 1.0, 1.0, 0.0, 0.0]
    conf0, w = world({"weather": {"change": change}})
    conf1, _ = world({"weather": {"change": change, "point_spread": 0.8}})
    facade = w.cls == synth.FACADE
    norms = {
        (c, s): np.linalg.norm(synth.weather_change(w, conf, 5, N_MAP + s), axis=1)[facade]
        for c, conf in ((0, conf0), (1, conf1)) for s in (2, 3)
    }  # fmt: skip
    # without spread every facade changes alike (the drawn direction's norm aside); with it, a
    # log-normal factor of sd 0.8 spreads them, its log's mean -0.8² so that its mean square is 1
    factor = np.log(norms[1, 2] / norms[0, 2])
    assert np.std(factor) == pytest.approx(0.8, abs=0.03) and np.mean(factor) == pytest.approx(-0.64, abs=0.04)
    # a point's factor in one session says nothing of the next
    assert abs(np.corrcoef(np.log(norms[1, 2] / norms[0, 2]), np.log(norms[1, 3] / norms[0, 3]))[0, 1]) < 0.2
    # the per-image share carries the point's factor too
    conf_i, _ = world({"weather": {"change": change, "point_spread": 0.8, "image_share": 0.5}})
    ids = np.flatnonzero(facade)
    own = np.linalg.norm(synth.image_weather(w, ids, conf_i, 5, N_MAP + 2, 1), axis=1)
    assert np.corrcoef(np.log(own), np.log(norms[1, 2]))[0, 1] > 0.8


def test_query_keypoint_budget_and_distractors_that_look_real(tmp_path):
    """weather.keypoints fills every query image up to the budget with distractors, the map's
    images as they were; distractor_look makes them look like real texture: a map descriptor's
    nearest distractor is then about as close as a real point of another class."""
    import kapture
    import kapture.io.csv as kcsv
    import kapture.io.features as kf

    def keypoints(world, kind):
        folder = world / "slice0" / kind
        names = [n for _, _, n in kapture.flatten(kcsv.kapture_from_dir(str(folder)).records_camera)]
        return {n: kf.image_keypoints_from_file(kf.get_keypoints_fullpath("r2d2", str(folder), n), np.float32, 3)
                for n in names}  # fmt: skip

    synth.main("tiny", 2, tmp_path / "v3")
    synth.main("tiny", 2, tmp_path / "budget", overrides={"weather": {"keypoints": 900, "distractor_look": 1.0}})
    plain, budget = keypoints(tmp_path / "v3", "map"), keypoints(tmp_path / "budget", "map")
    assert all(np.array_equal(plain[n], budget[n]) for n in plain)  # the map's images untouched
    q_plain = np.mean([len(k) for k in keypoints(tmp_path / "v3", "query").values()])
    q_budget = np.mean([len(k) for k in keypoints(tmp_path / "budget", "query").values()])
    assert q_plain < 600 and abs(q_budget - 900) < 30, (q_plain, q_budget)

    conf = synth.world_config("tiny")
    rng = np.random.default_rng(0)
    real = synth.base_descriptors(np.full(2000, synth.CLASSES.index("facade")), conf.appearance, rng)
    noise, looks = (synth.distractor_descriptors(2000, conf, np.random.default_rng(1), look) for look in (0.0, 1.0))
    other = synth.base_descriptors(np.full(2000, synth.CLASSES.index("pole")), conf.appearance, rng)
    nearest = [np.max(real[:200] @ d.T, axis=1).mean() for d in (noise, looks, other)]
    assert nearest[0] < 0.35 < nearest[1] and abs(nearest[1] - nearest[2]) < 0.1, nearest
    assert np.allclose(np.linalg.norm(looks, axis=1), 1, atol=1e-5)


def end_over_middle(conf, w):
    """Detections of the first and last two frames of each map session over the middle frames'."""
    tree, ends, middle = cKDTree(w.xyz), [], []
    for s in range(N_MAP):
        frames = synth.session_cameras(conf, np.random.default_rng([2, s]))
        n = [len(synth.detect(w, tree, conf, c, R, s, np.random.default_rng([1, s, i]))[0])
             for i, (c, R, _) in enumerate(frames)]  # fmt: skip
        ends, middle = ends + n[:2] + n[-2:], middle + n[4:-4]
    return np.mean(ends) / np.mean(middle)


def test_street_margin_builds_the_street_past_the_slice():
    """street_margin: structure past both ends of the slice, the cameras where they were, so that
    the end frames see about as much as the middle ones (without it, about two thirds)."""
    conf, w = world({"street_length": 60.0})
    wide_conf, wide = world({"street_length": 60.0, "street_margin": 15.0})
    assert w.xyz[:, 0].min() > -0.5 and w.xyz[:, 0].max() < 60.5  # poles and trunks jitter by cm
    assert wide.xyz[:, 0].min() < -14 and wide.xyz[:, 0].max() > 74
    for side in (1.0, -1.0):  # buildings fill the margins on both sides
        facade = wide.xyz[(wide.cls == synth.CLASSES.index("facade")) & (np.sign(wide.xyz[:, 1]) == side)]
        assert facade[:, 0].min() < -14 and facade[:, 0].max() > 74
    cams = [synth.session_cameras(c, np.random.default_rng(2)) for c in (conf, wide_conf)]
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) for a, b in zip(*cams))
    assert end_over_middle(conf, w) < 0.75 and end_over_middle(wide_conf, wide) > 0.85


def test_cameras_turned_ahead_see_the_far_street():
    """camera_yaw_deg: both side cameras turn toward the driving direction (+x) by that angle, from
    the same centres and with the same jitter, and then detect points farther away; at 0 they look
    square to the street."""
    conf, w = world({"street_length": 60.0, "street_margin": 30.0})
    ahead_conf = synth.world_config("tiny", {"street_length": 60.0, "street_margin": 30.0, "camera_yaw_deg": 45.0})
    tree = cKDTree(w.xyz)
    depth, centres = {}, []
    for c in (conf, ahead_conf):
        frames = synth.session_cameras(c, np.random.default_rng(2))
        centres.append(np.array([x for x, _, _ in frames]))
        fwd = np.array([R[2] for _, R, _ in frames])
        side = np.array([1.0 if cam == 0 else -1.0 for _, _, cam in frames])
        turn = np.degrees(np.arctan2(fwd[:, 0], fwd[:, 1] * side))  # from square to the side, + toward +x
        assert np.mean(turn) == pytest.approx(c.camera_yaw_deg, abs=1.5) and np.std(turn) < 2 * c.yaw_jitter_deg
        rng = np.random.default_rng(3)
        depth[c.camera_yaw_deg] = np.concatenate([synth.detect(w, tree, c, x, R, 0, rng)[2] for x, R, _ in frames])
    assert np.array_equal(*centres)
    assert np.mean(depth[45.0] > 20) > 2 * np.mean(depth[0.0] > 20)


def test_far_rows_are_hidden_below_the_near_roofs():
    """skyline.hidden_by_buildings: a ray to a far point is blocked where it crosses a near facade
    below its roof, and free above the roof or past the building's end."""
    from dglmapsparse.synth.skyline import hidden_by_buildings

    buildings = np.array([[0.0, 10.0, 12.0, 8.0], [10.0, 20.0, -12.0, 8.0]])
    centre = np.array([5.0, 0.0, 1.6])
    far = np.array([[5.0, 50.0, 10.0], [5.0, 50.0, 45.0], [30.0, 50.0, 10.0], [60.0, -50.0, 10.0], [5, -50, 10]])
    # at |y| = 12 the first ray is 3.6 m up (roof 8 m), the second 12 m; the third crosses at x = 11,
    # the fourth at x = 18.2 (the second building), the fifth at x = 5 (no building on that side)
    assert hidden_by_buildings(buildings, centre, far).tolist() == [True, False, False, True, False]


def test_far_rows_hold_the_longest_tracks_seen_from_far():
    """skyline_density: far buildings on both sides, 40-80 m back, facades of every session; a
    camera detects them beyond max_range and without the resolution falloff, so that each is
    seen from more frames than a near facade point; at 0 there are none."""
    street = {"street_length": 60.0, "street_margin": 30.0, "building_height": [3.0, 5.0]}  # low near roofs
    conf, w = world(street)
    rows = {"skyline_density": 3.0, "skyline_detect": conf.detect["facade"]}  # at a near facade's rate
    far_conf, fw = world({**street, **rows})
    assert w.far is None and np.array_equal(fw.xyz[: len(w.xyz)], w.xyz) and fw.far.sum() == len(fw.xyz) - len(w.xyz)
    rows = fw.xyz[fw.far]
    assert (np.abs(rows[:, 1]) >= 40).all() and (np.abs(rows[:, 1]) <= 80).all() and (rows[:, 1] > 0).any()
    assert (fw.cls[fw.far] == synth.CLASSES.index("facade")).all() and fw.alive[fw.far].all()
    tree, rng = cKDTree(fw.xyz), np.random.default_rng(3)
    seen = np.concatenate([synth.detect(fw, tree, far_conf, x, R, 0, rng)[0]
                           for x, R, _ in synth.session_cameras(far_conf, rng)])  # fmt: skip
    depth = np.linalg.norm(fw.xyz[seen] - [30.0, 0.0, 1.6], axis=1)
    assert fw.far[seen].any() and (depth[fw.far[seen]] > conf.max_range).any()
    counts = np.bincount(seen, minlength=len(fw.xyz))
    near = (fw.cls == synth.CLASSES.index("facade")) & ~fw.far & (counts > 0)
    assert counts[fw.far & (counts > 0)].mean() > 1.5 * counts[near].mean()


def test_far_rows_change_with_the_sky():
    """skyline_change: the far rows' change in a query session is that many times a facade's; the
    near facades keep theirs."""
    rows = {"street_length": 30.0, "skyline_density": 2.0, "weather": {"change": [0.5] * 6}}
    conf, w = world(rows)
    sky_conf, sky = world({**rows, "skyline_change": 2.5})
    facade = (w.cls == synth.CLASSES.index("facade")) & ~w.far
    for c, v, factor in ((conf, w, 1.0), (sky_conf, sky, 2.5)):
        change = np.linalg.norm(synth.weather_change(v, c, 5, N_MAP + 1), axis=1)
        assert change[v.far].mean() == pytest.approx(factor * change[facade].mean(), rel=0.05)
        assert change[facade].mean() == pytest.approx(0.5 * c.weather.class_change["facade"], rel=0.05)


def test_a_world_from_before_a_knob_is_still_the_same_world(tmp_path):
    """A world.json written before a knob existed lacks its field; at the knob's neutral default it
    is the same world and is reused, and any other difference is still refused."""
    conf = synth.world_config("tiny")
    info = dict(version=synth.WORLD_VERSION, preset="tiny", seed=3, config=json.loads(json.dumps(asdict(conf))))
    for knob in ("image_share", "point_spread", "keypoints", "distractor_look"):
        del info["config"]["weather"][knob]
    del info["config"]["depth_noise"], info["config"]["street_margin"], info["config"]["camera_yaw_deg"]
    del info["config"]["saliency_patch"], info["config"]["saliency_patch_share"]
    for knob in ("skyline_density", "skyline_setback", "skyline_height", "skyline_detect", "skyline_change"):
        del info["config"][knob]
    (tmp_path / "world.json").write_text(json.dumps(info))
    synth.check_same_world(tmp_path, "tiny", 3)
    with pytest.raises(InputError, match=r"differs from the one asked for \(config\)"):
        synth.check_same_world(tmp_path, "tiny", 3, overrides={"weather": {"image_share": 0.5}})
    with pytest.raises(InputError, match=r"\(seed\)"):
        synth.check_same_world(tmp_path, "tiny", 4)


@pytest.mark.parametrize(
    "values, message",
    [
        ({"weather": {"change": [1.0, 1.0]}}, "weather.change: one value per query session (6)"),
        ({"weather": {"repeatability": [-1, 1, 1, 1, 1, 1]}}, "must be >= 0"),
        ({"weather": {"saliency_change": 1.5}}, "saliency_change, weather.image_share and weather.distractor_look in"),
        ({"weather": {"image_share": -0.1}}, "weather.image_share and weather.distractor_look in [0, 1]"),
        ({"weather": {"distractor_look": 2}}, "weather.distractor_look in [0, 1]"),
        ({"weather": {"point_spread": -0.5}}, "weather.point_spread, weather.keypoints, depth_noise and view_change"),
        ({"weather": {"keypoints": -10}}, "weather.keypoints, depth_noise and view_change must be >= 0"),
        ({"weather": {"class_change": {"tree": 1.0}}}, "weather.class_change.tree: unknown key"),
        ({"view_scale_deg": 0}, "view_scale_deg must be > 0"),
        ({"street_margin": -5}, "street_margin: -5 m; the street cannot stop before the slice"),
        ({"camera_yaw_deg": 90}, "camera_yaw_deg: 90; a camera turned ahead lies in [0, 90) degrees"),
        ({"saliency_patch": -1}, "saliency_patch: -1 m must be >= 0 and saliency_patch_share: 0 lie in [0, 1)"),
        ({"saliency_patch_share": 1}, "saliency_patch: 0 m must be >= 0 and saliency_patch_share: 1 lie in [0, 1)"),
        ({"skyline_density": -1}, "skyline_density: -1 must be >= 0, skyline_setback (40, 80)"),
        ({"skyline_setback": [80, 40]}, "skyline_setback (80, 40) and skyline_height (15, 45) increasing and > 0"),
        ({"skyline_detect": 0}, "skyline_detect: 0 in (0, 1]"),
        ({"skyline_change": -1}, "skyline_change: -1 >= 0"),
    ],
)
def test_bad_weather_is_one_line(tmp_path, values, message):
    config = tmp_path / "bad.json"
    config.write_text(json.dumps(values))
    result = run_cli("synth", "--preset", "tiny", "--config", config, "--out", tmp_path / "w")
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and message in result.stderr, result.stderr
    assert not (tmp_path / "w").exists()


def test_calibrate_table_compares_the_36_cells():
    """calibrate.py's figures from records whose recall is known: the paper's own numbers give an
    error of zero and its ratios; a world one tenth too high everywhere is off by 0.1 in the worst cell."""
    import calibrate
    import table1

    paper = table1.read_paper()
    full = 2_800_000
    records = [dict(method="full", slice="s", seed=None, n_kpts=full, recall={}, n_queries=10)]
    for row in calibrate.ROWS:
        for i, size in enumerate([10_000] + paper["sizes_kpts"] + [400_000]):
            j = min(max(i - 1, 0), 3)
            rec = {k: paper["rows"][row][k][j] for k in calibrate.KEYS}
            records.append(dict(method=row, slice="s", seed=0, n_kpts=size, recall=rec, n_queries=10))
    at, cells = calibrate.cells(records)
    assert list(at) == paper["sizes_kpts"]
    fig = calibrate.compare(cells, paper)
    assert fig["mae"] == pytest.approx(0) and fig["ordering"] == 12 and fig["done"]
    assert fig["ratios"]["ilp-map/random"][0] == pytest.approx(0.15 / 0.07)
    assert fig["precise"]["ilp-map"] == pytest.approx((0.15 / 0.25, 0.15 / 0.25))  # the paper's coarse ILP poses
    assert "ilp-query 0.63 (0.63)" in calibrate.summary_lines(fig)[-2]
    none = dict(cells, random=cells["random"] * 0)  # a row that localizes nothing has no share
    assert np.isnan(calibrate.compare(none, paper)["precise"]["random"][0])
    higher = {row: v + 0.1 for row, v in cells.items()}
    fig = calibrate.compare(higher, paper)
    assert fig["worst"] == pytest.approx(0.1) and fig["mae"] == pytest.approx(0.1) and not fig["done"]
    lines = calibrate.table(at, cells, paper)
    assert len(lines) == 2 + 12 and "| random | 30,000 | 0.070 / 0.07 |" in lines[2]


def test_calibrate_versus_reads_the_noise_from_the_slices(capsys):
    """--versus: two test slices 0.04 apart give each cell a standard error of 0.02 (their spread
    over root 2); a world 0.1 higher is 0.1 off in all 36 cells, each beyond two standard errors of
    the difference, and the same world against itself differs nowhere."""
    import calibrate
    import table1

    paper = table1.read_paper()

    def world(shift):
        records = []
        for name, offset in (("a", -0.02), ("b", 0.02)):
            records.append(dict(method="full", slice=name, seed=None, n_kpts=2_800_000, recall={}, n_queries=10))
            for row in calibrate.ROWS:
                for i, size in enumerate([10_000] + paper["sizes_kpts"] + [400_000]):
                    j = min(max(i - 1, 0), 3)
                    rec = {k: paper["rows"][row][k][j] + offset + shift for k in calibrate.KEYS}
                    records.append(dict(method=row, slice=name, seed=0, n_kpts=size, recall=rec, n_queries=10))
        return records

    noise = calibrate.slice_noise(world(0))
    assert all(np.allclose(noise[row], 0.02) for row in calibrate.ROWS)
    assert calibrate.slice_noise([r for r in world(0) if r["slice"] == "a"]) is None
    higher = calibrate.versus(world(0.1), world(0), "## higher")
    assert higher["beyond_two_se"] == 36
    assert all(np.allclose(higher["difference"][row], 0.1) for row in calibrate.ROWS)
    assert np.allclose(higher["standard_error"]["random"], 0.02 * np.sqrt(2))
    same = calibrate.versus(world(0), world(0), "## same")
    assert same["beyond_two_se"] == 0 and "0 of 36 cells differ by more than two" in capsys.readouterr().out
    refused = calibrate_cli(["--seeds", "4", "--versus", "somewhere"])
    assert refused.returncode == 2 and "--versus compares with --combine's run folders" in refused.stderr


# (config-seed folder, its test slices, ILP(map)'s cells at the smallest size, ILP(query)'s at
# (0.25 m, 2°), the mean absolute error, lines docs/synthetic-world.md prints from them)
COMMITTED_RECORDS = [
    ("Z13-900", [1, 2, 3], [0.153, 0.168, 0.192], [0.215, 0.301, 0.369, 0.497], "0.126",
     ["| mean absolute error ≤ 0.05 | 0.126 |", "| Random | 0.068 / 0.073 / 0.081 (0.07 / 0.07 / 0.09) |"]),
    ("Z14-900", [1, 2, 3], [0.246, 0.267, 0.303], [0.489, 0.726, 0.811, 0.889], "0.097",
     ["| mean absolute error ≤ 0.05 | 0.097 |", "| Random | 0.117 / 0.124 / 0.132 (0.07 / 0.07 / 0.09) |"]),
    ("Z16-900", [2], [0.171, 0.206, 0.271], [0.380, 0.558, 0.691, 0.802], "0.049",
     ["| Z16 | 0.952 | 0.064 / 0.139 / 0.342 / 0.530 | 0.171 / 0.346 / 0.587 / 0.758 |", "| 0.049 | +0.140 |"]),
    ("Z17-900", [2], [0.140, 0.160, 0.188], [0.336, 0.566, 0.722, 0.806], "0.040",
     ["| **Z17** (Random seeds 0-2) | 0.952 | 0.076 / 0.200 / 0.340 / 0.496 |", "| **0.040** | −0.114 |"]),
    ("Z17-900", [1, 2, 3], [0.147, 0.162, 0.194], [0.372, 0.602, 0.698, 0.802], "0.043",
     ["| Random (seeds 0-2) | 0.092 / 0.104 / 0.113 (0.07 / 0.07 / 0.09) |",
      "| ILP(query)/ILP(map) within 25 % of 1.60 | 2.54 (+59 %) | no |"]),
    ("Z19-900", [2], [0.073, 0.078, 0.111], [0.233, 0.409, 0.546, 0.672], "0.109",
     ["| ILP(query), verified | 0.233 / 0.409 / 0.546 / 0.672 | −0.10 to −0.18 |", "is 0.109."]),
    ("Z20-900", [2], [0.089, 0.114, 0.176], [0.287, 0.457, 0.552, 0.639], "0.112",
     ["| 0.089 / 0.181 / 0.335 / 0.448 | 0.287 / 0.457 / 0.552 / 0.639 | 0.112 | 1.51, 3.21 |"]),
    ("Z21-900", [2], [0.057, 0.101, 0.155], [0.124, 0.236, 0.412, 0.544], "0.155",
     ["| 0.057 / 0.139 / 0.259 / 0.414 | 0.124 / 0.236 / 0.412 / 0.544 | 0.155 | 0.94, 2.15 |"]),
    ("Z22-900", [2], [0.140, 0.155, 0.199], [0.374, 0.563, 0.656, 0.745], "0.052",
     ["| 0.044 / 0.175 / 0.356 / 0.512 | 0.140 / 0.334 / 0.575 / 0.698 | 0.374 / 0.563 / 0.656 / 0.745 | 0.052 |"]),
    ("Z23-900", [2], [0.163, 0.267, 0.563], [0.358, 0.609, 0.786, 0.845], "0.101",
     ["| Z23 (6 a metre) | 0.962 | 0.050 / 0.073 | 0.163 / 0.563 | 0.358 / 0.597 | 0.700 / 0.794 | 0.101 |"]),
    ("Z24-900", [2], [0.086, 0.192, 0.592], [0.097, 0.560, 0.791, 0.889], "0.083",
     ["| Z24 (12 a metre) | 0.986 | 0.063 / 0.076 | 0.086 / 0.592 | 0.097 / 0.586 | 0.643 / 0.793 | 0.083 |"]),
]  # fmt: skip


@pytest.mark.parametrize(
    "case", COMMITTED_RECORDS, ids=[f"{c[0]}-slices{''.join(map(str, c[1]))}" for c in COMMITTED_RECORDS]
)
def test_the_committed_calibration_records_give_the_documented_cells(capsys, case):
    """data/calibration/records/: the full-size runs that outlast their machine give, through
    ``--combine``, the cells docs/synthetic-world.md reports (world seed 900: Z13 and Z14 on the
    three test slices, the later probes on slice2, Z17 also on the three)."""
    import calibrate

    folder, slices, ilp_map, ilp_query, mae, doc_lines = case
    runs = sorted((ROOT / "data" / "calibration" / "records" / folder).glob("calibrate-dense-900-*-slice*"))
    runs = [r for r in runs if r.name[-6:] in [f"slice{k}" for k in slices]]
    assert [r.name[-6:] for r in runs] == [f"slice{k}" for k in slices]
    report = calibrate.combine(runs, oracle="verified")
    cells = report["cells"]
    assert len(report["at"]) == 4 and np.round(cells["ilp-map"][0], 3).tolist() == ilp_map
    assert np.round(cells["ilp-query"][:, 0], 3).tolist() == ilp_query
    doc = (ROOT / "docs" / "synthetic-world.md").read_text()
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("mean absolute error"))
    assert line.startswith(f"mean absolute error over the 36 cells: {mae}")
    assert all(x in doc for x in doc_lines), [x for x in doc_lines if x not in doc]


def calibrate_cli(args):
    script = ROOT / "experiments" / "calibrate.py"
    return subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True)


def test_calibrate_runs_the_three_baselines_on_a_world(tmp_path):
    """calibrate.py end to end on tiny (one slice, no GNN, no training queries): the 36 cells, the
    figures and the world's statistics, as text and as JSON; a rerun reuses every stage."""
    args = ["--seeds", "4", "--preset", "tiny", "--selection-seeds", "0", "--random-fractions", "0.004,0.6",
            "--ilp-fractions", "0.002,0.6", "--runs", str(tmp_path), "--json", str(tmp_path / "cal.json")]  # fmt: skip
    result = calibrate_cli(args)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "mean absolute error over the 36 cells" in result.stdout and "| ilp-query |" in result.stdout
    report = json.loads((tmp_path / "cal.json").read_text())
    seed = report["seeds"]["4"]
    assert np.array(seed["cells"]["random"]).shape == (4, 3) and seed["world"]["map_kpts_per_image"] > 0
    assert not (tmp_path / "calibrate-tiny-4" / "localized" / "slice0" / "train").exists()  # test queries only
    assert not list((tmp_path / "calibrate-tiny-4").glob("**/labels_*.npz"))
    # the full-map recall read from the test queries' localization is the full map's evaluation,
    # written by that one localization (the evaluation stage reuses it)
    full = json.loads((tmp_path / "calibrate-tiny-4" / "evals" / "slice0" / "full" / "results.json").read_text())
    assert "[evaluate slice0 full map] reusing" in result.stdout
    assert seed["full_map"]["slice0"] == full["recall"]
    assert "full map slice0: " + " / ".join(f"{v:.3f}" for v in full["recall"].values()) in result.stdout
    # --combine reports finished run folders together: for one run, its own figures
    together = calibrate_cli(["--combine", str(tmp_path / "calibrate-tiny-4")])
    assert together.returncode == 0, together.stderr[-3000:]
    line = next(x for x in result.stdout.splitlines() if x.startswith("mean absolute error"))
    assert line in together.stdout and "## 1 run folder(s) together" in together.stdout
    itself = calibrate_cli(
        ["--combine", str(tmp_path / "calibrate-tiny-4"), "--versus", str(tmp_path / "calibrate-tiny-4")]
    )
    assert itself.returncode == 0 and "mean absolute difference 0.000, largest 0.000" in itself.stdout
    assert "standard errors need two test slices on each side" in itself.stdout  # tiny has one
    # --min-inliers rescores from the per-query inlier counts: 0 changes nothing, more than any
    # query had leaves every recall 0
    inliers = max(q["n_inliers"] for q in full["queries"])
    same = calibrate_cli(["--combine", str(tmp_path / "calibrate-tiny-4"), "--min-inliers", "0"])
    assert same.returncode == 0 and line in same.stdout
    strict = calibrate_cli(["--combine", str(tmp_path / "calibrate-tiny-4"), "--min-inliers", str(inliers + 1),
                            "--json", str(tmp_path / "strict.json")])  # fmt: skip
    assert strict.returncode == 0, strict.stderr[-3000:]
    cells = json.loads((tmp_path / "strict.json").read_text())["cells"]
    assert all(v == 0 for row in cells.values() for v in np.ravel(row) if v == v) and line not in strict.stdout
    missing = calibrate_cli(["--combine", str(tmp_path / "nothing")])
    assert missing.returncode != 0 and missing.stderr.strip().endswith(
        f"{tmp_path / 'nothing' / 'results.json'}: missing: not a finished calibrate.py run folder"
    )
    again = calibrate_cli(args)
    assert again.returncode == 0 and "[synth tiny 4] reusing" in again.stdout and "] ..." not in again.stdout
    # the test map is camera 1's map images (the paper's split), the pairs retrieved among them
    run = tmp_path / "calibrate-tiny-4"
    test_slice = run / "camera_maps" / "slice0"
    rows = [r.split(", ") for r in (test_slice / "pairs_query_map.txt").read_text().splitlines() if r[0] != "#"]
    assert rows and all("/cam1/" in r[1] for r in rows)
    assert json.loads((run / "graphs" / "slice0" / "meta.json").read_text())["map"] == str(test_slice / "map")
    # the oracle ceiling: the points with the most test-query inliers, per kpt, over the map's mean
    rows = seed["ceilings"]["slice0"]
    q = np.load(run / "graphs" / "slice0" / "queries_test.npz")
    assert [r[0] for r in rows] == pytest.approx([3e4 / 2.8e6, 5e4 / 2.8e6, 1e5 / 2.8e6, 2e5 / 2.8e6])
    assert all(a[1] <= b[1] for a, b in zip(rows, rows[1:]))  # more kpts, at least as many points
    assert all(r[2] >= 1 and r[3] <= len(q["point"]) / len(q["image_names"]) for r in rows)
    analysis = subprocess.run([sys.executable, str(ROOT / "experiments" / "analysis.py"), "--run", str(run),
                               "--oracle"], capture_output=True, text=True)  # fmt: skip
    assert analysis.returncode == 0, analysis.stderr[-2000:]
    assert "| facade |" in analysis.stdout and "| ilp-query-" in analysis.stdout
    table = analysis.stdout.split("| facade points, saliency quartile |")[1].split("\n\n")[0].splitlines()[2:]
    tops = [float(row.split("|")[2]) for row in table]
    assert len(tops) == 4 and tops == sorted(tops)  # four quartiles of the facades' saliency
    # test queries per kept point: the test-query inliers on the selection's points over its points
    row = next(r for r in analysis.stdout.splitlines() if r.startswith("| ilp-query-")).split(" | ")
    sel = sparsify.read_selection(run / "selections" / "slice0" / f"{row[0][2:]}.json").points
    assert float(row[4]) == pytest.approx(np.isin(q["point"], sel).sum() / len(sel), abs=0.006)
    # ... and the query sessions among them: a point's inliers in one session count once
    kept_in = np.isin(q["point"], sel)
    session = np.array([str(n).split("/")[0] for n in q["image_names"]])[q["image"][kept_in]]
    assert float(row[5]) == pytest.approx(len(set(zip(session, q["point"][kept_in]))) / len(sel), abs=0.006)
    assert 0 < float(row[5]) <= float(row[4])
    # --recovered: every test query in one of the three groups; no more known inliers than inliers;
    # ILP(query)'s points are full-map inliers of its queries, and they match again
    rec = subprocess.run([sys.executable, str(ROOT / "experiments" / "analysis.py"), "--run", str(run),
                          "--recovered", row[0][2:]], capture_output=True, text=True)  # fmt: skip
    assert rec.returncode == 0, rec.stderr[-2000:]
    groups = [r.strip("| ").split(" | ") for r in rec.stdout.splitlines() if r.startswith(("| within", "| the others"))]
    assert sum(int(g[1]) for g in groups) == len(q["image_names"]) and all(float(g[3]) <= float(g[2]) for g in groups)
    assert int(groups[0][1]) == 0 or (float(groups[0][3]) > 0 and float(groups[0][4]) > 0)
    bad = subprocess.run([sys.executable, str(ROOT / "experiments" / "analysis.py"), "--run", str(run),
                          "--recovered", "no-such-selection"], capture_output=True, text=True)  # fmt: skip
    assert bad.returncode != 0 and len(bad.stderr.strip().splitlines()) == 1 and "no-such-selection" in bad.stderr
    # --pairs: every test query's retrieved pairs, by distance band; verified ones no more than
    # pairs, their inliers mostly true where the map image is near (tiny's retrieval is easy)
    pv = subprocess.run([sys.executable, str(ROOT / "experiments" / "analysis.py"), "--run", str(run),
                         "--pairs", "1"], capture_output=True, text=True)  # fmt: skip
    assert pv.returncode == 0, pv.stderr[-2000:]
    bands = [r.strip("| ").split(" | ") for r in pv.stdout.splitlines() if r.startswith("| ") and " m" in r[:16]]
    pairs_file = (test_slice / "pairs_query_map.txt").read_text().splitlines()
    assert [b[0] for b in bands] == ["0-5 m", "5-10 m", "10 m or more"]
    assert sum(int(b[1]) for b in bands) == sum("/cam1/" in r.split(", ")[0] for r in pairs_file if r[0] != "#")
    assert all(int(b[4]) <= int(b[1]) for b in bands) and int(bands[0][1]) > 0 and float(bands[0][6]) >= 0.5
    no_map = subprocess.run([sys.executable, str(ROOT / "experiments" / "analysis.py"), "--run", str(tmp_path),
                             "--slices", "slice0", "--pairs", "1"], capture_output=True, text=True)  # fmt: skip
    assert no_map.returncode != 0 and len(no_map.stderr.strip().splitlines()) == 1 and "--pairs" in no_map.stderr
    # --oracle correspondences on the finished run: ILP(query) gains selections on every posed
    # correspondence (a superset of the inliers), beside the others; nothing else is redone
    no_corr = calibrate_cli(["--combine", str(run), "--oracle", "correspondences"])
    assert no_corr.returncode != 0 and "run it with --oracle correspondences" in no_corr.stderr
    corr = calibrate_cli(args + ["--oracle", "correspondences", "--json", str(tmp_path / "corr.json")])
    assert corr.returncode == 0, corr.stderr[-3000:]
    redone = [x for x in corr.stdout.splitlines() if x.startswith("[") and x.endswith("] ...")]
    assert redone and all(("ilp-query-corr-" in x or "correspondences" in x or "[graph" in x) for x in redone), redone
    posed = np.load(run / "graphs" / "slice0" / "queries_test-matches.npz")
    pairs_of = set(zip(posed["image"].tolist(), posed["point"].tolist()))
    assert len(posed["point"]) > 2 * len(q["point"]) and set(zip(q["image"].tolist(), q["point"].tolist())) <= pairs_of
    tags = sorted(p.stem for p in (run / "selections" / "slice0").glob("ilp-query-corr-*.json"))
    assert len(tags) == 2
    info = json.loads((run / "selections" / "slice0" / f"{tags[0]}.json").read_text())["info"]
    assert info["visibility"] == "queries test-matches"
    cells_corr = json.loads((tmp_path / "corr.json").read_text())["seeds"]["4"]["cells"]
    assert cells_corr["random"] == seed["cells"]["random"] and cells_corr["ilp-map"] == seed["cells"]["ilp-map"]
    both = [calibrate_cli(["--combine", str(run), "--oracle", o, "--json", str(tmp_path / f"{o}.json")]) for o in
            ("inliers", "correspondences")]  # fmt: skip
    assert all(b.returncode == 0 for b in both) and line in both[0].stdout
    assert json.loads((tmp_path / "correspondences.json").read_text())["cells"]["ilp-query"] == cells_corr["ilp-query"]
    # --oracle verified: the same, on the correspondences of geometrically verified matches
    gv = calibrate_cli(args + ["--oracle", "verified", "--json", str(tmp_path / "gv.json")])
    assert gv.returncode == 0, gv.stderr[-3000:]
    redone = [x for x in gv.stdout.splitlines() if x.startswith("[") and x.endswith("] ...")]
    assert redone and all(("ilp-query-gv-" in x or "verified" in x or "[graph" in x) for x in redone), redone
    tags = sorted(p.stem for p in (run / "selections" / "slice0").glob("ilp-query-gv-*.json"))
    info = json.loads((run / "selections" / "slice0" / f"{tags[0]}.json").read_text())["info"]
    assert len(tags) == 2 and info["visibility"] == "queries test-verified"
    cells_gv = json.loads((tmp_path / "gv.json").read_text())["seeds"]["4"]["cells"]
    assert cells_gv["random"] == seed["cells"]["random"] and cells_gv["ilp-map"] == seed["cells"]["ilp-map"]
    # the graph, rebuilt for the new query set, keeps the one it had: a later switch rebuilds nothing
    assert all((run / "graphs" / "slice0" / f"queries_{q}.npz").is_file() for q in ("test-verified", "test-matches"))


def test_calibrate_screen_localizes_and_stops(tmp_path):
    """--screen writes the world and localizes the test queries, then only reports the ceiling
    (here on the whole map: --test-map both)."""
    args = ["--seeds", "5", "--preset", "tiny", "--screen", "--test-map", "both", "--runs", str(tmp_path), "--json",
            str(tmp_path / "s.json")]  # fmt: skip
    result = calibrate_cli(args)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "oracle ceiling slice0: 1.07% of the kpts" in result.stdout and "mean absolute error" not in result.stdout
    run = tmp_path / "calibrate-tiny-5-both"
    assert (run / "graphs" / "slice0" / "queries_test.npz").is_file() and not (run / "camera_maps").exists()
    # the one localization is also the full map's record, which a full run then reuses; no sparse map
    assert [p.name for p in (run / "evals" / "slice0").iterdir()] == ["full"] and not (run / "selections").exists()
    screened = json.loads((tmp_path / "s.json").read_text())["seeds"]["5"]
    assert len(screened["ceilings"]["slice0"]) == 4 and set(screened["full_map"]["slice0"]) == set(evaluate.THRESHOLDS)
    assert "full map slice0: " in result.stdout


def test_registration_minimum_rescoring():
    """evaluate.registered_recall: a query counts only if it is within the threshold with enough inliers."""
    queries = [
        dict(localized=True, n_inliers=40, position_error_m=0.1, rotation_error_deg=1.0),
        dict(localized=True, n_inliers=12, position_error_m=0.1, rotation_error_deg=1.0),
        dict(localized=True, n_inliers=50, position_error_m=3.0, rotation_error_deg=4.0),
        dict(localized=False, n_inliers=0, position_error_m=None, rotation_error_deg=None),
    ]
    assert evaluate.registered_recall(queries, 0) == {"0.25m_2deg": 0.5, "0.5m_5deg": 0.5, "5m_10deg": 0.75}
    assert evaluate.registered_recall(queries, 30) == {"0.25m_2deg": 0.25, "0.5m_5deg": 0.25, "5m_10deg": 0.5}


@pytest.mark.parametrize("config", sorted((ROOT / "data" / "calibration").glob("*.json")), ids=lambda p: p.stem)
def test_the_calibration_configs_are_worlds(config):
    """Every config the search tried (docs/synthetic-world.md) still makes a dense world: weather
    for every query session, or none (Z0: version 3's query side)."""
    conf = synth.world_config("dense", {"street_length": 35.0}, config)
    assert len(conf.weather.change) in (0, len(conf.query_seasons))


def test_camera_slice_keeps_the_pairs_of_a_world_paired_by_poses(synth_tiny, tmp_path):
    """Without a top-k (a world paired by true poses) the camera slice keeps the slice's own pairs
    that name camera 1's map images, scores and all, and links the slice's queries."""
    sys.path.insert(0, str(ROOT / "experiments"))
    import baselines

    out = baselines.camera_slice(synth_tiny / "slice0", tmp_path / "c1", "cam1")
    rows = [r for r in (synth_tiny / "slice0" / "pairs_query_map.txt").read_text().splitlines() if r[0] != "#"]
    kept = [r for r in (out / "pairs_query_map.txt").read_text().splitlines() if r[0] != "#"]
    assert kept and kept == [r for r in rows if "/cam1/" in r.split(", ")[1]] and len(kept) < len(rows)
    assert (out / "query").resolve() == (synth_tiny / "slice0" / "query").resolve()


def test_screen_map_reads_what_ilp_map_keeps_without_localizing(tmp_path):
    """experiments/screen_map.py on tiny: the map's size and class shares, and each ILP(map)
    selection's kpts and stable share, as camera 1's map kapture and the truth file give them; a
    rerun reuses every stage."""
    import analysis
    import screen_map

    from dglmapsparse import kapture_io

    config = tmp_path / "spread.json"
    config.write_text(json.dumps({"saliency": {"foliage": [1.0, 1.0]}}))
    out = tmp_path / "screen"
    report = screen_map.main(str(config), 4, "slice0", out, preset="tiny", fractions=(0.05, 0.2))
    map_dir = out / "camera_maps" / "slice0" / "map"
    kmap = kapture_io.load_map(map_dir, descriptor_dtype="float32")
    count = np.bincount(kmap.obs.point, minlength=len(kmap.points_xyz))
    cls = analysis.map_classes(out / "world", "slice0", map_dir)
    assert report["points"] == len(count) and report["obs_per_point"] == pytest.approx(count.mean())
    assert report["shares"]["foliage"] == pytest.approx(count[cls == synth.FOLIAGE].sum() / count.sum())
    assert sum(report["shares"].values()) == pytest.approx(1.0)
    centre = kmap.images.center[kmap.obs.image]
    obs_depth = np.linalg.norm(kmap.points_xyz[kmap.obs.point] - centre, axis=1)
    assert report["depth"] == pytest.approx(obs_depth.mean(), rel=1e-4)
    point_depth = np.bincount(kmap.obs.point, obs_depth, minlength=len(count)) / np.maximum(count, 1)
    assert report["far"] == pytest.approx(count[point_depth > 20].sum() / count.sum())
    assert [s["points"] for s in report["selections"]] == [round(f * len(count)) for f in (0.05, 0.2)]
    for row in report["selections"]:
        sel = out / "selections" / "slice0" / f"ilp-map-{row['points']}-s0.json"
        ids = np.asarray(sparsify.read_selection(sel).points)
        assert len(ids) == row["points"] and row["kpts"] == count[ids].sum()
        stable = np.isin(cls[ids], (synth.FACADE, synth.POLE))
        assert row["stable"] == pytest.approx(count[ids][stable].sum() / count[ids].sum())
        assert 0 < row["stable"] and row["stable"] + row["foliage"] <= 1
    stamp = sel.stat().st_mtime_ns
    assert screen_map.main(str(config), 4, "slice0", out, preset="tiny", fractions=(0.05, 0.2)) == report
    assert sel.stat().st_mtime_ns == stamp
