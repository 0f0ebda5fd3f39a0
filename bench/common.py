"""What the benchmarks share: where things are, how many threads they use, how they time and
how they print tables."""
from __future__ import annotations

import os
import statistics
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FUSELOC_SHARED", ROOT.parent / "shared"))
STRECHA = SHARED / "data" / "strecha"
STRECHA_SCENES = ("fountain-P11", "entry-P10", "Herz-Jesus-P25")


def load_average() -> str:
    """The machine's load when a figure was taken (printed beside every timing)."""
    return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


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
