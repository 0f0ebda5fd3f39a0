"""Bring your own data in two commands: a COLMAP text model of your own (here: SIFT at 1024
keypoints / 800 px, triangulated from a real Strecha scene, so its points2D are not the
run's features), its images, an hloc query list and ground truth.

    fuseloc dataset create --model MODEL --images IMAGES --queries queries.txt --ground-truth gt.txt --out DATA
    fuseloc run DATA/dataset.json --out RUN

The run attaches its own features to the model's observations by itself and localizes as well
as the same scene imported with `fuseloc dataset import-strecha`. That reference run (one per
module) is also the one `fuseloc run --config` reproduces here from the config.json it wrote.
"""
from __future__ import annotations

import json
import shutil

import pycolmap
import pytest

from fuseloc.core.errors import FormatError
from fuseloc.jobs.cli import build_parser, main
from fuseloc.pipeline.features.registry import default_config
from fuseloc.pipeline.matchers import MatcherConfig
from fuseloc.pipeline.triangulation import triangulate_map
from fuseloc.storage.manifest import create_manifest, load_manifest
from fuseloc.storage.strecha import import_strecha

# the run's features: cheap SIFT, not the model's (SIFT 1024 at 800 px)
RUN = ["--preset", "fuseloc-light", "--feature", "sift", "--max-keypoints", "512", "--resize-max", "640",
       "--vlad-clusters", "16", "--no-plots"]


@pytest.fixture(scope="module")
def yours(strecha_root, tmp_path_factory):
    """Somebody's SfM output: a text model with 3D points, the images, a query list, ground truth."""
    out = tmp_path_factory.mktemp("byod")
    imported = load_manifest(import_strecha(strecha_root / "fountain-P11", out / "imported")).resolve()
    model = triangulate_map(imported.images, imported.model, default_config("sift", resize_max=800),
                            MatcherConfig("mnn"), out / "sfm")
    text = out / "yours" / "sparse"
    text.mkdir(parents=True)
    pycolmap.Reconstruction(str(model)).write_text(str(text))
    assert (text / "points3D.txt").is_file() and not (text.parent / "map.json").exists()
    return {"out": out, "imported": imported, "model": text}


@pytest.fixture(scope="module")
def reference(yours):
    """The same scene the project's way: import-strecha, then run (triangulates from the poses).
    What it wrote is read here, before any test touches the run folder."""
    out = yours["out"] / "reference"
    assert main(["run", str(yours["imported"].source), "--out", str(out), *RUN]) == 0
    (run_dir,) = [p for p in out.iterdir() if (p / "config.json").is_file()]
    return {"out": out, "run_dir": run_dir, "summary": json.loads((run_dir / "summary.json").read_text()),
            "config": json.loads((run_dir / "config.json").read_text()),
            "results": (run_dir / "results-light.txt").read_text()}


def test_two_commands_map_and_localize_your_model(yours, reference, capsys):
    out, imp = yours["out"], yours["imported"]
    data = out / "data"
    assert main(["dataset", "create", "--model", str(yours["model"]), "--images", str(imp.images),
                 "--queries", str(imp.queries), "--ground-truth", str(imp.ground_truth), "--out", str(data)]) == 0
    manifest = data / "dataset.json"
    assert json.loads(manifest.read_text())["model"] == "../yours/sparse"  # relative to the manifest
    assert main(["run", str(manifest), "--out", str(out / "run"), *RUN]) == 0
    (attached,) = (out / "run").glob("attach-sift-k512-r640-r5/model")  # our features on your observations
    assert pycolmap.Reconstruction(str(attached)).num_points3D() > 100
    (summary,) = (out / "run").glob("light-*/summary.json")
    byod = json.loads(summary.read_text())

    # the same scene the project's way: import-strecha, then run (triangulates from the poses)
    assert reference["run_dir"].name.startswith("light-")
    ref = reference["summary"]
    assert byod["num_queries"] == ref["num_queries"] == 4
    assert byod["recall"] == ref["recall"] and byod["recall"][0] >= 0.75, (byod["recall"], ref["recall"])


def test_create_checks_every_path(yours, tmp_path):
    imp = yours["imported"]
    with pytest.raises(FormatError, match="model"):
        create_manifest(tmp_path, tmp_path / "nothing", imp.images, imp.queries)
    with pytest.raises(FormatError, match="images"):
        create_manifest(tmp_path, yours["model"], tmp_path / "no-images", imp.queries)
    bad = tmp_path / "queries.txt"
    bad.write_text(imp.queries.read_text().replace("fountain-P11/images/0001.jpg", "fountain-P11/images/9999.jpg"))
    with pytest.raises(FormatError, match="not under"):
        create_manifest(tmp_path, yours["model"], imp.images, bad)
    assert main(["dataset", "create", "--model", str(tmp_path / "nothing"), "--images", str(imp.images),
                 "--out", str(tmp_path / "x")]) == 2


# ----------------------------------------------------------------------------- run --config


def test_run_config_reproduces_the_run(reference, tmp_path, capsys):
    """`fuseloc run --config` reads back the config.json the reference run wrote: the recorded
    manifest and configuration, the same run folder, the same results."""
    out, run_dir, recorded, first = reference["out"], reference["run_dir"], reference["config"], reference["results"]
    shutil.copy(run_dir / "config.json", tmp_path / "config.json")
    shutil.rmtree(run_dir)

    # no MANIFEST, no preset, no flags: the recorded manifest and configuration, the same run folder
    capsys.readouterr()
    assert main(["run", "--config", str(tmp_path / "config.json"), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == str(run_dir / "summary.json")
    assert json.loads((run_dir / "config.json").read_text()) == recorded
    assert (run_dir / "results-light.txt").read_text() == first

    # flags apply on top of the recorded configuration, as on top of a preset
    from fuseloc.jobs.run_cli import run_config_from_args

    args = build_parser().parse_args(["run", "--config", str(tmp_path), "--localizer", "heavy", "--lambda", "0.3"])
    manifest, config = run_config_from_args(args)
    assert manifest == recorded["manifest"] and config.localizer.variant == "heavy" and config.fusion.lambda_ == 0.3
    assert config.feature.name == "sift" and config.global_descriptor.num_clusters == 16

    code = main(["run", "--config", str(tmp_path / "config.json"), "--preset", "vanilla", "--out", str(out)])
    assert code == 2 and "give --config or --preset, not both" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text('{"config": {"feature": {"nam": "sift"}}}')
    assert main(["run", "--config", str(tmp_path / "bad.json"), "--out", str(out)]) == 2
    assert "run configuration" in capsys.readouterr().err
