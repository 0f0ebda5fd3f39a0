"""`fuseloc codebook versions|verify|gc|export|import` through the command line's entry point
(`fuseloc.jobs.cli.main`), on a store folder on disk and on a real S3 API (moto's server on
127.0.0.1, reached through s3fs as in tests/test_object_store.py): exit codes and what the
commands print. The codebooks are test_codebook_store's synthetic ones (chunks of 128 points).
"""
from __future__ import annotations

import json
import uuid

import pytest
import zarr
from conftest import BUCKET
from test_codebook_store import assert_codebooks_equal, begin_for, make_codebook, write_ranges

from fuseloc.jobs.cli import main
from fuseloc.storage.codebook_file import load_codebook, save_codebook
from fuseloc.storage.codebook_store import CodebookStore

ORPHAN = "data/s20200101T000000Z-0badc0de"  # what a job killed in 2020 between two writes leaves
CHUNK = 128  # few chunks: every S3 request costs


@pytest.fixture(params=["disk", "s3"])
def store_url(request, tmp_path):
    if request.param == "disk":
        return str(tmp_path / "store")
    request.getfixturevalue("s3_server")
    return f"s3://{BUCKET}/{uuid.uuid4().hex}/store"


@pytest.fixture
def npz(tmp_path):
    """Two reference codebooks (.npz): 200 points (2 store chunks), 100 points (1 chunk)."""
    return {name: save_codebook(make_codebook(num_points=n, seed=seed, tag=name), tmp_path / f"{name}.npz")
            for name, (seed, n) in {"a": (0, 200), "b": (1, 100)}.items()}


def cli(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _corrupt(store_url, version, array, start, stop, value):
    """Silent corruption: chunk rows rewritten through zarr (a valid encoding of other values)."""
    store = CodebookStore(store_url)
    group = zarr.open_group(store.root.zarr_store(store.manifest(version)["data"], read_only=False), mode="r+")
    group[array][start:stop] = value


def test_store_commands(store_url, npz, tmp_path, capsys):
    """One store's life: import, list, export, verify (intact, then corrupt), gc (dry run, then
    for real: an old version, a build killed before publishing, a crash leftover). One flow per
    backend, as every S3 request costs."""
    code, out, err = cli(capsys, "codebook", "import", npz["a"], store_url, "--chunk-points", CHUNK)
    assert code == 0 and out.strip() == "v000001", err
    code, out, err = cli(capsys, "codebook", "import", npz["b"], store_url, "--chunk-points", CHUNK,
                         "--parent", "v000001")
    assert code == 0 and out.strip() == "v000002", err

    # versions: the table and its JSON
    code, out, _ = cli(capsys, "codebook", "versions", store_url)
    assert code == 0
    header, *rows = [line.split() for line in out.strip().splitlines()]
    assert header == ["version", "points", "dim", "observations", "feature", "global", "fusion", "parent", "published"]
    a, b = load_codebook(npz["a"]), load_codebook(npz["b"])
    assert rows[0][:4] == ["v000001", "200", "16", str(int(a.counts.sum()))]
    assert rows[1][:4] == ["v000002", "100", "16", str(int(b.counts.sum()))]
    assert [r[6:8] for r in rows] == [[a.meta["fusion_tag"], "-"], [b.meta["fusion_tag"], "v000001"]]
    listed = json.loads(cli(capsys, "codebook", "versions", store_url, "--json")[1])
    assert [(r["version"], r["points"], r["dim"], r["parent"], r["error"]) for r in listed] == \
        [("v000001", 200, 16, None, None), ("v000002", 100, 16, "v000001", None)]
    assert all(r["published"].endswith("Z") for r in listed)

    # export: a version, byte for byte the codebook imported
    code, out, _ = cli(capsys, "codebook", "export", store_url, tmp_path / "v1.npz", "--version", "v000001")
    assert code == 0 and out.strip() == str(tmp_path / "v1.npz")
    assert_codebooks_equal(load_codebook(tmp_path / "v1.npz"), a)

    # verify: intact, then one chunk silently changed
    code, out, err = cli(capsys, "codebook", "verify", store_url)
    assert code == 0 and out.splitlines() == ["v000001: ok", "v000002: ok"] and "2 of 2 version(s) intact" in err
    _corrupt(store_url, "v000001", "counts", CHUNK, 200, 99)
    code, out, err = cli(capsys, "codebook", "verify", store_url)
    lines = out.splitlines()
    assert code == 1 and "1 of 2 version(s) intact" in err
    assert lines[0] == "v000001: CORRUPT" and f"chunk 1 (points {CHUNK}-200)" in lines[1]
    assert lines[-1] == "v000002: ok"
    code, _, err = cli(capsys, "codebook", "verify", store_url, "--version", "v000009")
    assert code == 2 and "no codebook version 'v000009'" in err and "v000001, v000002" in err

    # gc: garbage only by default; with --keep and --stale-staging, what the dry run listed
    store = CodebookStore(store_url)
    cb = make_codebook(num_points=50, seed=5)
    writer = begin_for(store, cb)                        # a build killed after its first range:
    write_ranges(writer, cb, writer.chunk_ranges()[:1])  # staged, never published
    store.root.write_atomic(f"{ORPHAN}/zarr.json", b"{}")  # data no version or staging references
    data_before = set(store.root.list("data"))
    code, out, err = cli(capsys, "codebook", "gc", store_url, "--dry-run")
    assert code == 0 and out.splitlines() == [f"would remove unreferenced {ORPHAN}"] and "dry run" in err
    argv = ["codebook", "gc", store_url, "--keep", "1", "--stale-staging", "0"]
    code, planned, err = cli(capsys, *argv, "--dry-run")
    assert code == 0 and planned.splitlines() == [
        "would remove version v000001", f"would remove staged version {writer.staging_id} (begun, never published)",
        f"would remove unreferenced {ORPHAN}"]
    assert store.versions() == ["v000001", "v000002"] and store.staging() == [writer.staging_id]
    assert set(store.root.list("data")) == data_before  # the dry runs removed nothing

    code, out, err = cli(capsys, *argv)
    assert code == 0 and out == planned.replace("would remove", "removed") and "removed 3 item(s)" in err
    assert store.versions() == ["v000002"] and store.staging() == []
    assert store.root.list("data") == [store.manifest("v000002")["data"].split("/")[-1]]
    code, out, err = cli(capsys, "codebook", "gc", store_url)
    assert code == 0 and out == "" and "nothing to remove" in err
    assert cli(capsys, "codebook", "verify", store_url)[:2] == (0, "v000002: ok\n")
    code, _, err = cli(capsys, "codebook", "export", store_url, tmp_path / "x.npz", "--version", "v000001")
    assert code == 2 and "no codebook version 'v000001'" in err
    code, _, err = cli(capsys, "codebook", "gc", store_url, "--keep", "0")
    assert code == 2 and "--keep must be >= 1" in err


def test_store_commands_refuse_what_is_not_a_store(tmp_path, npz, capsys):
    code, _, err = cli(capsys, "codebook", "versions", tmp_path / "missing")
    assert code == 2 and "no such codebook store folder" in err
    code, _, err = cli(capsys, "codebook", "verify", npz["a"])
    assert code == 2 and "a codebook file, not a codebook store folder" in err
    (tmp_path / "empty").mkdir()
    code, _, err = cli(capsys, "codebook", "gc", tmp_path / "empty")
    assert code == 2 and "not a codebook store" in err
    code, _, err = cli(capsys, "codebook", "import", tmp_path / "missing.npz", tmp_path / "store")
    assert code == 2 and "no such codebook file" in err and not (tmp_path / "store").exists()
    with pytest.raises(SystemExit) as e:  # the old name of --global-descriptors fails, naming the new one
        main(["codebook", "build", "--model", str(tmp_path), "--global", str(npz["a"]), "--out", str(tmp_path)])
    assert e.value.code == 2 and "--global was renamed --global-descriptors" in capsys.readouterr().err
