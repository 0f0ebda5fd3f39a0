"""The reduce stage: each task owns disjoint chunk-aligned point ranges, sums only its ranges'
partial files and writes them with `VersionWriter.write_range`.

A reducer holds one range at a time (`[chunk_points x D]` float64 sums plus the file being
read), so memory does not grow with the map. Ranges the staged version already records as
written are skipped, which is what makes a killed reduce resumable. Ray's `groupby` /
`map_groups` are not used: the first materialises its input in the object store, the second
needs each group in one worker's memory (docs/dependencies.md).
"""
from __future__ import annotations

import logging
import time

import numpy as np
from tqdm import tqdm

from ...core.codebook import CodebookError
from .spill import SpillDir, read_partials

logger = logging.getLogger(__name__)


def reduce_range(writer, spill: SpillDir, k: int, start: int, stop: int) -> dict:
    """Sum range k's partials ([start, stop) of the dense point index) and write it.

    Checks that every point has observations and, where the point table has them, that the
    counts equal the expected track lengths (a lost or doubled shard cannot go unnoticed).
    Returns {"range", "points", "observations", "files", "seconds"}.
    """
    t0 = time.perf_counter()
    n, dim = stop - start, writer.dim
    table = spill.load_points(k)
    if len(table["point_ids"]) != n:
        raise CodebookError(f"point table of range {k} has {len(table['point_ids'])} points, expected {n}")
    sums = np.zeros((n, dim), np.float64)  # float64: the order partials arrive in does not matter
    counts = np.zeros(n, np.int64)
    files = spill.partial_files(k)
    for offsets, cnt, part in read_partials(files, dim):
        if len(offsets) and offsets[-1] - offsets[0] + 1 == len(offsets) and np.all(np.diff(offsets) == 1):
            # a run of consecutive points (offsets increase): a slice add, no gather/scatter
            sums[offsets[0]:offsets[-1] + 1] += part
            counts[offsets[0]:offsets[-1] + 1] += cnt
        else:
            sums[offsets] += part  # offsets are unique within a file
            counts[offsets] += cnt
    expected = table.get("expected_counts")
    skipped = spill.skipped_counts(k, n)  # observations of unreadable images the user chose to skip
    if expected is not None and not np.array_equal(counts + skipped, expected):
        bad = int(np.flatnonzero(counts != expected)[0])
        raise CodebookError(
            f"range {k}: point {table['point_ids'][bad]} has {counts[bad]} fused observations but its track has "
            f"{expected[bad]} (spill folder {spill.root} is inconsistent: delete it and rebuild)")
    if counts.min(initial=1) < 1:
        bad = int(np.argmin(counts))
        why = " left: all of them are in skipped images" if skipped[bad] else "s"
        raise CodebookError(f"point {table['point_ids'][bad]} has no observation{why} (range {k})")
    writer.write_range(start, stop, point_ids=table["point_ids"], xyz=table["xyz"], sums=sums.astype(np.float32),
                       counts=counts.astype(np.int32))
    return {"range": k, "points": n, "observations": int(counts.sum()), "files": len(files),
            "seconds": time.perf_counter() - t0}


def _reduce_task(store_url: str, staging_id: str, spill_root: str, ranges: list[tuple[int, int, int]]) -> list[dict]:
    """Ray task body: the writer is re-opened by its staging id in the worker process."""
    from ...storage.codebook_store import CodebookStore

    writer = CodebookStore(store_url).resume(staging_id)
    spill = SpillDir(spill_root)
    return [reduce_range(writer, spill, k, start, stop) for k, start, stop in ranges]


def run_reduce(writer, store_url: str, spill: SpillDir, num_tasks: int | None = None, cpus_per_task: float = 1.0,
               progress: bool = True, max_retries: int = 3) -> dict:
    """Reduce every range the staged version lacks, in Ray tasks; returns throughput figures.

    The missing ranges are dealt round-robin to `num_tasks` tasks (None: 2 per cluster CPU), so
    each task owns a disjoint set of whole chunks; Ray runs as many at once as CPUs allow. A
    task whose worker dies is re-run up to `max_retries` times (a range write is idempotent).
    """
    import ray

    all_ranges = writer.chunk_ranges()
    index = {r: k for k, r in enumerate(all_ranges)}
    todo = [(index[r], *r) for r in writer.missing_ranges()]
    skipped = len(all_ranges) - len(todo)
    if skipped:
        logger.info("reduce: %d of %d ranges already written, skipped", skipped, len(all_ranges))
    if not todo:
        return {"ranges": 0, "skipped_ranges": skipped, "observations": 0, "seconds": 0.0}
    if num_tasks is None:
        num_tasks = max(1, 2 * int(ray.cluster_resources().get("CPU", 1)))
    # Small tasks (a few ranges each) keep the progress bar moving and a failure cheap to redo.
    num_tasks = max(num_tasks, -(-len(todo) // 8))
    groups = [todo[i::num_tasks] for i in range(min(num_tasks, len(todo)))]
    task = ray.remote(num_cpus=cpus_per_task, max_retries=max_retries)(_reduce_task)
    t0 = time.perf_counter()
    pending = [task.remote(store_url, writer.staging_id, str(spill.root), g) for g in groups]
    observations = points = 0
    with tqdm(total=len(todo), desc="reduce", unit="range", disable=not progress) as bar:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for stats in ray.get(done[0]):
                observations += stats["observations"]
                points += stats["points"]
                bar.update(1)
    seconds = time.perf_counter() - t0
    logger.info("reduce: %d ranges, %d points, %d observations in %.1f s (%.0f observations/s)",
                len(todo), points, observations, seconds, observations / max(seconds, 1e-9))
    return {"ranges": len(todo), "skipped_ranges": skipped, "points": points, "observations": observations,
            "seconds": seconds}
