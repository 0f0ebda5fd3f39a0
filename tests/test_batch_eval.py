"""Batch localization on Ray Data (jobs.batch_localize) against the single-process localizer.

Real data end to end: Strecha fountain-P11 (7 map images with ground-truth poses), a map
triangulated from SIFT (~640 px, 512 keypoints), a VLAD-16 vocabulary over the same SIFT
descriptors (the real offline global descriptor; no published place-recognition weights can
be had here) and the fused heavy codebook: those of the session's `fuseloc run` on fountain
(`fountain_sift_run` in conftest.py, checked by tests/test_end_to_end.py), found by the same
stage functions. The query list is fountain's 4 held-out images plus one image of another scene
(entry-P10, with its true pose), which must come out as a failure record. Both paths run the
same extractors, codebook and RANSAC seed, so the batch poses must equal `localize_queries`' to
1e-6. One real local Ray session (`ray_session`).
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from conftest import manifest_with_queries

from fuseloc.core.errors import FuseLocError
from fuseloc.jobs.batch_localize import BATCH_PRESETS, PARTS_DIR, localize_batch
from fuseloc.jobs.cli import main
from fuseloc.jobs.localize_set import (
    build_codebook_stage,
    extract_global,
    extract_local,
    global_path,
    localize_queries,
    map_model,
    records_path,
)
from fuseloc.jobs.run_cli import read_run_config
from fuseloc.storage.codebook_store import VersionNotFound, import_codebook
from fuseloc.storage.feature_store import MissingFeaturesError
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.poses import read_poses
from fuseloc.storage.queries import read_query_list
from fuseloc.storage.records import read_records
from fuseloc.storage.strecha import import_strecha

OTHER_SCENE = "entry-P10/images/0001.jpg"
# Two 0.5-CPU actors fit the test session's 2 CPUs beside whatever else runs in it.
SMALL_RUN = replace(BATCH_PRESETS["heavy"], batch_size=2, extract_cpus=0.5, match_cpus=0.5)


@pytest.fixture(scope="module")
def fountain(strecha_root, fountain_sift_run, tmp_path_factory):
    """Map + codebook (npz and store), manifests, and the single-process localization."""
    assert fountain_sift_run["code"] == 0
    out = tmp_path_factory.mktemp("batch")
    fountain = fountain_sift_run["manifest"]
    entry = import_strecha(strecha_root / "entry-P10", out / "entry")
    fm, em = load_manifest(fountain).resolve(), load_manifest(entry).resolve()
    assert fm.images == em.images  # both name images relative to the Strecha root
    queries = read_query_list(fm.queries) + [q for q in read_query_list(em.queries) if q.name == OTHER_SCENE]
    truth = {**read_poses(fm.ground_truth), OTHER_SCENE: read_poses(em.ground_truth)[OTHER_SCENE]}
    assert len(queries) == 5
    full = manifest_with_queries(fountain, queries, out / "full", truth)
    # the first run's subset: two fountain queries and the other scene's image
    subset = [queries[0], queries[1], queries[4]]
    part = manifest_with_queries(fountain, subset, out / "subset", {q.name: truth[q.name] for q in subset})

    # the map, database features and descriptors and the codebook: the session run's (its caches),
    # found by the stage functions from the configuration the run recorded
    cache = fountain_sift_run["out"]
    (recorded_path,) = cache.glob("heavy-*/config.json")
    _, config = read_run_config(recorded_path)
    features = cache / "features"
    model = map_model(fountain, config, cache)
    extract_local(fountain, config.feature, features, "db")
    db_globals = extract_global(fountain, config.global_descriptor, cache, "db", features)
    codebook = build_codebook_stage(model, config.feature, features, db_globals, config.fusion, cache)
    recorded = json.loads(recorded_path.read_text())
    assert (recorded["model"], recorded["codebook"]) == (str(model), str(codebook))  # the run's, found
    store = out / "store"
    version = import_codebook(codebook, store)
    single = localize_queries(full, codebook, config.localizer, out / "single", feature_dir=features, global_dir=out)
    return dict(out=out, full=full, subset=part, codebook=codebook, store=store, version=version,
                single=read_records(records_path(single)), localizer=config.localizer,
                features=features / config.feature.tag,
                query_globals=global_path(out, config.global_descriptor, "queries"))


def _by_name(records):
    return {r.name: r for r in records}


def assert_same_results(batch, single):
    """Same localized set, poses to 1e-6, same matches and inliers; failures stay failures."""
    assert set(batch) <= set(single)
    for name, b in batch.items():
        s = single[name]
        assert b.localized == s.localized, name
        assert (b.num_matches, b.num_inliers) == (s.num_matches, s.num_inliers), name
        if s.localized:
            np.testing.assert_allclose(b.cam_from_world.rotation.matrix(), s.cam_from_world.rotation.matrix(), atol=1e-6)
            np.testing.assert_allclose(b.cam_from_world.translation, s.cam_from_world.translation, atol=1e-6)


def _part_names(out_dir) -> dict[str, list[str]]:
    return {p.name: [r.name for r in read_records(p)] for p in sorted((out_dir / PARTS_DIR).glob("part-*.parquet"))}


def test_batch_equals_single_process_and_resumes(fountain, ray_session, tmp_path):
    single = _by_name(fountain["single"])
    assert SMALL_RUN.localizer == fountain["localizer"]  # the same RANSAC settings and seed
    assert sum(r.localized for r in single.values()) == 4 and not single[OTHER_SCENE].localized
    out = tmp_path / "run"

    # run 1, Python API: the subset, features extracted from the images by the stage-1 actors
    summary = localize_batch(fountain["subset"], fountain["codebook"], SMALL_RUN, out)
    first = _part_names(out)
    assert sorted(n for names in first.values() for n in names) == sorted(
        [r.name for r in fountain["single"][:2]] + [OTHER_SCENE])
    assert_same_results(_by_name(read_records(out / "records-heavy.parquet")), single)
    assert json.loads(summary.read_text())["num_queries"] == 3

    # run 2, CLI: the full list from the Zarr store with precomputed features; resumes run 1
    code = main(["batch", "localize", str(fountain["full"]), "--codebook", str(fountain["store"]),
                 "--version", fountain["version"], "--variant", "heavy", "--out", str(out),
                 "--feature-dir", str(fountain["features"]), "--global-descriptors", str(fountain["query_globals"]),
                 "--batch-size", "2", "--actor-cpus", "0.5", "--no-plots"])
    assert code == 0
    parts = _part_names(out)
    new = {p: names for p, names in parts.items() if p not in first}
    assert sorted(n for names in new.values() for n in names) == sorted(r.name for r in fountain["single"][2:4])
    assert {p: parts[p] for p in first} == first  # run 1's records were kept, not recomputed
    batch = json.loads((out / "batch.json").read_text())
    assert (batch["num_queries"], batch["resumed"], batch["computed"], batch["localized"]) == (5, 3, 2, 4)
    assert not list((out / PARTS_DIR).glob(".*"))  # atomic writes leave no temporary files

    records = read_records(out / "records-heavy.parquet")
    assert [r.name for r in records] == [r.name for r in fountain["single"]]  # query-list order
    assert_same_results(_by_name(records), single)
    other = _by_name(records)[OTHER_SCENE]
    assert other.cam_from_world is None and other.reason and other.variant == "heavy"
    assert all(r.info["retrieved"].startswith("fountain-P11/") for r in records)
    results = read_poses(out / "results-heavy.txt")
    assert sorted(results) == sorted(n for n, r in single.items() if r.localized)
    s = json.loads((out / "summary.json").read_text())
    assert s["num_queries"] == 5 and s["recall"][0] == pytest.approx(0.8)  # the other scene is a failure

    # a third run finds every record and computes nothing (no Ray work)
    localize_batch(fountain["full"], fountain["codebook"], SMALL_RUN, out)
    batch = json.loads((out / "batch.json").read_text())
    assert (batch["resumed"], batch["computed"]) == (5, 0) and _part_names(out) == parts

    # records of this run are not resumed by another configuration
    with pytest.raises(FuseLocError, match="another codebook or localizer configuration"):
        localize_batch(fountain["full"], fountain["codebook"], replace(SMALL_RUN, localizer=replace(
            SMALL_RUN.localizer, variant="light")), out)


def test_bad_inputs_fail_before_any_work(fountain, tmp_path):
    with pytest.raises(MissingFeaturesError, match="no features"):
        localize_batch(fountain["full"], fountain["codebook"], replace(SMALL_RUN, features=tmp_path / "empty"), tmp_path / "a")
    with pytest.raises(VersionNotFound):
        localize_batch(fountain["full"], fountain["store"], replace(SMALL_RUN, version="v000099"), tmp_path / "b")
    assert main(["batch", "localize", str(fountain["full"]), "--codebook", str(tmp_path / "missing.npz"),
                 "--out", str(tmp_path / "c")]) == 2
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_batch_hloc_equals_single_process_hloc(fountain, ray_session, tmp_path):
    """The hierarchical baseline through the batch job: the same flags as `fuseloc localize
    --variant hloc`, the same poses, and a fingerprint of its own (fuseloc records are not its)."""
    common = ["--variant", "hloc", "--num-retrieved", "3", "--feature-dir", str(fountain["features"])]
    assert main(["localize", str(fountain["full"]), str(fountain["codebook"]), *common,
                 "--global-dir", str(fountain["out"]), "--out", str(tmp_path / "single")]) == 0
    single = _by_name(read_records(tmp_path / "single" / "records-hloc-top3-mnn.parquet"))
    assert sum(r.localized for r in single.values()) == 4 and not single[OTHER_SCENE].localized

    out = tmp_path / "batch"
    assert main(["batch", "localize", str(fountain["full"]), "--codebook", str(fountain["codebook"]), *common,
                 "--global-descriptors", str(fountain["query_globals"]), "--batch-size", "2",
                 "--actor-cpus", "0.5", "--no-plots", "--out", str(out)]) == 0
    batch = _by_name(read_records(out / "records-hloc-top3-mnn.parquet"))
    assert set(batch) == set(single)
    assert_same_results(batch, single)
    assert all(r.variant == "hloc" and len(r.info["retrieved"]) == 3 for r in batch.values())
    assert json.loads((out / "summary.json").read_text())["recall"][0] == pytest.approx(0.8)
    with pytest.raises(FuseLocError, match="another codebook or localizer configuration"):
        localize_batch(fountain["full"], fountain["codebook"], BATCH_PRESETS["heavy"], out)
