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
