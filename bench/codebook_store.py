"""Codebook store throughput: write, publish, read, verify, and a one-chunk update.

    .venv/bin/python -m bench.codebook_store --points 262144 --dim 128 --chunk 65536

Synthetic sums/counts (storage speed does not depend on what the descriptors mean). Prints
seconds and MB/s per step and the disk use of the version and of the update's new files.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from fuseloc.storage.codebook_store import CodebookStore


def disk_bytes(path: Path, seen: set | None = None) -> int:
    """Bytes of the files below `path`, each inode once (hard-linked chunks count once)."""
    seen = set() if seen is None else seen
    total = 0
    for p in path.rglob("*"):
        st = p.lstat()
        if p.is_file() and st.st_ino not in seen:
            seen.add(st.st_ino)
            total += st.st_size
    return total


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=262144)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--chunk", type=int, default=65536)
    ap.add_argument("--dir", default=None, help="store folder (default: a temp folder)")
    args = ap.parse_args()
    P, D = args.points, args.dim
    rng = np.random.default_rng(0)
    counts = rng.integers(1, 20, P).astype(np.int32)
    sums = (rng.normal(size=(P, D)) * 0.1 * counts[:, None]).astype(np.float32)
    ids = np.arange(P, dtype=np.int64) * 3
    xyz = rng.normal(size=(P, 3))
    raw_mb = (sums.nbytes + P * D * 2 + xyz.nbytes + ids.nbytes + counts.nbytes) / 1e6
    root = Path(args.dir or tempfile.mkdtemp(prefix="fuseloc-bench-store-"))
    store = CodebookStore(root)

    t = time.perf_counter()
    writer = store.begin(P, D, meta={"bench": True}, chunk_points=args.chunk)
    for s, e in writer.chunk_ranges():
        writer.write_range(s, e, point_ids=ids[s:e], xyz=xyz[s:e], sums=sums[s:e], counts=counts[s:e])
    t_write = time.perf_counter() - t
    t = time.perf_counter()
    v1 = writer.publish()
    t_pub = time.perf_counter() - t
    t = time.perf_counter()
    cb = store.open(v1).to_codebook()
    t_read = time.perf_counter() - t
    t = time.perf_counter()
    n = sum(len(part) for part in store.open(v1).iter_chunks(("descriptors",)))
    t_desc = time.perf_counter() - t
    t = time.perf_counter()
    store.open(v1).verify()
    t_verify = time.perf_counter() - t
    assert n == P and np.array_equal(cb.sums, sums)
    v1_dir = root / store.manifest(v1)["data"]
    v1_bytes = disk_bytes(v1_dir)

    t = time.perf_counter()
    up = store.begin_update(v1, P)
    old = up.read_range(0, min(args.chunk, P))
    up.write_range(0, len(old), point_ids=old.point_ids, xyz=old.xyz, sums=old.sums + 0.01, counts=old.counts + 1)
    v2 = up.publish()
    t_update = time.perf_counter() - t
    seen: set = set()
    disk_bytes(v1_dir, seen)
    v2_new = disk_bytes(root / store.manifest(v2)["data"], seen)

    print(f"{P} points x {D}, chunks of {args.chunk} ({len(writer.chunk_ranges())} chunks), raw {raw_mb:.0f} MB, "
          f"cpu_count {os.cpu_count()}")
    print(f"write ranges  {t_write:6.2f} s  {raw_mb / t_write:7.0f} MB/s")
    print(f"publish       {t_pub:6.2f} s")
    print(f"to_codebook   {t_read:6.2f} s  {raw_mb / t_read:7.0f} MB/s")
    print(f"descriptors   {t_desc:6.2f} s  (iter_chunks, fp16 only)")
    print(f"verify        {t_verify:6.2f} s")
    print(f"disk v1       {v1_bytes / 1e6:7.1f} MB ({v1_bytes / 1e6 / raw_mb:.2f} of raw)")
    print(f"update 1 chunk {t_update:5.2f} s, new disk {v2_new / 1e6:.1f} MB ({v2_new / v1_bytes:.1%} of v1)")


if __name__ == "__main__":
    main()
