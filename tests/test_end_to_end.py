"""End to end through the `fuseloc` command line on real data: Strecha fountain-P11 imported as a
dataset (7 database images with ground-truth poses and no points, 4 held-out queries), then
`fuseloc run` triangulates the map from SIFT features (~640 px, 512 keypoints), fits a VLAD
vocabulary (16 words over the same SIFT descriptors: the real offline global descriptor; no
published place-recognition weights can be had here), builds the fused codebook, localizes the
queries and scores them against the ground truth. Then the local-only codebook and the
hierarchical baseline on the same caches, the stage commands, and bad inputs.

The import and the heavy run are the session's (`fountain_sift_run` in conftest.py: the batch
tests localize with the same map and codebook); this module checks what that run wrote.
"""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from conftest import FOUNTAIN_SIFT
from fuseloc.jobs.cli import main
from fuseloc.pipeline.fusion import DEFAULT_FUSION
from fuseloc.storage.codebook_file import load_codebook
from fuseloc.storage.poses import read_poses
from fuseloc.storage.records import read_records

SMALL = [*FOUNTAIN_SIFT, "--no-plots"]
# Measured: 4/4 queries within (0.25 m, 2 deg) for heavy, light and vanilla (median ~1 cm);
# the floor leaves room for one query lost to RANSAC/platform differences.
MIN_RECALL = 0.75
HEAVY = f"heavy-{DEFAULT_FUSION.tag}"  # the run folder of the default preset
FUSED = f"codebook-sift-k512-r640+vlad16-sift-k512-r640+{DEFAULT_FUSION.tag}.npz"


@pytest.fixture(scope="module")
def manifest(fountain_sift_run):
    return fountain_sift_run["manifest"]


@pytest.fixture(scope="module")
def runs(fountain_sift_run, manifest):
    """`fuseloc run` with the heavy preset (the session's), then vanilla into the same folder (shared caches)."""
    out = fountain_sift_run["out"]
    codes = {"fuseloc-heavy": fountain_sift_run["code"],
             "vanilla": main(["run", str(manifest), "--preset", "vanilla", "--out", str(out), *SMALL])}
    return out, codes


def _summary(out, run: str) -> dict:
    (path,) = out.glob(f"{run}/summary.json")
    return json.loads(path.read_text())


def test_run_localizes_most_queries(runs, manifest):
    out, codes = runs
    assert codes == {"fuseloc-heavy": 0, "vanilla": 0}
    s = _summary(out, HEAVY)
    assert s["num_queries"] == 4
    assert s["thresholds"][0]["translation_m"] == 0.25 and s["thresholds"][0]["rotation_deg"] == 2.0
    assert s["recall"][0] >= MIN_RECALL, s["recall"]
    results = read_poses(out / HEAVY / "results-heavy.txt")
    assert len(results) >= 3 and all(name.startswith("fountain-P11/images/") for name in results)
    records = read_records(out / HEAVY / "records-heavy.parquet")
    assert len(records) == 4 and all(r.variant == "heavy" for r in records)
    assert all("localize" in r.timings and "extract" not in r.timings for r in records)
    assert all(r.info["retrieved"].startswith("fountain-P11/") for r in records)  # heavy: nearest database image
    # the map was triangulated by the run (the imported model has no points)
    (model_info,) = out.glob("map-sift-k512-r640-mnn/map.json")
    assert json.loads(model_info.read_text())["stats"]["points"] > 100


def test_vanilla_and_fused_codebooks_both_localize(runs):
    out, _ = runs
    fused = load_codebook(out / FUSED)
    vanilla = load_codebook(out / "codebook-sift-k512-r640+vlad16-sift-k512-r640+fuse-l1-random-0.npz")
    assert fused.meta["fusion"]["lambda_"] == 0.7 and vanilla.meta["fusion"]["lambda_"] == 1.0
    np.testing.assert_array_equal(fused.point_ids, vanilla.point_ids)  # one map, two codebooks
    assert not np.allclose(fused.descriptors, vanilla.descriptors)
    # one feature extraction and one vocabulary served both runs
    assert len(list(out.glob("global-*-db.npz"))) == 1
    assert _summary(out, "light-fuse-l1-random-0")["recall"][0] >= MIN_RECALL


def test_stage_commands_localize_with_hloc_and_light(runs, manifest, tmp_path):
    out, _ = runs
    codebook = out / FUSED
    for variant in ("hloc", "light"):
        assert main(["localize", str(manifest), str(codebook), "--variant", variant, "--out", str(tmp_path)]) == 0
    hloc = read_records(tmp_path / "records-hloc-top10-mnn.parquet")
    assert all(r.variant == "hloc" for r in hloc)
    assert sum(r.localized for r in hloc) >= 3
    assert len(read_poses(tmp_path / "results-light.txt")) >= 3
    assert main(["evaluate", str(tmp_path / "results-hloc-top10-mnn.txt"),
                 str(manifest.parent / "ground_truth.txt"), "--no-plots", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["recall"][0] >= MIN_RECALL


def test_localize_index_flags(runs, manifest, tmp_path, capsys):
    """--index / --nprobe / --nlist reach the index: an IVF visiting every cell finds what
    exact search finds; an unknown preset exits 2 naming the known ones."""
    out, _ = runs
    codebook = out / FUSED
    labels = {"exact": "light-flat", "ivf": "light-ivf-flat-nlist8-nprobe8"}  # provenance in the names
    for name, flags in (("exact", ["--index", "exact"]), ("ivf", ["--index", "ivf", "--nlist", "8", "--nprobe", "8"])):
        assert main(["localize", str(manifest), str(codebook), "--out", str(tmp_path / name), *flags]) == 0
    exact, ivf = (read_records(tmp_path / name / f"records-{labels[name]}.parquet") for name in ("exact", "ivf"))
    assert {r.info["index"] for r in exact} == {"flat"} and {r.info["index"] for r in ivf} == {"ivf-flat"}
    exact_poses, ivf_poses = (read_poses(tmp_path / name / f"results-{labels[name]}.txt") for name in ("exact", "ivf"))
    assert len(exact_poses) >= 3 and ivf_poses.keys() == exact_poses.keys()
    for name, pose in exact_poses.items():  # same matches, same seeded RANSAC: the same poses
        np.testing.assert_allclose(ivf_poses[name].matrix(), pose.matrix(), atol=1e-6)
    assert main(["localize", str(manifest), str(codebook), "--out", str(tmp_path), "--index", "lsh"]) == 2
    assert "unknown index preset 'lsh'" in capsys.readouterr().err


def test_index_flags_override_the_default():
    from argparse import ArgumentParser

    from fuseloc.jobs.cli_options import add_localizer_args, localizer_config
    from fuseloc.pipeline.index import IndexConfig
    from fuseloc.pipeline.localize import localizer_preset

    p = ArgumentParser()
    add_localizer_args(p, preset=None)
    base = localizer_preset("light", index=IndexConfig(nprobe=12))
    assert localizer_config(p.parse_args([]), base) == base
    assert localizer_config(p.parse_args(["--nprobe", "3"]), base).index == IndexConfig(nprobe=3)
    config = localizer_config(p.parse_args(["--index", "ivf-fp16", "--nlist", "256"]), base).index
    assert (config.kind, config.nprobe, config.nlist) == ("ivf-fp16", 32, 256)  # a preset replaces the default
    assert localizer_config(p.parse_args(["--localizer", "heavy-city", "--variant", "light"])) == \
        localizer_preset("light-city")


def test_localization_labels_record_the_index():
    from dataclasses import replace

    from fuseloc.jobs.localize_set import PIPELINE_PRESETS, index_label, localization_label
    from fuseloc.pipeline.hloc_baseline import HierarchicalConfig
    from fuseloc.pipeline.index import IndexConfig
    from fuseloc.pipeline.matchers import MatcherConfig

    assert index_label(IndexConfig()) == index_label(IndexConfig(num_threads=1, device="cpu")) == ""
    assert index_label(IndexConfig(kind="hnsw")) == "-hnsw"
    assert index_label(IndexConfig(kind="ivf-fp16", nlist=256, nprobe=2)) == "-ivf-fp16-nlist256-nprobe2"
    assert PIPELINE_PRESETS["fuseloc-light-covis"].label == "light-covis10"
    assert PIPELINE_PRESETS["fuseloc-heavy-fast"].label == "heavy-covis3-nprobe4"
    heavy = PIPELINE_PRESETS["fuseloc-heavy"].localizer
    labels = [localization_label("fuseloc", replace(heavy, candidates=k, candidate_mode=mode), HierarchicalConfig(),
                                 MatcherConfig()) for k, mode in ((1, "best"), (3, "best"), (3, "merged"))]
    assert labels == ["heavy", "heavy-k3", "heavy-k3merged"]  # runs with other candidates sit side by side


def test_unknown_preset_exits_2(manifest, tmp_path, capsys):
    assert main(["run", str(manifest), "--preset", "fuseloc-huge", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "unknown pipeline preset 'fuseloc-huge'" in err and "fuseloc-heavy" in err


def test_missing_manifest_exits_2(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nowhere" / "dataset.json"), "--out", str(tmp_path)]) == 2
    assert "dataset manifest: no such file" in capsys.readouterr().err


def test_empty_map_without_triangulation_is_a_clear_error(manifest, tmp_path, capsys):
    code = main(["run", str(manifest), "--preset", "vanilla", "--out", str(tmp_path), "--no-triangulate", *SMALL])
    assert code == 2
    assert "has no 3D points and triangulation is disabled" in capsys.readouterr().err
    assert not list(tmp_path.glob("codebook-*"))


def test_codebook_build_rejects_a_map_without_points(runs, manifest, tmp_path, capsys):
    out, _ = runs
    shutil.copytree(out / "features", tmp_path / "features")
    (db_globals,) = out.glob("global-*-db.npz")
    code = main(["codebook", "build", "--model", str(manifest.parent / "model"), "--global-descriptors", str(db_globals),
                 "--feature", "sift", "--max-keypoints", "512", "--resize-max", "640", "--out", str(tmp_path)])
    assert code == 2
    assert "has no 3D points" in capsys.readouterr().err


def test_global_extract_for_queries_uses_the_database_vocabulary(runs, manifest, capsys):
    from fuseloc.storage.codebook_file import read_global_descriptors
    from fuseloc.storage.queries import read_query_list

    out, _ = runs
    args = ["global", "extract", str(manifest), "--preset", "vlad-aliked-16", "--feature", "sift",
            "--max-keypoints", "512", "--resize-max", "640", "--out", str(out)]
    assert main([*args, "--names", "queries", "--overwrite"]) == 0
    path = capsys.readouterr().out.strip().splitlines()[-1]
    assert path.endswith("global-vlad16-sift-k512-r640-queries.npz")
    queries, db = read_global_descriptors(path), read_global_descriptors(out / "global-vlad16-sift-k512-r640-db.npz")
    assert queries.names == [q.name for q in read_query_list(manifest.parent / "queries.txt")]
    assert queries.descriptors.shape == (4, 16 * 128)
    np.testing.assert_allclose(np.linalg.norm(queries.descriptors, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(queries.state["vlad_centroids"], db.state["vlad_centroids"])
    assert queries.meta["config"]["local"] == "sift" and db.meta["images"] == "db"


def test_codebook_build_reads_the_maps_features(runs, tmp_path):
    """`codebook build --model M` takes the feature settings and store from the map.json beside M
    (here SIFT, 512 keypoints at 640 px): no flag repeated, the same codebook as the run's."""
    out, _ = runs
    (model,) = out.glob("map-sift-k512-r640-mnn/model")
    (db_globals,) = out.glob("global-*-db.npz")
    assert main(["codebook", "build", "--model", str(model), "--global-descriptors", str(db_globals), "--out", str(tmp_path)]) == 0
    (built,) = tmp_path.glob("codebook-*.npz")
    assert built.name == FUSED
    ours, runs_own = load_codebook(built), load_codebook(out / built.name)
    np.testing.assert_array_equal(ours.sums, runs_own.sums)
    assert ours.meta["local_features"] == runs_own.meta["local_features"]
