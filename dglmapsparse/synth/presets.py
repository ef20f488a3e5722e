"""The synthetic world's parameters: the classes, seasons, appearance and retrieval settings, every
field of ``WorldConfig``, the presets (``tiny``, ``small``, ``paper``, ``dense``), and ``world_config``,
which applies a JSON config and overrides and checks the result.

May import: config, io_utils.
"""

import datetime
from dataclasses import dataclass, field, replace
from typing import Dict, List, Tuple

from ..config import override, read_json
from ..io_utils import InputError

CLASSES = ("facade", "pole", "foliage", "ground", "car")
FACADE, POLE, FOLIAGE, GROUND, CAR = range(len(CLASSES))
DIM = 128
GLOBAL_TYPE = "place_season"  # the global features' type name in kapture
# Session dates: the first session in 2010, each later one at least SESSION_GAP days after the one
# before it and within SEASON_WINDOW days of its season's day of the year, at START_HOUR UTC
FIRST_YEAR, SESSION_GAP, SEASON_WINDOW, START_HOUR = 2010, 14, 20, 10
# bumped whenever a preset's world changes (3: sessions dated in their seasons). Version 3's presets
# hold the query side's knobs of issue 36 (Weather, view_change, facade_repeat, depth_noise) at their
# neutral values, which draw nothing and change no byte; `dense` takes calibrated values in version 4.
WORLD_VERSION = 3


@dataclass(frozen=True)
class Season:
    leaves: float  # share of foliage points present
    texture: int  # foliage appearance: seasons sharing it share leaf descriptors
    crown_opacity: float  # chance that a tree crown hides what lies behind it
    ground: float  # ground detectability (snow hides it in winter, and changes how the street looks)
    day: int  # the middle of its window of days of the year (UTC): its sessions are dated within 20 days of it


def _seasons():
    return {
        "summer": Season(1.0, 0, 0.9, 1.0, day=190),  # 9 July
        "late_summer": Season(1.0, 0, 0.85, 1.0, day=245),  # 2 September
        "autumn": Season(0.9, 1, 0.7, 1.0, day=295),  # 22 October
        "winter": Season(0.1, 2, 0.1, 0.3, day=30),  # 30 January
        "spring": Season(0.6, 3, 0.5, 1.0, day=110),  # 20 April
    }


@dataclass(frozen=True)
class Appearance:
    """Local descriptors: a shared dictionary of texture *words* (a window corner, a leaf blob, a
    kerb edge, ...) of which each class prefers a few, plus a per-point part that makes matching
    possible. What a descriptor says about its class is partial by construction: a point takes
    one of its class's words with probability ``preferred``, else any word, and cars share a word
    with facades (glass, corners)."""

    words: int = 16
    strength: float = 0.5  # norm of the word part of a unit base descriptor (0: no class information)
    preferred: float = 0.8
    class_words: Dict[str, Tuple[int, ...]] = field(
        default_factory=lambda: dict(
            facade=(0, 1, 2, 3), pole=(4, 5), foliage=(6, 7, 8, 9), ground=(10, 11), car=(12, 13, 1)
        )
    )


@dataclass(frozen=True)
class Retrieval:
    """Per-image global descriptors and the image pairs retrieved with them.

    An image's global descriptor is the mix of what it shows, weighted by its share of the
    image's keypoints: facades and poles give the place's stable appearance (a smooth random
    field along each side of the street, correlated over ``place_scale`` m), foliage its
    season's appearance of that place, the ground the street's (nearly the same everywhere,
    different under snow), parked cars a session's own; plus per-image noise. Under seasonal
    change only the stable part is shared with the map, so retrieval fails where the map saw
    mostly leaves."""

    pairs: str = "retrieval"  # pairs_*.txt from the global features ("retrieval") or from the true poses ("poses")
    dim: int = 256
    place_scale: float = 3.0
    aliasing: float = 0.7  # share of the stable appearance that is the street's style, correlated over style_scale m
    style_scale: float = 25.0
    ground_scale: float = 40.0
    noise: float = 0.25
    query_topk: int = 10  # map images per query
    map_topk: int = 5  # map images per map image (for the mapping pipeline)


@dataclass(frozen=True)
class Weather:
    """What each query session's weather and light do to every class (version 4): one value per
    query session in each tuple, so that sessions differ in difficulty. The map sessions, all in
    leafy seasons under similar skies, keep the appearance the map was built with.

    ``change``: the norm of each point's descriptor change in that session (rain, snow, low sun:
    the same for every observation of the point within the session, a new one in each session),
    scaled per class by ``class_change`` (facades and poles change less than leaves and ground,
    never not at all). ``repeatability``: a factor on every detection probability in that
    session. ``saliency_change``: the share of a point's saliency drawn anew in each query
    session (another light picks other corners), so that the map's counts predict less well what
    a query detects. ``image_share``: the share of the change's variance drawn anew in every query
    image (exposure, blur, wet glass, the sun's glint from that very spot) rather than once per
    session, so that a point matched by one query says less about the next; its norm is kept.
    ``point_spread``: the log-normal spread of one point's change around its class's in a session
    (snow settles on ledges and not on walls, rain darkens stone and not glass), drawn anew per
    session with its mean square kept, so that a point that matches well in one query session
    may not in the next. ``keypoints``: every query image's keypoint budget (a detector keeps its
    top k responses whatever the season), filled with keypoints no map point explains where
    the weather took detections; 0: only the usual ``distractor_ratio``. ``distractor_look``:
    the share of a query image's distractors whose descriptors look like real texture (snow, wet
    pavement, new clutter) rather than noise that matches nothing.
    Empty tuples and zero (the defaults, for any number of query sessions): version 3's query side."""

    change: Tuple[float, ...] = ()  # empty: no change in any session
    class_change: Dict[str, float] = field(
        default_factory=lambda: dict(facade=1.0, pole=1.0, foliage=1.0, ground=1.0, car=1.0)
    )
    repeatability: Tuple[float, ...] = ()  # empty: 1 in every session
    saliency_change: float = 0.0
    image_share: float = 0.0
    point_spread: float = 0.0
    keypoints: int = 0
    distractor_look: float = 0.0


@dataclass
class WorldConfig:
    street_length: float = 200.0  # m, per slice: where the cameras drive
    # m of street built past each end of the slice (version 4): a real street does not end where a
    # slice's images do, so the first and last frames see as much as the others; 0: version 3's
    # world, which ends with the slice (its end frames see half a street)
    street_margin: float = 0.0
    frame_spacing: float = 2.0  # m between consecutive frames of a session
    map_seasons: Tuple[str, ...] = ("summer", "summer", "late_summer", "summer", "late_summer", "summer")
    query_seasons: Tuple[str, ...] = ("autumn", "autumn", "winter", "winter", "spring", "winter")
    # cameras: one looking at each side of the street (cam0: +y, cam1: -y)
    width: int = 640
    height: int = 480
    focal: float = 500.0
    cam_height: float = 1.6
    lane_offset: float = 1.5
    lane_jitter: float = 0.4
    yaw_jitter_deg: float = 4.0
    # degrees each camera is turned from its side toward the driving direction (version 4): a car's
    # side cameras that look obliquely ahead see the street's far stretch from many frames, so that
    # the longest tracks are far points; 0: version 3's cameras, square to the street
    camera_yaw_deg: float = 0.0
    pitch_deg: float = 8.0  # looking slightly up, at the facades
    max_range: float = 40.0
    ground_range: float = 12.0  # ground texture is resolvable only this close
    resolution_depth: float = 6.0  # m: detection probability falls as resolution_depth / depth beyond it
    pixel_noise: float = 0.7
    map_position_noise: float = 0.03  # m, on triangulated map points
    # m of map-point error per m of depth (version 4): the poses a real SfM map triangulates from are
    # themselves off by a small angle, so a point's error grows with its distance
    depth_noise: float = 0.0
    # structure (densities in points per m^2 or per m)
    facade_setback: Tuple[float, float] = (12.0, 20.0)
    building_width: Tuple[float, float] = (8.0, 30.0)
    building_height: Tuple[float, float] = (6.0, 16.0)
    facade_density: float = 1.0
    # Repeated structure (version 4): this share of facade points belongs to motifs that repeat
    # every facade_period m along the street (windows, fences), all copies of a motif point with
    # near-duplicate descriptors (repeat_spread: norm of each copy's own part), so that matches
    # can alias to a neighbouring window and outliers can agree on a shifted pose; 0: none
    facade_repeat: float = 0.0
    facade_period: float = 3.0
    repeat_spread: float = 0.3
    pole_spacing: float = 15.0
    pole_offset: float = 6.0
    pole_height: float = 6.0
    pole_density: float = 5.0
    tree_spacing: float = 11.0
    tree_offset: float = 8.0
    crown_height: float = 5.5
    crown_radius: Tuple[float, float] = (2.2, 3.2)
    crown_points: int = 160
    ground_density: float = 0.25
    ground_halfwidth: float = 10.0
    ground_prototypes: int = 12
    parking_spacing: float = 6.0
    parking_offset: float = 4.0
    parking_occupancy: float = 1.0
    car_points: int = 80
    # detection probability and descriptor behaviour per class
    detect: Dict[str, float] = field(
        default_factory=lambda: dict(facade=0.6, pole=0.65, foliage=0.8, ground=2.0, car=0.8)
    )
    desc_noise: float = 0.25  # norm of the per-observation descriptor perturbation
    # A descriptor also changes with the direction it is seen from (version 4): norm of that change
    # and the angle (azimuth, degrees) over which it turns, so that two views of a point taken
    # view_scale_deg apart match less well and views far apart barely (real descriptors are not
    # viewpoint invariant); 0: the same from everywhere, as version 3.
    view_change: float = 0.0
    view_scale_deg: float = 10.0
    ground_spread: float = 0.15  # a ground point's own part around its prototype
    season_drift: float = 4.0  # norm of foliage's per-texture change: a new leaf texture (~75 degrees)
    # Repeatability varies from point to point (salient corners vs faint texture), the same in
    # every session: what the map detected often, a query is likely to detect too.
    # Many points are faint (seen once or twice, like the short tracks of real SfM maps), a few
    # are salient. Detection rate = min(1, class rate x saliency / mean saliency).
    saliency: Dict[str, Tuple[float, float]] = field(
        default_factory=lambda: dict(
            facade=(0.5, 1.0), pole=(0.5, 1.0), foliage=(16.0, 16.0), ground=(0.5, 1.0), car=(0.5, 1.0)
        )
    )  # Beta(a, b) per class
    # Texture comes in patches (version 4): a brick panel, a shop sign, a window bay or a well-lit
    # stretch of pavement is salient as a whole, so neighbouring points share their repeatability.
    # saliency_patch_share of each point's saliency (as a Gaussian copula, so that every class keeps
    # its Beta) is a smooth field over space with correlation length saliency_patch m; then the
    # points a selection keeps for their long tracks gather in a few patches of an image, and a pose
    # from a few of them is less well conditioned; 0: every point's own, as version 3
    saliency_patch: float = 0.0
    saliency_patch_share: float = 0.0
    # Far structure (version 4, synth/skyline.py): taller buildings skyline_setback m back, seen
    # above the near roofs, skyline_density points a metre of street on each side; a detector finds
    # their coarse corners at any distance (rate skyline_detect x saliency, no resolution falloff),
    # so they hold the longest tracks and pose a camera coarsely; 0: none, as version 3
    skyline_density: float = 0.0
    skyline_setback: Tuple[float, float] = (40.0, 80.0)
    skyline_height: Tuple[float, float] = (15.0, 45.0)
    skyline_detect: float = 0.3
    # the far rows' change in a query session, times a facade's: their corners stand against the
    # sky, whose brightness the weather changes most (overcast, low sun, snow light)
    skyline_change: float = 1.0
    distractor_ratio: float = 0.15  # unmatched keypoints per detected one
    seasons: Dict[str, Season] = field(default_factory=_seasons)
    appearance: Appearance = field(default_factory=Appearance)
    retrieval: Retrieval = field(default_factory=Retrieval)
    weather: Weather = field(default_factory=Weather)


@dataclass
class Preset:
    n_slices: int
    world: WorldConfig


# the paper's appendix table for one CMU slice: ~1,400 map images, 420k points, 2.8M kpts
PAPER_SLICE = WorldConfig(
    street_length=234.0,
    facade_density=43.5,
    crown_points=7000,
    ground_density=10.9,
    pole_density=219.0,
    car_points=510,
    # CMU maps hold many short tracks (6.7 observations per point in the paper's table)
    detect=dict(facade=0.23, pole=0.25, foliage=0.31, ground=0.77, car=0.3),
)

# Detection rates that shorten every class's tracks by one factor: each class's mean observations
# per map point is 0.55 x small's (facade 5.8, pole 6.9, foliage 7.2, ground 6.8; cars, seen in one
# session, 2.3), 6.4 per point in all. The paper slice's rates, small's times 0.385, leave the
# ground's salient points at full rate (min(1, rate x saliency)) and make it the most observed class
# (10.9 against foliage's 5.6), so that ILP(map) kept 97 % ground points on world seed 0.
DENSE_DETECT = dict(facade=0.23, pole=0.24, foliage=0.41, ground=0.29, car=0.3)

PRESETS = {
    "tiny": Preset(1, WorldConfig(street_length=24.0, frame_spacing=4.0)),
    "small": Preset(3, WorldConfig()),
    "paper": Preset(1, PAPER_SLICE),
    # The paper slice's world (about 2,000 keypoints per map image, 6 observations per point) on
    # streets short enough that the paper's split runs as written on several slices: 4 slices of
    # 420 map images; camera 1 of the 3 test slices holds 630 test queries. With small's
    # appearance a point's mean descriptor tells its class better at this density (the probe:
    # 0.846-0.850 against small's 0.78, at the range's edge), so points take their class's words
    # less often: probe 0.768 with 0.6, 0.804-0.813 with 0.7 (one slice of seeds 1, 2, with the
    # paper slice's rates; with DENSE_DETECT 0.763 on world seed 0).
    "dense": Preset(
        4, replace(PAPER_SLICE, street_length=70.0, detect=DENSE_DETECT, appearance=Appearance(preferred=0.6))
    ),
}


def world_config(preset="tiny", overrides=None, config=None) -> WorldConfig:
    """The preset's WorldConfig with a JSON config file's fields, then ``overrides``, applied."""
    if preset not in PRESETS:
        raise InputError(preset, f"unknown preset; choose from {sorted(PRESETS)}")
    conf = PRESETS[preset].world
    if config is not None:
        conf = check(override(conf, read_json(config), config), config)
    return check(override(conf, overrides or {}, "overrides"), "overrides")


def session_starts(conf: WorldConfig) -> List[datetime.datetime]:
    """Each session's start (UTC), map sessions then queries, in chronological order: the sessions
    are dated in their seasons (a winter session in January, not in July), so that the kapture's
    timestamps (µs since 1970, as in Extended CMU Seasons) carry the seasonal cycle."""
    starts, day = [], datetime.date(FIRST_YEAR, 1, 1) - datetime.timedelta(SESSION_GAP)
    for name in tuple(conf.map_seasons) + tuple(conf.query_seasons):
        centre, day = conf.seasons[name].day, day + datetime.timedelta(SESSION_GAP)
        # the days of the year are counted on a 365-day circle: day 5 lies 25 days from day 345
        while min(abs(day.timetuple().tm_yday - centre), 365 - abs(day.timetuple().tm_yday - centre)) > SEASON_WINDOW:
            day += datetime.timedelta(1)
        starts.append(datetime.datetime(day.year, day.month, day.day, START_HOUR, tzinfo=datetime.timezone.utc))
    return starts


def check(conf: WorldConfig, source) -> WorldConfig:
    """Values that have the right type but make no world."""
    for s in tuple(conf.map_seasons) + tuple(conf.query_seasons):
        if s not in conf.seasons:
            raise InputError(source, f"season {s!r} is not defined; seasons: {', '.join(conf.seasons)}")
    for name, season in conf.seasons.items():
        if not 1 <= season.day <= 365:
            raise InputError(source, f"seasons.{name}.day: {season.day} is not a day of the year (1..365)")
    w = conf.weather
    for key in ("change", "repeatability"):
        if getattr(w, key) and len(getattr(w, key)) != len(conf.query_seasons):
            raise InputError(source, f"weather.{key}: one value per query session ({len(conf.query_seasons)})")
    if (
        min(w.change, default=0) < 0
        or min(w.repeatability, default=1) < 0
        or not 0 <= w.saliency_change <= 1
        or not 0 <= w.image_share <= 1
        or not 0 <= w.distractor_look <= 1
        or w.keypoints < 0
        or w.point_spread < 0
        or conf.depth_noise < 0
        or conf.view_change < 0
    ):
        raise InputError(
            source, "weather.change, weather.repeatability, weather.point_spread, weather.keypoints, depth_noise and "
            "view_change must be >= 0, weather.saliency_change, weather.image_share and weather.distractor_look in "
            "[0, 1]",
        )  # fmt: skip
    if not 0 <= conf.facade_repeat <= 1 or conf.facade_period <= 0 or conf.repeat_spread < 0:
        raise InputError(source, "facade_repeat must lie in [0, 1], facade_period be > 0, repeat_spread >= 0")
    if conf.saliency_patch < 0 or not 0 <= conf.saliency_patch_share < 1:
        raise InputError(
            source, f"saliency_patch: {conf.saliency_patch:g} m must be >= 0 and saliency_patch_share: "
            f"{conf.saliency_patch_share:g} lie in [0, 1)",
        )  # fmt: skip
    (near, far), (low, high) = conf.skyline_setback, conf.skyline_height
    bad_rows = conf.skyline_density < 0 or not 0 < conf.skyline_detect <= 1 or conf.skyline_change < 0
    if bad_rows or not 0 < near <= far or not 0 <= low <= high:
        raise InputError(
            source, f"skyline_density: {conf.skyline_density:g} must be >= 0, skyline_setback ({near:g}, {far:g}) "
            f"and skyline_height ({low:g}, {high:g}) increasing and > 0, skyline_detect: {conf.skyline_detect:g} "
            f"in (0, 1], skyline_change: {conf.skyline_change:g} >= 0",
        )  # fmt: skip
    if conf.view_scale_deg <= 0:
        raise InputError(source, "view_scale_deg must be > 0")
    if not 0 <= conf.camera_yaw_deg < 90:
        raise InputError(
            source, f"camera_yaw_deg: {conf.camera_yaw_deg:g}; a camera turned ahead lies in [0, 90) degrees"
        )
    if conf.street_margin < 0:
        raise InputError(source, f"street_margin: {conf.street_margin:g} m; the street cannot stop before the slice")
    if set(w.class_change) != set(CLASSES) or min(w.class_change.values()) < 0:
        raise InputError(source, f"weather.class_change: one value >= 0 per class ({', '.join(CLASSES)})")
    if conf.retrieval.pairs not in ("retrieval", "poses"):
        raise InputError(source, f"retrieval.pairs: {conf.retrieval.pairs!r}, expected 'retrieval' or 'poses'")
    look = conf.appearance
    if not (0 <= look.strength < 1 and 0 <= look.preferred <= 1):
        raise InputError(source, "appearance.strength must lie in [0, 1), appearance.preferred in [0, 1]")
    for name, words in look.class_words.items():
        if not words or min(words) < 0 or max(words) >= look.words:
            raise InputError(source, f"appearance.class_words.{name}: word ids must lie in 0..{look.words - 1}")
    return conf
