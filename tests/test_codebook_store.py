"""The versioned Zarr codebook store: range writes from several processes, atomic publish,
resume, copy-on-write updates, removal, and readers that never see a partial version.

Real zarr files (and fsspec's real `memory://` filesystem where marked). The codebook contents
are synthetic (random sums and counts, a real random-0 truncation state): this tests the storage
format, not the method; the equality with the reference builder's output is field by field.
"""
from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zarr

from fuseloc.core.codebook import Codebook
from fuseloc.core.errors import ShapeError
from fuseloc.pipeline.codebook import codebook_fuser
from fuseloc.pipeline.fusion import FusionConfig, TruncationConfig, make_truncation
from fuseloc.storage.codebook_file import load_codebook, save_codebook
from fuseloc.storage.codebook_store import (
    CodebookStore,
    CodebookStoreError,
    CorruptVersionError,
    EmptyStoreError,
    IncompleteVersionError,
    MisalignedRangeError,
    StagingNotFound,
    VersionNotFound,
    export_codebook,
    import_codebook,
)
from fuseloc.storage.codebook_store.layout import POINT_ARRAYS, chunk_key

P, D, M, G, CHUNK = 300, 16, 5, 32, 64  # 5 chunks, the last one 44 points
SPAWN = mp.get_context("spawn")  # zarr runs an event-loop thread: never fork it


def make_codebook(num_points=P, seed=0, tag="base") -> Codebook:
    rng = np.random.default_rng(seed)
    counts = rng.integers(1, 7, num_points).astype(np.int32)
    sums = (rng.normal(size=(num_points, D)) * counts[:, None]).astype(np.float32)
    config = FusionConfig(lambda_=0.5)
    trunc = make_truncation(TruncationConfig("random-0"), G, D)
    return Codebook(
        point_ids=np.sort(rng.choice(100 * num_points, num_points, replace=False)).astype(np.int64),
        xyz=rng.normal(size=(num_points, 3)) * 10,
        descriptors=(sums / counts[:, None].astype(np.float32)).astype(np.float16),
        sums=sums, counts=counts,
        db_image_names=np.array([f"db/{i:04d}.jpg" for i in range(M)]),
        db_global=rng.normal(size=(M, G)).astype(np.float32),
        truncation_state=trunc.state(),
        global_state={"vocabulary": rng.normal(size=(4, 8)).astype(np.float32)},
        meta={"format": "fuseloc-codebook", "version": 1, "fusion": config.to_dict(), "fusion_tag": config.tag,
              "tag": tag, "num_observations": int(counts.sum())},
    )


def begin_for(store: CodebookStore, cb: Codebook, **kw):
    return store.begin(cb.num_points, cb.dim, meta=cb.meta, chunk_points=CHUNK, db_names=cb.db_image_names,
                       db_global=cb.db_global,
                       transform_arrays={"truncation": cb.truncation_state, "global_state": cb.global_state}, **kw)


def write_ranges(writer, cb: Codebook, ranges):
    for start, stop in ranges:
        writer.write_range(start, stop, point_ids=cb.point_ids[start:stop], xyz=cb.xyz[start:stop],
                           sums=cb.sums[start:stop], counts=cb.counts[start:stop])


def assert_codebooks_equal(a: Codebook, b: Codebook):
    for name in ("point_ids", "xyz", "descriptors", "sums", "counts", "db_image_names", "db_global"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    for part in ("truncation_state", "global_state"):
        sa, sb = getattr(a, part), getattr(b, part)
        assert sa.keys() == sb.keys(), part
        for k in sa:
            assert sa[k].shape == sb[k].shape and np.array_equal(sa[k], sb[k]), (part, k)
    assert a.meta == b.meta


def file_digest(path: Path) -> dict[str, tuple[str, int]]:
    """relative file -> (content hash, inode) for every file below `path`."""
    out = {}
    for p in sorted(path.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(path))] = (hashlib.md5(p.read_bytes()).hexdigest(), p.stat().st_ino)
    return out


@pytest.fixture(params=["local", "memory"])
def store(request, tmp_path):
    if request.param == "local":
        yield CodebookStore(tmp_path / "store")
        return
    url = f"memory://fuseloc-test-{uuid.uuid4().hex}"
    s = CodebookStore(url)
    yield s
    s.root.remove_tree("")


@pytest.fixture
def local_store(tmp_path):
    return CodebookStore(tmp_path / "store")


# ----------------------------------------------------------------------------- processes


def _write_worker(writer, cb_seed, ranges):
    write_ranges(writer, make_codebook(seed=cb_seed), ranges)
    return os.getpid()


def _killed_worker(writer, ranges_done, partial):
    """Write some chunks, start another one without finishing it, then die like a killed job."""
    cb = make_codebook()
    write_ranges(writer, cb, ranges_done)
    start, stop = partial
    writer.group["sums"][start:stop] = np.full((stop - start, D), 7.0, np.float32)  # no marker
    os._exit(9)


def _reader_loop(url, stop_file, progress_file):
    """Open the latest version over and over until stop_file appears; return what was seen."""
    store = CodebookStore(url)
    seen, opens = [], 0
    while not os.path.exists(stop_file):
        try:
            r = store.open()
        except EmptyStoreError:
            continue
        r.verify()  # every chunk matches the checksums recorded at publish
        cb = r.to_codebook()
        assert r.num_points == len(cb.point_ids) == int(r.meta["tag"])
        assert cb.meta["num_observations"] == int(cb.counts.sum())
        expected = make_codebook(num_points=r.num_points, seed=r.num_points, tag=str(r.num_points))
        assert np.array_equal(cb.sums, expected.sums) and np.array_equal(cb.point_ids, expected.point_ids)
        seen.append(r.version)
        opens += 1
        Path(progress_file + ".tmp").write_text(f"{opens} {r.version}")
        os.replace(progress_file + ".tmp", progress_file)
    return seen


# ----------------------------------------------------------------------------- tests


def test_round_trip_to_codebook(store):
    cb = make_codebook()
    version = store.write_codebook(cb, chunk_points=CHUNK)
    assert store.versions() == [version] and store.latest() == version
    reader = store.open()
    assert (reader.version, reader.num_points, reader.dim, reader.chunk_points) == (version, P, D, CHUNK)
    assert reader.descriptors.dtype == np.float16 and reader.descriptors.shape == (P, D)
    assert reader.descriptors.chunks == (CHUNK, D)  # chunked along points only
    back = reader.verify().to_codebook()
    assert_codebooks_equal(back, cb)
    # the query side rebuilds exactly the fusion the map was built with
    q_local, q_global = np.random.default_rng(1).normal(size=(3, D)), np.random.default_rng(2).normal(size=G)
    assert np.array_equal(codebook_fuser(back)(q_local, q_global), codebook_fuser(cb)(q_local, q_global))
    chunks = list(reader.iter_chunks())
    assert [(c.start, c.stop) for c in chunks] == [(0, 64), (64, 128), (128, 192), (192, 256), (256, 300)]
    assert np.array_equal(np.concatenate([c.descriptors for c in chunks]), cb.descriptors)
    assert chunks[0].sums is None  # only the arrays asked for are read


def test_npz_stages_and_corruption_detection(tmp_path):
    cb = make_codebook()
    url = tmp_path / "store"
    version = import_codebook(save_codebook(cb, tmp_path / "in.npz"), url, chunk_points=CHUNK)
    out = export_codebook(url, tmp_path / "out.npz")
    assert out == tmp_path / "out.npz"
    assert_codebooks_equal(load_codebook(out), cb)
    # a chunk changed behind the store's back no longer matches the checksums of its version
    store = CodebookStore(url)
    group = zarr.open_group(url / store.manifest(version)["data"], mode="r+")
    group["counts"][70] += 1
    with pytest.raises(CorruptVersionError, match=r"chunk 1 \(points 64-128\)"):
        store.open().verify()


def test_two_processes_write_disjoint_ranges(local_store):
    cb = make_codebook()
    writer = begin_for(local_store, cb)
    ranges = writer.chunk_ranges()
    with SPAWN.Pool(2) as pool:
        pids = pool.starmap(_write_worker, [(writer, 0, ranges[0::2]), (writer, 0, ranges[1::2])])
    assert len(set(pids)) == 2 and os.getpid() not in pids
    assert writer.missing_ranges() == [] and local_store.versions() == []
    version = writer.publish()
    back = local_store.open(version).verify().to_codebook()
    assert_codebooks_equal(back, cb)
    means = cb.sums / cb.counts[:, None]
    assert np.allclose(back.descriptors.astype(np.float64), means, rtol=1e-3, atol=1e-3)  # fp16 rounding


def test_misaligned_and_bad_writes_raise(store):
    cb = make_codebook()
    writer = begin_for(store, cb)
    for start, stop in [(1, 64), (0, 100), (64, 65), (256, 299), (0, 301), (-64, 0)]:
        with pytest.raises(MisalignedRangeError, match="chunk-aligned"):
            writer.write_range(start, stop, point_ids=cb.point_ids[:1], xyz=cb.xyz[:1], sums=cb.sums[:1],
                               counts=cb.counts[:1])
    with pytest.raises(ShapeError):  # wrong descriptor dimension
        writer.write_range(0, 64, point_ids=cb.point_ids[:64], xyz=cb.xyz[:64], sums=cb.sums[:64, :8],
                           counts=cb.counts[:64])
    with pytest.raises(ShapeError, match="at least one"):
        writer.write_range(0, 64, point_ids=cb.point_ids[:64], xyz=cb.xyz[:64], sums=cb.sums[:64],
                           counts=np.zeros(64, np.int32))
    with pytest.raises(ShapeError, match="increasing"):
        writer.write_range(0, 64, point_ids=cb.point_ids[:64][::-1], xyz=cb.xyz[:64], sums=cb.sums[:64],
                           counts=cb.counts[:64])
    assert writer.completed_ranges() == []
    write_ranges(writer, cb, [(0, 128), (256, 300)])  # several whole chunks at once, and the short last one
    assert writer.missing_ranges() == [(128, 192), (192, 256)]


def test_publish_is_atomic_and_abort_leaves_nothing(store):
    cb = make_codebook()
    writer = begin_for(store, cb)
    write_ranges(writer, cb, writer.chunk_ranges()[:3])
    with pytest.raises(IncompleteVersionError, match="2 of 5"):
        writer.publish()
    assert store.versions() == [] and store.latest() is None
    with pytest.raises(EmptyStoreError, match="no published codebook version"):
        store.open()
    assert store.staging() == [writer.staging_id]
    writer.abort()
    assert store.staging() == [] and store.root.list("data") == [] and store.versions() == []
    # a complete one becomes visible only at publish, then in one step
    writer = begin_for(store, cb)
    write_ranges(writer, cb, writer.chunk_ranges())
    assert store.versions() == []
    version = writer.publish()
    assert store.versions() == [version] and store.staging() == []
    with pytest.raises(StagingNotFound):
        store.resume(writer.staging_id)


def test_resume_after_kill_writes_only_missing_ranges(local_store):
    cb = make_codebook()
    writer = begin_for(local_store, cb)
    ranges = writer.chunk_ranges()
    proc = SPAWN.Process(target=_killed_worker, args=(writer, ranges[:2], ranges[2]))
    proc.start()
    proc.join(60)
    assert proc.exitcode == 9
    assert local_store.versions() == []

    resumed = local_store.resume(writer.staging_id)
    assert resumed.completed_ranges() == ranges[:2]
    assert resumed.missing_ranges() == ranges[2:]  # the half-written chunk counts as missing
    data = Path(local_store.url) / resumed.data_path
    files = [data / name / chunk_key(name, k) for name in POINT_ARRAYS for k in (0, 1)]
    before = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in files}  # chunks 0 and 1 of every array
    write_ranges(resumed, cb, resumed.missing_ranges())
    version = resumed.publish()
    assert {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in before} == before  # not rewritten
    assert_codebooks_equal(local_store.open(version).verify().to_codebook(), cb)


@pytest.mark.parametrize("kind", ["local", "memory"])
def test_update_shares_chunks_and_keeps_parent_bit_identical(kind, tmp_path):
    url = str(tmp_path / "store") if kind == "local" else f"memory://fuseloc-test-{uuid.uuid4().hex}"
    store = CodebookStore(url)
    parent_cb = make_codebook()
    v1 = store.write_codebook(parent_cb, chunk_points=CHUNK)
    parent_dir = Path(url) / store.manifest(v1)["data"]
    before = file_digest(parent_dir) if kind == "local" else None

    new_p = 350  # 50 new points: chunk 4 grows from 44 to 64 points, chunk 5 is new
    child_cb = make_codebook(num_points=new_p, seed=5)
    writer = store.begin_update(v1, new_p)
    assert writer.shared_ranges() == [(0, 64), (64, 128), (128, 192), (192, 256)]
    assert writer.missing_ranges() == [(256, 320), (320, 350)]
    # expected child: the parent's points, chunk 1 touched by new observations, 50 new points
    exp = {k: getattr(parent_cb, k).copy() for k in ("point_ids", "xyz", "sums", "counts")}
    delta = np.random.default_rng(9).normal(size=(64, D)).astype(np.float32)
    old = writer.read_range(64, 128)
    assert np.array_equal(old.sums, parent_cb.sums[64:128])
    new_ids = parent_cb.point_ids[-1] + 1 + np.arange(50)
    exp["sums"][64:128] += delta
    exp["counts"][64:128] += 1
    exp = {k: np.concatenate([v, getattr(child_cb, k)[:50] if k != "point_ids" else new_ids]) for k, v in exp.items()}
    writer.write_range(64, 128, point_ids=old.point_ids, xyz=old.xyz, sums=old.sums + delta, counts=old.counts + 1)
    tail = writer.read_range(256, 320)
    assert len(tail) == 44  # the parent's rows only
    for start, stop in writer.missing_ranges():
        writer.write_range(start, stop, **{k: v[start:stop] for k, v in exp.items()})
    v2 = writer.publish()
    assert store.versions() == [v1, v2]

    child = store.open(v2).verify()
    assert child.parent == v1
    got = child.to_codebook()
    for k, v in exp.items():
        assert np.array_equal(getattr(got, k), v), k
    assert np.array_equal(got.descriptors, (exp["sums"] / exp["counts"][:, None].astype(np.float32)).astype(np.float16))
    assert got.meta["num_observations"] == int(exp["counts"].sum())
    assert_codebooks_equal(store.open(v1).verify().to_codebook(), parent_cb)  # parent unchanged
    if kind == "local":
        assert file_digest(parent_dir) == before  # bit-identical, same files
        child_dir = Path(url) / store.manifest(v2)["data"]
        ino = lambda d, k: (d / "sums" / "c" / str(k) / "0").stat().st_ino  # noqa: E731
        assert [ino(child_dir, k) == ino(parent_dir, k) for k in range(4)] == [True, False, True, True]
        assert (parent_dir / "sums/c/0/0").stat().st_nlink == 2  # hard link, no copy
    else:
        store.root.remove_tree("")


def test_remove_and_gc(store):
    versions = [store.write_codebook(make_codebook(seed=s), chunk_points=CHUNK) for s in range(3)]
    assert store.versions() == versions == ["v000001", "v000002", "v000003"]
    with pytest.raises(CodebookStoreError, match="latest"):
        store.remove(versions[-1])
    store.remove(versions[0])
    assert store.versions() == versions[1:]
    with pytest.raises(VersionNotFound):
        store.open(versions[0])
    # a crashed job's leftovers: an unpublished data folder without staging record, and an active staging
    orphan = begin_for(store, make_codebook())
    store.root.remove_tree(f"staging/{orphan.staging_id}")
    active = begin_for(store, make_codebook())
    assert store.gc(keep=1) == [versions[1]]
    assert len(store.root.list("data")) == 3  # the orphan is too young to be sure it is one
    assert store.gc(keep=1, orphan_age_s=-1) == []
    assert store.versions() == [versions[2]]
    assert sorted(store.root.list("data")) == sorted([store.manifest(versions[2])["data"].split("/")[1],
                                                      active.staging_id])
    assert_codebooks_equal(store.open().verify().to_codebook(), make_codebook(seed=2))
    assert store.gc(keep=1, stale_staging_s=-1) == [] and store.staging() == []
    assert store.write_codebook(make_codebook(), chunk_points=CHUNK) == "v000004"  # ids never reused
    with pytest.raises(CodebookStoreError):
        store.gc(keep=0)


def test_unknown_version_and_empty_store(store):
    with pytest.raises(EmptyStoreError, match="empty store"):
        store.open()
    assert store.versions() == [] and store.latest() is None
    v = store.write_codebook(make_codebook(), chunk_points=CHUNK)
    with pytest.raises(VersionNotFound, match=f"v000042.*published: {v}"):
        store.open("v000042")
    with pytest.raises(VersionNotFound):
        store.open("../../etc")
    with pytest.raises(StagingNotFound, match="no staged"):
        store.resume("s-nope")


def test_readers_never_see_a_partial_version(local_store, tmp_path):
    stop_file, progress = str(tmp_path / "stop"), tmp_path / "progress"

    def reader_state() -> tuple[int, str | None]:
        text = progress.read_text() if progress.exists() else ""
        return (int(text.split()[0]), text.split()[1]) if text.count(" ") == 1 else (0, None)

    def wait_for(condition):
        deadline = time.time() + 20
        while not condition(*reader_state()):
            assert time.time() < deadline, "the reader process stopped making progress"
            time.sleep(0.005)

    published = []
    with SPAWN.Pool(1) as pool:
        seen = pool.apply_async(_reader_loop, (local_store.url, stop_file, str(progress)))
        for p in [130, 200, 257, 330]:
            cb = make_codebook(num_points=p, seed=p, tag=str(p))
            writer = begin_for(local_store, cb)
            ranges = writer.chunk_ranges()
            write_ranges(writer, cb, ranges[: len(ranges) // 2])
            if published:  # the reader opens (and checks) the previous version while this one is half written
                opens = reader_state()[0]
                wait_for(lambda n, v: n >= opens + 2)
            write_ranges(writer, cb, ranges[len(ranges) // 2:])
            published.append(writer.publish())
            wait_for(lambda n, v: v == published[-1])
        Path(stop_file).touch()
        seen = seen.get(60)  # re-raises any failed check of the reader
    assert set(seen) == set(published) == set(local_store.versions())
    assert seen == sorted(seen)  # latest only moves forward
