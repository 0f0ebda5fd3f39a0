"""What checking a codebook version on every load costs (docs/codebook-format.md, "Integrity").

    .venv/bin/python -m bench.codebook_integrity --points 1048576 --dim 128 --chunk 65536

Writes one synthetic version, then times (best of `--repeat`, page cache warm):
- `open`: `CodebookStore.open` (attributes, one listing of the data folder for missing/empty
  chunk files, db_names read and checked);
- `load, checked`: `reader.to_codebook()`, every chunk's CRC-32 checked as it is read;
- `load, unchecked`: the same `to_codebook()` with the checksum comparison switched off (what
  loading cost before: the same zarr reads, no CRC);
- `plain zarr`: the arrays read with zarr alone (no Codebook made);
- `crc only`: CRC-32 of the same bytes already in memory;
- `publish`: `VersionWriter.publish()` of the version, which reads back what the writer wrote,
  and of a second identical version with that read-back switched off.
"""
from __future__ import annotations

import argparse
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np
import zarr

from fuseloc.storage.codebook_store import CodebookStore, VerifiedArray, VersionWriter


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=1 << 20)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--chunk", type=int, default=65536)
    ap.add_argument("--db-images", type=int, default=2000)
    ap.add_argument("--global-dim", type=int, default=4096)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--dir", default=None)
    args = ap.parse_args()
    P, D, M, G = args.points, args.dim, args.db_images, args.global_dim
    rng = np.random.default_rng(0)
    counts = rng.integers(1, 20, P).astype(np.int32)
    sums = (rng.normal(size=(P, D)) * 0.1 * counts[:, None]).astype(np.float32)
    ids = np.arange(P, dtype=np.int64) * 3
    xyz = rng.normal(size=(P, 3))
    names = [f"db/{i:06d}.jpg" for i in range(M)]
    db_global = rng.normal(size=(M, G)).astype(np.float32)
    root = Path(args.dir or tempfile.mkdtemp(prefix="fuseloc-bench-integrity-"))
    store = CodebookStore(root)
    def stage():
        writer = store.begin(P, D, meta={"bench": True}, chunk_points=args.chunk, db_names=names,
                             db_global=db_global)
        for s, e in writer.chunk_ranges():
            writer.write_range(s, e, point_ids=ids[s:e], xyz=xyz[s:e], sums=sums[s:e], counts=counts[s:e])
        return writer

    writer = stage()
    t = time.perf_counter()
    version = writer.publish()
    t_publish = time.perf_counter() - t
    read_back = VersionWriter._check_written
    VersionWriter._check_written = lambda self, chunks: None
    writer = stage()
    t = time.perf_counter()
    store.remove(writer.publish(), force=True)
    t_publish_plain = time.perf_counter() - t
    VersionWriter._check_written = read_back
    data = root / store.manifest(version)["data"]
    group = zarr.open_group(data, mode="r")
    arrays = ("point_ids", "xyz", "sums", "counts", "descriptors", "db_global")
    raw_mb = sum(group[a].nbytes for a in arrays) / 1e6
    num_chunks = -(-P // args.chunk)

    reader = store.open(version)
    t_open = best(lambda: store.open(version), args.repeat)
    t_checked = best(lambda: store.open(version).to_codebook(), args.repeat)
    check = VerifiedArray._check
    VerifiedArray._check = lambda *a: None
    t_unchecked = best(lambda: store.open(version).to_codebook(), args.repeat)
    VerifiedArray._check = check
    t_checked = min(t_checked, best(lambda: store.open(version).to_codebook(), args.repeat))  # interleaved
    t_plain = best(lambda: [group[a][...] for a in arrays] + [group["db_names"][...]], args.repeat)
    loaded = [np.ascontiguousarray(group[a][...]) for a in arrays]
    t_crc = best(lambda: [zlib.crc32(a.data) for a in loaded], args.repeat)
    del reader
    print(f"version: {P} points x {D} (chunks of {args.chunk}: {num_chunks} per array), {M} db images x {G}; "
          f"{raw_mb:.0f} MB decoded")
    print(f"open (listing + db_names):      {t_open * 1e3:8.1f} ms")
    print(f"load, checked (to_codebook):    {t_checked:8.3f} s   {raw_mb / t_checked:7.0f} MB/s")
    print(f"load, unchecked (to_codebook):  {t_unchecked:8.3f} s   {raw_mb / t_unchecked:7.0f} MB/s")
    print(f"plain zarr reads:               {t_plain:8.3f} s   {raw_mb / t_plain:7.0f} MB/s")
    print(f"crc only (bytes in memory):     {t_crc:8.3f} s   {raw_mb / t_crc:7.0f} MB/s")
    print(f"publish, reading back:          {t_publish:8.3f} s   (without: {t_publish_plain:.3f} s)")
    print(f"checking costs {t_checked - t_unchecked:+.3f} s, {100 * (t_checked - t_unchecked) / t_unchecked:+.0f}% "
          "of an unchecked load")


if __name__ == "__main__":
    main()
