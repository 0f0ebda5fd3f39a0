"""Named sizes of the embedded scene: `tiny` for tests, `small` for experiments, `city` for scale."""
from __future__ import annotations

from dataclasses import dataclass, replace

from ...core.errors import UnknownNameError


@dataclass(frozen=True)
class ScenePreset:
    """How big a city to build and how to photograph it.

    City: `blocks` (nx, ny) square blocks of `block_size` m between streets `street_width` m wide
    (sidewalks of `sidewalk_width` m on both sides); each block holds two rows of buildings.
    Facades: `num_designs` reusable designs (each appears at several places far apart: the
    perceptual aliasing), `num_landmarks` unique ones, `side_designs_per_height` designs for the
    side walls exposed at block ends (per height class, also reused), textures at `texels_per_m`.
    Database: the vehicle drives `db_streets` ("all" streets, or "middle": one street through the
    centre), one image every `db_step` m per camera in `db_yaws` (degrees from the driving
    direction, positive to the left), at `db_height` m. Queries: `num_query_poses` poses off the
    database path, each rendered under every condition in `conditions`.
    Query placement: "off-path" (random places along the streets, whatever they see) or
    "near-database" (a benchmark preset: candidates near the database drive, kept only when
    their true view holds at least `min_seen_points` points of the surface two database cameras
    see, `coverage.database_seen_points`: queries a map of the database can localize).
    """

    name: str
    width: int
    height: int
    fov_deg: float
    blocks: tuple[int, int]
    block_size: float = 32.0
    street_width: float = 14.0
    sidewalk_width: float = 3.0
    num_designs: int = 24
    num_landmarks: int = 4
    side_designs_per_height: int = 3
    texels_per_m: float = 40.0
    db_streets: str = "all"
    db_step: float = 8.0
    db_yaws: tuple[float, ...] = (50.0, -50.0)
    db_height: float = 2.0
    db_pitch_deg: float = 4.0
    num_query_poses: int = 24
    conditions: tuple[str, ...] = ("day", "overexposed", "underexposed", "warm", "cool", "noise", "blur", "night")
    far: float = 400.0
    query_placement: str = "off-path"
    min_seen_points: int = 0

    def __post_init__(self):
        if self.query_placement not in QUERY_PLACEMENTS:
            raise UnknownNameError("query placement", self.query_placement, QUERY_PLACEMENTS)


QUERY_PLACEMENTS = ("off-path", "near-database")
#: the benchmark's query conditions: one of each kind of change (photometric, optical, night)
BENCH_CONDITIONS = ("day", "underexposed", "blur", "night")


_SMALL = ScenePreset(
    name="small", width=640, height=480, fov_deg=65.0, blocks=(4, 4), num_designs=24, num_landmarks=4,
    db_step=10.0, num_query_poses=24,
)
#: database-seen points (one per 0.25 m cell, within 20 m) a benchmark query must see. On
#: `small`'s 48 query poses (seeds 0, 1) against the triangulated SIFT map: of the 19 with fewer
#: than 50 map points in view one has more than 4500 seen points; 24 of the 29 with 50 or more do.
MIN_SEEN_POINTS = 4500

PRESETS: dict[str, ScenePreset] = {
    p.name: p
    for p in [
        ScenePreset(
            name="tiny", width=320, height=240, fov_deg=65.0, blocks=(2, 2), num_designs=5, num_landmarks=2, side_designs_per_height=1,
            texels_per_m=24.0, db_streets="middle", db_step=8.0, db_yaws=(45.0, -45.0),
            num_query_poses=4, conditions=("day", "night"), far=250.0,
        ),
        _SMALL,
        # `small`'s city and database (the same layout and database images for a seed), queries
        # placed where the database saw the scene and kept only if they see mapped structure
        # (issue 17: a third of `small`'s query poses see almost no map point)
        replace(_SMALL, name="small-bench", num_query_poses=110, conditions=BENCH_CONDITIONS,
                query_placement="near-database", min_seen_points=MIN_SEEN_POINTS),
        # `fuseloc demo`: tiny's image size on 3 x 3 blocks of look-alike facades (one design per
        # facade width, so every facade has copies elsewhere; 4 landmarks), the database driving
        # every street, 48 queries where it saw the scene, by day and underexposed. Measured
        # (SIFT 2048): local-only 37.5 %, light 47.9 %, heavy 39.6 % at (0.25 m, 2 deg); the
        # middle street alone (4 x 2 blocks, a photo every 4 m) was too easy: 93.8 / 89.6 / 93.8
        ScenePreset(
            name="demo", width=320, height=240, fov_deg=65.0, blocks=(3, 3), num_designs=4, num_landmarks=4,
            side_designs_per_height=1, texels_per_m=24.0, db_streets="all", db_step=10.0, db_yaws=(45.0, -45.0),
            num_query_poses=24, conditions=("day", "underexposed"), far=250.0,
            query_placement="near-database", min_seen_points=MIN_SEEN_POINTS,
        ),
        ScenePreset(
            name="city", width=640, height=480, fov_deg=65.0, blocks=(10, 10), num_designs=48, num_landmarks=12, side_designs_per_height=4,
            db_step=6.0, num_query_poses=200,
        ),
    ]
}


def get_preset(name: str | ScenePreset) -> ScenePreset:
    if isinstance(name, ScenePreset):
        return name
    if name not in PRESETS:
        raise UnknownNameError("scene preset", name, PRESETS)
    return PRESETS[name]
