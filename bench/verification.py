"""Pose verification: fit the score's weights and choose the operating point, on real data.

    .venv/bin/python -m bench.verification --datasets strecha city-small city-small-s1 --fit strecha city-small \
        --figure city-small-s1 docs/figures/verification-pr.png

(docs/verification.md has its output.) Every method of the benchmark (vanilla = local only,
light and heavy with the default fusion, each also with the covisibility vote, and hloc top-10
mutual NN; bench/fuseloc_benchmark.py's setup: SIFT, exact search, RANSAC-PnP at 8 px, at most
10^4 iterations) localizes the queries once with verification at threshold 0, so every pose is
returned and scored and its cues recorded (`pipeline.verification`); a pose is right when it
is within (5 m, 10 deg) of the ground truth. Then:

- the logistic model over the cues is fitted (IRLS, a small L2 penalty, sign constraints) on
  the `--fit` datasets' poses of every method, pooled (without `--fit`: the shipped weights);
- the operating point is the highest threshold at which no method of the fit datasets loses
  more than 2 points of recall at (0.25 m, 2 deg) (`--threshold` reports another);
- printed: median cues of right and wrong poses, precision and recall of every method
  unverified and verified, what the wrong poses left are, and the lowest threshold that would
  give every method 95 % precision. Datasets not in `--fit` are held out: their rows measure
  the chosen point, they do not choose it.

Datasets and caches as in bench/fuseloc_benchmark.py (`OUT/<dataset>/`, rendered and extracted
on first use: city-small takes ~30 min of SIFT on the shared 2-core machine; the runs of this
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
MAX_RECALL_DROP = 0.02  # of the recall at (0.25 m, 2 deg), against the unverified run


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


#: the sign each weight must have (bias free): more inliers, a higher inlier ratio and a wider
#: coverage never lower the score, a larger reprojection error never raises it
SIGNS = (0, 1, 1, 1, -1)


def fit_logistic(samples: list[Sample], l2: float = 1e-2, iterations: int = 100) -> np.ndarray:
    """Weights w minimising the logistic loss of right/wrong over the scored samples plus
    l2 * |w[1:]|^2 (Newton's method / IRLS), with the signs of SIGNS: a weight fitted with the
    wrong sign (cues are correlated: coverage grows with the inlier count) is fixed at 0 and
    the rest refitted."""
    scored = [s for s in samples if s.cues is not None]
    X = np.stack([features(s.cues) for s in scored])
    y = np.array([s.right for s in scored], dtype=np.float64)
    free = np.ones(X.shape[1], dtype=bool)
    while True:
        w = np.zeros(X.shape[1])
        A = X[:, free]
        penalty = l2 * np.diag([0.0 if j == 0 else 1.0 for j in np.flatnonzero(free)])
        v = np.zeros(A.shape[1])
        for _ in range(iterations):
            p = 1 / (1 + np.exp(-A @ v))
            grad = A.T @ (p - y) + 2 * penalty @ v
            hess = A.T @ (A * (p * (1 - p))[:, None]) + 2 * penalty
            step = np.linalg.solve(hess, grad)
            v -= step
            if np.abs(step).max() < 1e-9:
                break
        w[free] = v
        wrong = [j for j, sign in enumerate(SIGNS) if sign and free[j] and np.sign(w[j]) == -sign]
        if not wrong:
            return w
        free[wrong[0]] = False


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


def operating_point(samples: list[Sample], weights, max_recall_drop: float = MAX_RECALL_DROP) -> float:
    """The highest score threshold (to 0.01) at which no method of any dataset loses more than
    `max_recall_drop` of its recall at (0.25 m, 2 deg) against the unverified run: the most
    precision the recall bar allows."""
    best = 0.0
    for t in np.round(np.arange(0.0, 1.0, 0.01), 2):
        if all(rates(g, weights, 0.0)[3] - rates(g, weights, t)[3] <= max_recall_drop + 1e-9
               for g in groups(samples).values()):
            best = float(t)
        else:
            break
    return best


def precision_point(samples: list[Sample], weights) -> float | None:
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


def wrong_kinds(samples: list[Sample], weights, threshold: float) -> str:
    """What the wrong poses returned at `threshold` are, per dataset: a camera turned by a
    multiple of 90 deg (within 5 deg) and metres away is one placed in front of a copy of the
    facade design it sees, on the same street (0 deg) or another (90, 180 deg)."""
    lines = []
    for dataset in dict.fromkeys(s.dataset for s in samples):
        wrong = [s for s in samples if s.dataset == dataset and s.cues is not None and not s.right
                 and score_cues(s.cues, weights) >= threshold]
        turned = [s for s in wrong if min(abs(s.r_err - a) for a in (0, 90, 180)) <= 5]
        far = [s.t_err for s in turned]
        lines.append(f"{dataset}: {len(wrong)} wrong poses returned at {threshold:g} over all methods, {len(turned)} "
                     f"of them turned by 0, 90 or 180 deg (+-5)"
                     + (f" at {min(far):.0f}-{max(far):.0f} m" if far else "")
                     + f"; {sum(s.t_err > 200 for s in wrong)} more than 200 m off")
    return "\n".join(lines)


def plot_curves(samples: list[Sample], weights, threshold: float, dataset: str, path: Path,
                methods=("vanilla", "heavy", "hloc")) -> Path:
    """Precision-recall over the score threshold of `methods` on `dataset` (pipeline.viz)."""
    from fuseloc.pipeline.evaluation import DEFAULT_THRESHOLDS, ScoreCurve
    from fuseloc.pipeline.viz import plot_precision_recall

    curves = {}
    for (d, method), g in groups(samples).items():
        if d != dataset or method not in methods:
            continue
        scored = [s for s in g if s.cues is not None]
        curves[method] = ScoreCurve(np.array([score_cues(s.cues, weights) for s in scored]),
                                    np.array([s.t_err for s in scored]), np.array([s.r_err for s in scored]),
                                    len(g), (DEFAULT_THRESHOLDS[0], DEFAULT_THRESHOLDS[-1]), threshold)
    return plot_precision_recall(curves, path, title=f"{dataset}: precision-recall over the verification score "
                                                     f"(dots: the operating point {threshold:g})")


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
    ap.add_argument("--figure", nargs=2, metavar=("DATASET", "PNG"), default=None,
                    help="draw the precision-recall curves of vanilla, heavy and hloc on DATASET into PNG")
    ap.add_argument("--threshold", type=float, default=None,
                    help="report this operating point (default: choose it, see operating_point)")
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
    else:
        print("shipped weights:", SCORE_WEIGHTS)
    chosen = args.threshold
    if chosen is None:
        chosen = operating_point(fit or samples, weights)
        print(f"operating point ({'fit datasets' if fit else 'all datasets'}: the highest threshold losing at most "
              f"{100 * MAX_RECALL_DROP:g} points of recall at 0.25m/2° for every method): {chosen:.2f}")
    print("lowest threshold giving every method >= 95 % precision: fit datasets", precision_point(fit, weights)
          if fit else "-", "/ all datasets", precision_point(samples, weights), "\n")
    print(table(samples, weights, [chosen]))
    print()
    print(wrong_kinds(samples, weights, 0.0))
    print(wrong_kinds(samples, weights, chosen))
    print()
    print(table(samples, weights, CANDIDATES))
    if args.figure:
        print("wrote", plot_curves(samples, weights, chosen, args.figure[0], Path(args.figure[1])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
