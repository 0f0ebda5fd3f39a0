"""Pose verification: fit the score's weights and choose the operating point, on real data.

    .venv/bin/python -m bench.verification --datasets strecha city-small --fit strecha city-small --out outputs/bench
    .venv/bin/python -m bench.verification --datasets strecha city-small city-small-s1 --fit strecha city-small

Every method of the benchmark (vanilla = local only, light and heavy with the default fusion,
each also with the covisibility vote, and hloc top-10 mutual NN; bench/fuseloc_benchmark.py's
setup: SIFT, exact search, RANSAC-PnP at 8 px, at most 10^4 iterations) localizes the queries
with verification at threshold 0, so every pose is returned and scored and its cues recorded
(`pipeline.verification`). A pose is labelled right when it is within (5 m, 10 deg) of the
ground truth. The logistic model over the cues is fitted (IRLS, a small L2 penalty) on the
`--fit` datasets' poses of every method, pooled; then, with those weights, precision and recall
of each method are printed unverified (threshold 0) and at each candidate threshold, and the
lowest threshold at which every method of the fit datasets reaches 95 % precision. Datasets
not in `--fit` are held out: their rows measure the chosen point, they do not choose it.

Datasets and caches as in bench/fuseloc_benchmark.py (`OUT/<dataset>/`; the runs of this
script go to `OUT/<dataset>/verify/`).
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bench.common import ROOT
from bench.fuseloc_benchmark import COVIS, DATASETS, INDEX, POSE, prepare_dataset
from fuseloc.core.geometry import pose_error
from fuseloc.jobs.localize_set import build_codebook_stage, localize_queries, records_path
from fuseloc.pipeline.evaluation import PRECISION_THRESHOLD, scored_pose
from fuseloc.pipeline.fusion import DEFAULT_FUSION, FusionConfig
from fuseloc.pipeline.localize import LocalizerConfig
from fuseloc.pipeline.verification import CUES, SCORE_WEIGHTS, VerificationConfig, score_cues

logger = logging.getLogger("verification_bench")

SCORED = VerificationConfig(threshold=0.0)  # every pose returned, scored, its cues recorded
#: (method, fusion, variant, covisibility); None variant: hloc
METHODS = [
    ("vanilla", FusionConfig(lambda_=1.0), "light", None),
    ("vanilla +covis", FusionConfig(lambda_=1.0), "light", COVIS),
    ("light", DEFAULT_FUSION, "light", None),
    ("heavy", DEFAULT_FUSION, "heavy", None),
    ("light +covis", DEFAULT_FUSION, "light", COVIS),
    ("heavy +covis", DEFAULT_FUSION, "heavy", COVIS),
    ("hloc", FusionConfig(lambda_=1.0), None, None),
]
FINE = (0.25, 2.0)
CANDIDATES = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
TARGET_PRECISION = 0.95


@dataclass
class Sample:
    """One query of one run: its cues and errors (None: no pose at all)."""

    dataset: str
    method: str
    name: str
    cues: dict | None
    t_err: float
    r_err: float

    @property
    def right(self) -> bool:
        return self.t_err <= PRECISION_THRESHOLD[0] and self.r_err <= PRECISION_THRESHOLD[1]

    @property
    def fine(self) -> bool:
        return self.t_err <= FINE[0] and self.r_err <= FINE[1]


def run_methods(name: str, out_root: Path) -> list[Sample]:
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses
    from fuseloc.storage.records import read_records

    ds = prepare_dataset(name, out_root)
    gt = read_poses(load_manifest(ds.manifest).resolve().ground_truth)
    samples = []
    for method, fusion, variant, covis in METHODS:
        codebook = build_codebook_stage(ds.model, ds.base.feature, ds.features, ds.db_globals, fusion, ds.out)
        run_dir = ds.out / "verify" / method.replace(" +", "-")
        label = "hloc" if variant is None else variant
        results = run_dir / f"results-{label}.txt"
        if not records_path(results).is_file():
            if variant is None:
                localize_queries(ds.manifest, codebook, None, run_dir, "hloc", feature_dir=ds.features,
                                 global_dir=ds.out, label=label, matcher_config=ds.base.matcher,
                                 hloc_config=replace(ds.base.hloc, pose=POSE, verification=SCORED))
            else:
                config = LocalizerConfig(variant=variant, pose=POSE, index=INDEX, covisibility=covis,
                                         verification=SCORED)
                localize_queries(ds.manifest, codebook, config, run_dir, feature_dir=ds.features, global_dir=ds.out,
                                 label=label)
        records = {r.name: r for r in read_records(records_path(results))}
        for q, pose_gt in sorted(gt.items()):
            r = records.get(q)
            pose = None if r is None else scored_pose(r)
            if pose is None:
                samples.append(Sample(name, method, q, None, math.inf, math.inf))
                continue
            t, rot = pose_error(pose, pose_gt)
            samples.append(Sample(name, method, q, r.info["verification"]["cues"], t, rot))
    return samples


def features(cues: dict) -> np.ndarray:
    return np.array([1.0, math.log(max(cues["inliers"], 1)), cues["inlier_ratio"], cues["coverage"],
                     cues["reprojection"]])


def fit_logistic(samples: list[Sample], l2: float = 1e-2, iterations: int = 50) -> np.ndarray:
    """Weights w minimising the logistic loss of right/wrong over the scored samples plus
    l2 * |w[1:]|^2 (Newton's method / IRLS)."""
    scored = [s for s in samples if s.cues is not None]
    X = np.stack([features(s.cues) for s in scored])
    y = np.array([s.right for s in scored], dtype=np.float64)
    w = np.zeros(X.shape[1])
    penalty = l2 * np.diag([0.0] + [1.0] * (X.shape[1] - 1))
    for _ in range(iterations):
        p = 1 / (1 + np.exp(-X @ w))
        grad = X.T @ (p - y) + 2 * penalty @ w
        hess = X.T @ (X * (p * (1 - p))[:, None]) + 2 * penalty
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w


def rates(samples: list[Sample], weights, threshold: float) -> tuple[int, int, float, float, float]:
    """(returned, queries, precision, recall fine, recall coarse) at `threshold`."""
    n = len(samples)
    kept = [s for s in samples if s.cues is not None and score_cues(s.cues, weights) >= threshold]
    right = sum(s.right for s in kept)
    precision = right / len(kept) if kept else math.nan
    return len(kept), n, precision, sum(s.fine for s in kept) / n, right / n


def groups(samples: list[Sample]) -> dict[tuple[str, str], list[Sample]]:
    out: dict[tuple[str, str], list[Sample]] = {}
    for s in samples:
        out.setdefault((s.dataset, s.method), []).append(s)
    return out


def operating_point(samples: list[Sample], weights) -> float | None:
    """The lowest score threshold (to 0.01) at which every method of every dataset reaches
    TARGET_PRECISION (None: none does)."""
    for t in np.round(np.arange(0.0, 1.0, 0.01), 2):
        if all(not rates(g, weights, t)[2] < TARGET_PRECISION for g in groups(samples).values()):
            return float(t)
    return None


def table(samples: list[Sample], weights, thresholds) -> str:
    head = ["dataset", "method", "unverified: localized", "precision", "0.25m/2°", "5m/10°"]
    for t in thresholds:
        head += [f"s>={t:g}: localized", "precision", "0.25m/2°", "5m/10°"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (dataset, method), g in groups(samples).items():
        cells = [dataset, method]
        for t in (0.0, *thresholds):
            k, n, p, rf, rc = rates(g, weights, t)
            cells += [f"{k}/{n}", "n/a" if math.isnan(p) else f"{100 * p:.1f}", f"{100 * rf:.1f}", f"{100 * rc:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def cue_table(samples: list[Sample]) -> str:
    """Median cues of right and wrong scored poses per dataset."""
    lines = ["| dataset | poses | " + " | ".join(f"{c} (right / wrong)" for c in CUES) + " |",
             "|" + "---|" * (2 + len(CUES))]
    for dataset in dict.fromkeys(s.dataset for s in samples):
        scored = [s for s in samples if s.dataset == dataset and s.cues is not None]
        right = [s for s in scored if s.right]
        wrong = [s for s in scored if not s.right]
        cells = [dataset, f"{len(right)} right, {len(wrong)} wrong"]
        for c in CUES:
            med = [np.median([s.cues[c] for s in part]) if part else math.nan for part in (right, wrong)]
            cells.append(" / ".join(f"{m:.3g}" for m in med))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["strecha", "city-small"], choices=DATASETS)
    ap.add_argument("--fit", nargs="*", default=None, choices=DATASETS,
                    help="datasets the weights are fitted and the threshold chosen on (default: no fit, "
                         "the shipped SCORE_WEIGHTS)")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    samples = [s for name in args.datasets for s in run_methods(name, args.out)]
    print(cue_table(samples), "\n")
    weights = np.array(SCORE_WEIGHTS)
    fit = [s for s in samples if s.dataset in (args.fit or [])]
    if fit:
        weights = fit_logistic(fit)
        print("fitted weights (bias, log inliers, inlier_ratio, coverage, reprojection):",
              "(" + ", ".join(f"{w:.2f}" for w in weights) + ")")
        print("operating point on the fit datasets (every method >= 95 % precision):", operating_point(fit, weights))
    else:
        print("shipped weights:", SCORE_WEIGHTS)
    print("operating point over all datasets given:", operating_point(samples, weights), "\n")
    print(table(samples, weights, CANDIDATES[:4]))
    print()
    print(table(samples, weights, CANDIDATES[4:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
