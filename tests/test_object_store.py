"""The versioned codebook store on object storage: the store tests of test_codebook_store.py run
again over `s3://` against a real S3-compatible server (moto's server mode on 127.0.0.1, reached
through s3fs and zarr's FsspecStore exactly as a cluster reaches S3 or MinIO) and over `file://`
URLs, plus what only an object store can get wrong: concurrent publishers racing for a version
number (S3 conditional PUT, If-None-Match), several processes writing one staged version, and a
long-lived reader (a Serve replica following the latest version) seeing versions that another
process publishes.

Credentials and endpoint reach s3fs the way the KubeRay manifests pass them: the environment
(AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL), so the spawned worker processes
inherit them. `gs://` goes through the same FsspecRoot with gcsfs; no GCS emulator installs from
PyPI, so it is not exercised here.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from conftest import BUCKET  # noqa: E402  (the session's S3 server lives in conftest.py)

# Every store test that takes the `store` fixture is collected here again, with the fixture
# below: the object-store path passes the same codebook and versioning tests as the local one.
from test_codebook_store import (  # noqa: F401
    CHUNK,
    _write_worker,
    assert_codebooks_equal,
    begin_for,
    make_codebook,
    test_misaligned_and_bad_writes_raise,
    test_publish_is_atomic_and_abort_leaves_nothing,
    test_remove_and_gc,
    test_round_trip_to_codebook,
    test_unknown_version_and_empty_store,
    write_ranges,
)

from fuseloc.storage.codebook_store import CodebookStore

SPAWN = mp.get_context("spawn")  # zarr and s3fs run event-loop threads: never fork them


@pytest.fixture
def s3_url(s3_server):
    """A fresh, empty prefix in the test bucket."""
    return f"s3://{BUCKET}/{uuid.uuid4().hex}/store"


@pytest.fixture(params=["s3", "file"])
def store(request, tmp_path):
    if request.param == "file":
        yield CodebookStore(f"file://{tmp_path / 'store'}")
        return
    url = f"s3://{BUCKET}/{uuid.uuid4().hex}/store"
    request.getfixturevalue("s3_server")
    s = CodebookStore(url)
    yield s
    s.root.remove_tree("")


@pytest.fixture(scope="module")
def pool(s3_server):
    """Two spawned worker processes shared by this module's multi-process tests (spawning costs
    seconds on two cores); started after the S3 environment is set, which they inherit."""
    with SPAWN.Pool(2) as p:
        yield p


def _publish_worker(url: str, staging_id: str) -> str:
    return CodebookStore(url).resume(staging_id).publish()


def _follow_latest(url: str, ready_file: str, want: str, timeout_s: float, poll_s: float = 0.5) -> list[str]:
    """A long-lived reader: one CodebookStore, polled like a Serve replica with follow_latest
    (every poll_s, as tests/test_serving.py's replicas; the service's default is 5 s). Each poll
    is a listing the S3 server in the test process answers while the other version is written."""
    store = CodebookStore(url)
    first = store.versions()
    Path(ready_file).write_text(" ".join(first))
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if store.latest() == want:
            return store.versions()
        time.sleep(poll_s)
    return store.versions()


def test_store_url_kinds(s3_url, tmp_path):
    s3 = CodebookStore(s3_url)
    assert type(s3.root).__name__ == "FsspecRoot" and s3.url == s3_url and not s3.root.supports_links
    local = CodebookStore(f"file://{tmp_path}/a")
    assert type(local.root).__name__ == "LocalRoot" and local.url == str(tmp_path / "a")
    # the create-if-absent the publish step relies on is a real conditional PUT on S3
    assert s3.root.create_exclusive("x.json", b"first") is True
    assert s3.root.create_exclusive("x.json", b"second") is False
    assert s3.root.read_bytes("x.json") == b"first"


def test_processes_write_one_version_and_publishers_race_on_s3(s3_url, pool):
    store = CodebookStore(s3_url)
    shared, other = make_codebook(seed=1), make_codebook(num_points=130, seed=2, tag="2")  # _write_worker: seed 1
    a, b = begin_for(store, shared), begin_for(store, other)
    # two processes write disjoint chunk ranges of one staged version
    ranges = a.chunk_ranges()
    pids = pool.starmap(_write_worker, [(a, 1, ranges[0::2]), (a, 1, ranges[1::2])])
    assert os.getpid() not in pids and a.missing_ranges() == []
    write_ranges(b, other, b.chunk_ranges())
    assert store.versions() == []
    # two processes publish at once: each gets its own number, nobody overwrites anybody
    versions = pool.starmap(_publish_worker, [(s3_url, w.staging_id) for w in (a, b)])
    assert sorted(versions) == store.versions() == ["v000001", "v000002"]
    for v, w, cb in zip(versions, (a, b), (shared, other)):
        assert store.manifest(v)["data"] == f"data/{w.staging_id}"
        assert_codebooks_equal(store.open(v).verify().to_codebook(), cb)
    assert store.staging() == []


def test_long_lived_reader_sees_versions_published_elsewhere(s3_url, pool, tmp_path):
    store = CodebookStore(s3_url)
    v1 = store.write_codebook(make_codebook(seed=1), chunk_points=CHUNK)
    ready = tmp_path / "ready"
    seen = pool.apply_async(_follow_latest, (s3_url, str(ready), "v000002", 30.0))
    deadline = time.time() + 30
    while not ready.exists():
        assert time.time() < deadline, "the reader process did not start"
        time.sleep(0.02)
    assert ready.read_text() == v1  # the reader has listed (and could have cached) the store
    v2 = store.write_codebook(make_codebook(seed=2), chunk_points=CHUNK)
    assert seen.get(60) == [v1, v2]


def test_update_copies_shared_chunks_server_side_and_keeps_parent(s3_url):
    store = CodebookStore(s3_url)
    parent = make_codebook(num_points=150)
    v1 = store.write_codebook(parent, chunk_points=CHUNK)
    fs, root = store.root.fs, store.root.root
    parent_data = f"{root}/{store.manifest(v1)['data']}"
    etags = lambda: {p: i["ETag"] for p, i in fs.find(parent_data, detail=True).items()}  # noqa: E731 (one listing)
    before = etags()

    writer = store.begin_update(v1, 192)  # the last chunk grows from 22 to 64 points
    assert writer.shared_ranges() == [(0, 64), (64, 128)]
    old = writer.read_range(128, 192)
    grown = make_codebook(num_points=192, seed=3)
    ids = np.concatenate([old.point_ids, parent.point_ids[-1] + 1 + np.arange(42)])
    writer.write_range(128, 192, point_ids=ids, xyz=grown.xyz[128:], sums=grown.sums[128:],
                       counts=grown.counts[128:])
    v2 = writer.publish()

    child = store.open(v2).verify().to_codebook()
    assert np.array_equal(child.sums[:128], parent.sums[:128]) and np.array_equal(child.point_ids[:150], parent.point_ids)
    child_data = f"{root}/{store.manifest(v2)['data']}"
    assert fs.cat_file(f"{child_data}/sums/c/0/0") == fs.cat_file(f"{parent_data}/sums/c/0/0")  # copied, same bytes
    fs.invalidate_cache()
    assert etags() == before  # every object of the parent version untouched: bit-identical, never rewritten
