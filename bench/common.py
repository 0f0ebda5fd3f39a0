"""What the benchmarks share: where things are, how many threads they use, how they time and
how they print tables."""
from __future__ import annotations

import os
import statistics
import threading
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FUSELOC_SHARED", ROOT.parent / "shared"))
STRECHA = SHARED / "data" / "strecha"
STRECHA_SCENES = ("fountain-P11", "entry-P10", "Herz-Jesus-P25")


def load_average() -> str:
    """The machine's load when a figure was taken (printed beside every timing)."""
    return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


@dataclass(frozen=True)
class TreeUsage:
    """What a process tree used: peak summed RSS and PSS (bytes), CPU seconds, and the largest
    PSS any one process of it reached (bytes) with that process's name (a Ray worker's is its
    actor or task: `ray::MapWorker`)."""

    peak_rss: int
    peak_pss: int
    cpu_s: float
    peak_process_pss: int = 0
    peak_process: str = ""


class TreeSampler(threading.Thread):
    """Peak summed memory and summed CPU seconds of a process and all its descendants (a local
    Ray cluster's GCS, raylet and workers are its driver's), sampled every `period_s` with psutil.

    Memory is summed two ways. RSS counts a shared page (Ray's object store in /dev/shm, torch's
    libraries) once per process that maps it, so the sum is an upper bound. PSS splits each
    shared page between the processes that map it, so the sum counts it once: the tree's real
    footprint (Linux's /proc/PID/smaps_rollup; elsewhere PSS reads as RSS). CPU time is each
    process's last sample, its reaped children included: a process that lives less than one
    period may be missed, so the figure is a lower bound.
    """

    def __init__(self, pid: int | None = None, period_s: float = 0.25):
        super().__init__(daemon=True)
        import psutil

        self.root = psutil.Process(pid)
        self.period_s = period_s
        self.peak_rss = self.peak_pss = self.peak_process_pss = 0
        self.peak_process = ""
        self._cpu: dict[tuple[int, float], float] = {}
        self._halt = threading.Event()

    def sample(self) -> tuple[int, int]:
        """One sample: (summed RSS, summed PSS) now, bytes; also updates the peaks and CPU."""
        import psutil

        try:
            procs = [self.root, *self.root.children(recursive=True)]
        except psutil.NoSuchProcess:
            return 0, 0
        rss = pss = 0
        for p in procs:
            try:
                with p.oneshot():
                    mem = p.memory_full_info()
                    own = getattr(mem, "pss", mem.rss)
                    rss, pss = rss + mem.rss, pss + own
                    if own > self.peak_process_pss:
                        self.peak_process_pss, self.peak_process = own, p.name()
                    t = p.cpu_times()
                    self._cpu[(p.pid, p.create_time())] = t.user + t.system + t.children_user + t.children_system
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                pass
        self.peak_rss, self.peak_pss = max(self.peak_rss, rss), max(self.peak_pss, pss)
        return rss, pss

    def run(self):
        while not self._halt.is_set():
            self.sample()
            self._halt.wait(self.period_s)

    def stop(self) -> TreeUsage:
        self._halt.set()
        self.join()
        return TreeUsage(self.peak_rss, self.peak_pss, sum(self._cpu.values()), self.peak_process_pss,
                         self.peak_process)


def set_threads(n: int) -> None:
    """One thread count for FAISS, torch and numpy's BLAS (fairness between methods: hloc
    matches with torch, FUSELOC's coarse quantizer and fusion run on numpy)."""
    import faiss
    import torch
    from threadpoolctl import threadpool_limits

    faiss.omp_set_num_threads(n)
    torch.set_num_threads(n)
    threadpool_limits(limits=n, user_api="blas")


def timed(fn, repeat: int):
    """(last result, median wall seconds, median CPU seconds) of `repeat` calls of `fn`."""
    walls, cpus = [], []
    out = None
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return out, statistics.median(walls), statistics.median(cpus)


def markdown_table(head: list[str], rows: list[list[str]]) -> str:
    """A GitHub-markdown table of string cells."""
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
                      *["| " + " | ".join(r) + " |" for r in rows]])


#: bootstrap resamples per interval (the percentile interval's ends move by < 0.5 points between
#: seeds at this count on 110 clusters)
BOOTSTRAP_RESAMPLES = 2000


def bootstrap_interval(numer, denom=None, clusters=None, level: float = 0.95,
                       resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the ratio sum(numer) / sum(denom) (the mean of `numer`
    when `denom` is None): recall is numer = within-threshold flags [N]; precision numer =
    within & localized, denom = localized; a paired difference of two methods numer = a - b.

    `clusters` `[N]` (e.g. the query pose of every query image): whole clusters are resampled,
    with replacement, so queries that share a pose (the conditions of one pose, whose errors go
    together) count as one draw, not as independent samples. Seeded: the same inputs and `seed`
    give the same interval. NaN ends when no resample has a nonzero denominator."""
    import numpy as np

    numer = np.asarray(numer, np.float64)
    denom = np.ones_like(numer) if denom is None else np.asarray(denom, np.float64)
    if numer.shape != denom.shape or numer.ndim != 1:
        raise ValueError(f"numer and denom must be [N] of one length, got {numer.shape} and {denom.shape}")
    if clusters is None:
        clusters = np.arange(len(numer))
    _, c = np.unique(np.asarray(clusters), return_inverse=True)
    k = int(c.max()) + 1 if len(c) else 0
    if k == 0:
        return float("nan"), float("nan")
    num_c, den_c = np.bincount(c, numer, k), np.bincount(c, denom, k)
    idx = np.random.default_rng(seed).integers(0, k, size=(resamples, k))
    num, den = num_c[idx].sum(axis=1), den_c[idx].sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        stats = np.where(den > 0, num / np.where(den > 0, den, 1), np.nan)
    if np.isnan(stats).all():
        return float("nan"), float("nan")
    a = (1 - level) / 2
    lo, hi = np.nanquantile(stats, [a, 1 - a])
    return float(lo), float(hi)
