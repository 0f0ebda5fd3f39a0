"""The one query encoder and the seams that used to differ: the rule for when the global
descriptor reuses the local features (database side and query side alike), the localizer
settings of every entry point, and what `--feature NAME` means in every command.

Real SIFT (pycolmap) on Strecha photographs and a real VLAD vocabulary; nothing is faked.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fuseloc.core.features import FeatureConfig
from fuseloc.jobs.build.encode import ImageEncoder
from fuseloc.jobs.cli import build_parser
from fuseloc.jobs.localize_set import PIPELINE_PRESETS, pipeline_preset
from fuseloc.pipeline.global_features.registry import get_global_extractor, vlad_for
from fuseloc.pipeline.localize import LOCALIZER_PRESETS, localizer_preset, localizer_preset_name
from fuseloc.pipeline.query_encoder import QueryEncoder, global_reuses_local
from fuseloc.serving.config import SERVE_PRESETS, ServeConfig
from fuseloc.storage.images import read_image

FEATURE = FeatureConfig("sift", max_keypoints=512, resize_max=640)
NAMES = ["0000.jpg", "0001.jpg", "0002.jpg", "0003.jpg"]


@pytest.fixture(scope="module")
def fountain(strecha_root):
    root = strecha_root / "fountain-P11" / "images"
    return {"root": root, "images": {n: read_image(root / n) for n in NAMES}}


def _fitted(global_config, fountain):
    """A VLAD fitted on three images, the way the builders fit it (from pixels when it does not
    reuse the build's features)."""
    ex = get_global_extractor(global_config)
    ex.fit(images=[fountain["images"][n] for n in NAMES[:3]])
    return ex.state()


@pytest.mark.parametrize("vlad_keypoints", [512, 256])
def test_query_and_database_sides_aggregate_the_same_keypoints(fountain, vlad_keypoints):
    """VLAD over the build's own features (512) reuses them; a VLAD over other keypoints (256)
    extracts its own on BOTH sides. Before the one encoder, the service handed the query's
    build features to the VLAD in the second case, and the descriptors silently disagreed."""
    global_config = vlad_for(replace(FEATURE, max_keypoints=vlad_keypoints), 8)
    assert global_reuses_local(FEATURE, global_config) == (vlad_keypoints == 512)
    state = _fitted(global_config, fountain)
    database = ImageEncoder(FEATURE, global_config, fountain["root"], global_state=state)
    _, db_side = database.encode("0003.jpg")
    query = QueryEncoder(FEATURE, global_config, state).encode(fountain["images"]["0003.jpg"])
    np.testing.assert_array_equal(query.global_desc, db_side)
    assert len(query.local) <= 512 and query.global_desc.shape == (8 * 128,)


def test_encode_batch_equals_one_at_a_time(fountain):
    global_config = vlad_for(FEATURE, 8)
    encoder = QueryEncoder(FEATURE, global_config, _fitted(global_config, fountain))
    images = [fountain["images"][n] for n in NAMES[:2]]
    for one, batched in zip([encoder.encode(im) for im in images], encoder.encode_batch(images)):
        np.testing.assert_array_equal(one.local.descriptors, batched.local.descriptors)
        np.testing.assert_array_equal(one.global_desc, batched.global_desc)


def test_every_entry_point_localizes_with_a_registered_preset():
    """serve, run and batch take their localizer from one table: the service's default is
    `fuseloc run`'s default light (8 px PnP, not PoseLib's 12), the city preset is `light-city`."""
    assert ServeConfig().localizer == pipeline_preset("fuseloc-light").localizer == LOCALIZER_PRESETS["light"]
    assert ServeConfig().localizer.pose.max_reproj_error == 8.0
    for name, config in SERVE_PRESETS.items():
        preset = localizer_preset_name(config.localizer_config(config.variant))
        assert preset is not None and f"fuseloc-{preset}" in PIPELINE_PRESETS, name
    from fuseloc.jobs.batch_localize import BATCH_PRESETS

    direct = {n: b for n, b in BATCH_PRESETS.items() if b.method == "fuseloc"}
    assert {n: b.localizer for n, b in direct.items()} == LOCALIZER_PRESETS
    # the one other batch preset: the hierarchical baseline, at the presets' RANSAC
    assert set(BATCH_PRESETS) - set(direct) == {"hloc"}
    assert BATCH_PRESETS["hloc"].hloc.pose == LOCALIZER_PRESETS["light"].pose
    assert localizer_preset_name(SERVE_PRESETS["city"].localizer) == "light-city"


def test_serve_config_round_trips_its_nested_localizer():
    config = ServeConfig(map="stores/city", localizer=localizer_preset("heavy-fast"))
    assert ServeConfig.from_dict(config.to_dict()) == config


@pytest.mark.parametrize("argv", [["map", "triangulate", "M", "--out", "o"], ["map", "attach", "M", "--out", "o"],
                                  ["run", "M", "--out", "o"], ["global", "extract", "M", "--out", "o"],
                                  ["map", "build", "M", "--images", "i", "--store", "s"]])
def test_feature_sift_means_one_thing_everywhere(argv):
    """`--feature sift` is 1024 keypoints at 1024 px in every command (the registry's default)."""
    from fuseloc.jobs.cli_options import feature_overrides
    from fuseloc.pipeline.features.registry import DEFAULT_FEATURE, default_config

    args = build_parser().parse_args(argv + ["--feature", "sift"])
    got = replace(DEFAULT_FEATURE, **feature_overrides(args))
    assert got == default_config("sift") == FeatureConfig("sift", 1024, 1024)


def test_map_triangulate_builds_the_map_that_fuseloc_run_builds(capsys):
    """One map preset: `map triangulate` without flags triangulates as `fuseloc run` does
    (MAP_TRIANGULATION), a flag changes only its own setting, and the help states the preset."""
    from fuseloc.jobs.localize_set import PipelineConfig
    from fuseloc.jobs.map_cli import triangulation_config
    from fuseloc.pipeline.triangulation import MAP_TRIANGULATION, TriangulationConfig

    argv = ["map", "triangulate", "M", "--out", "o"]
    assert triangulation_config(build_parser().parse_args(argv)) == MAP_TRIANGULATION == PipelineConfig().triangulation
    assert MAP_TRIANGULATION != TriangulationConfig()  # COLMAP's defaults stay a named choice, not the map's
    colmap = build_parser().parse_args(argv + ["--no-two-view-tracks", "--min-inliers", "15"])
    assert triangulation_config(colmap) == replace(MAP_TRIANGULATION, ignore_two_view_tracks=True, min_inliers=15)
    on = build_parser().parse_args(argv + ["--two-view-tracks", "--min-tri-angle", "3"])
    assert triangulation_config(on) == replace(MAP_TRIANGULATION, min_tri_angle_deg=3.0)

    with pytest.raises(SystemExit):
        build_parser().parse_args(["map", "triangulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    c = MAP_TRIANGULATION
    for flag, value in [("--min-inliers", c.min_inliers), ("--max-epipolar-error", c.max_epipolar_error),
                        ("--max-reproj-error", c.filter_max_reproj_error), ("--min-tri-angle", c.min_tri_angle_deg)]:
        own_help = text.split(flag, 2)[-1].split(" --", 1)[0]  # after the usage line, up to the next flag
        assert f"default: {value:g})" in own_help, (flag, own_help)
    assert "(default: on;" in text.split("--two-view-tracks", 2)[-1]
