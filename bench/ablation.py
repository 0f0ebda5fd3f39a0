"""Lambda and truncation ablations of FUSELOC (the paper's Figures 5 and 6), on the benchmark's caches.

On the benchmark scenes (the default fusion is chosen here, issue 17):

    .venv/bin/python -m bench.ablation --datasets small-bench small-bench-s1 --docs docs/ablation.md --figures docs/figures

runs a grid of lambda (GRID_LAMBDAS) x truncation (GRID_TRUNCATIONS: random-0, pca, pcaw), unit
norm, through the `fuseloc-light` and `fuseloc-heavy` presets' own localizers (run folders
`fuseloc-<variant>-<fusion tag>`, shared with bench/fuseloc_benchmark.py), and reports recall and
precision pooled over the scenes with 95 % bootstrap intervals, with a figure
(ablation-grid.png). The results and findings are in docs/ablation.md.

The earlier sweep, one seed of the small city and Strecha:

    .venv/bin/python -m bench.ablation --datasets city-small strecha-hard --out outputs/bench \\
        --docs docs/ablation.md --figures docs/figures

Reuses bench/fuseloc_benchmark.py's datasets, map, features, global descriptors (VLAD-64 over
SIFT), pose setup and scoring; every stage reuses what is on disk under `OUT/<dataset>/` (the
benchmark's folders), so only new codebooks and localizations cost time.

- Lambda ablation: lambda in 0.1 ... 1.0, light and heavy, with the paper's formula
  (`FusionConfig(lambda_=l)`) and with the truncated global rescaled to unit norm
  (`global_scale="unit"`), truncation `random-0`. lambda = 1 is the local-only codebook (the
  same for both scalings and variants: one run).
- Truncation ablation: `random-0`, `first`, `center`, `last`, `gaussian-0`, `pca`, light and
  heavy, at unit scaling lambda = 0.7 (the benchmark's best city setting) and, with
  `--truncation-paper`, at the paper's scaling lambda = 0.5 (the paper's setting).

Index: city-small searches with `IndexConfig(kind="ivf-flat", nprobe=32)`, measured to give
flat search's localization recall on this codebook (bench/index_localization.py,
pipeline/index.py's docstring); re-checked here on the 6 settings that have a flat run (paper
l0.5, unit l0.5, unit l0.7; light and heavy): identical recall at (0.25 m, 2 deg) in 5, one query
fewer (20.8 vs 21.9 %) for light unit l0.5 (RANSAC sees different matches). Its run folders carry
`-ivf32` (`light-ivf32-fuse-...`) so they never mix with the benchmark's flat runs. Where the
benchmark's flat run of a setting exists, it is reused instead (same recall). Strecha uses flat
search (`fuseloc_benchmark.INDEX`), sharing the benchmark's folders.

Recall is at (0.25 m, 2 deg) unless said otherwise; references: local-only (lambda = 1) and
hloc (top-10 retrieval + mutual NN, the benchmark's `hloc-top10-mnn` run).

Measured 2026-12-14 15:03-15:15 UTC, 716 s wall for the whole sweep (city-small 615 s,
strecha-hard 101 s; load average 2.4-2.9 on the shared 2-core machine); recall (%) at
(0.25 m, 2 deg), one seed:

city-small (96 queries), lambda, truncation random-0; local-only (lambda = 1) 30.2, hloc (top-10, MNN) 33.3.

    | lambda | light paper | heavy paper | light unit | heavy unit |
    |---|---|---|---|---|
    | 0.1 | 17.7 | 30.2 | 0.0 | 0.0 |
    | 0.2 | 28.1 | 36.5 | 0.0 | 1.0 |
    | 0.3 | 30.2 | 34.4 | 3.1 | 15.6 |
    | 0.4 | 30.2 | 33.3 | 11.5 | 25.0 |
    | 0.5 | 30.2 | 31.2 | 21.9 | 31.2 |
    | 0.6 | 30.2 | 30.2 | 24.0 | 33.3 |
    | 0.7 | 30.2 | 30.2 | 29.2 | 37.5 |
    | 0.8 | 30.2 | 30.2 | 30.2 | 33.3 |
    | 0.9 | 30.2 | 30.2 | 30.2 | 30.2 |
    | 1 | 30.2 | 30.2 | 30.2 | 30.2 |

city-small, truncations (unit l0.7 and paper l0.5):

    | truncation | light unit l0.7 | heavy unit l0.7 | light paper l0.5 | heavy paper l0.5 |
    |---|---|---|---|---|
    | random-0 | 29.2 | 37.5 | 30.2 | 31.2 |
    | first | 28.1 | 31.2 | 30.2 | 32.3 |
    | center | 21.9 | 32.3 | 31.2 | 30.2 |
    | last | 26.0 | 35.4 | 30.2 | 31.2 |
    | gaussian-0 | 28.1 | 35.4 | 16.7 | 31.2 |
    | pca | 31.2 | 36.5 | 31.2 | 31.2 |

strecha-hard (15 queries); local-only (lambda = 1) 93.3, hloc (top-10, MNN) 100.0.

    | lambda | light paper | heavy paper | light unit | heavy unit |
    |---|---|---|---|---|
    | 0.1 | 86.7 | 86.7 | 0.0 | 0.0 |
    | 0.2 | 93.3 | 100.0 | 0.0 | 20.0 |
    | 0.3 | 93.3 | 93.3 | 26.7 | 60.0 |
    | 0.4 | 93.3 | 93.3 | 73.3 | 80.0 |
    | 0.5 | 93.3 | 93.3 | 93.3 | 93.3 |
    | 0.6 | 93.3 | 93.3 | 93.3 | 100.0 |
    | 0.7 | 93.3 | 93.3 | 93.3 | 100.0 |
    | 0.8 | 93.3 | 93.3 | 93.3 | 93.3 |
    | 0.9 | 93.3 | 93.3 | 93.3 | 93.3 |
    | 1 | 93.3 | 93.3 | 93.3 | 93.3 |

    | truncation | light unit l0.7 | heavy unit l0.7 | light paper l0.5 | heavy paper l0.5 |
    |---|---|---|---|---|
    | random-0 | 93.3 | 100.0 | 93.3 | 93.3 |
    | first | 86.7 | 100.0 | 93.3 | 93.3 |
    | center | 93.3 | 100.0 | 93.3 | 93.3 |
    | last | 93.3 | 93.3 | 93.3 | 93.3 |
    | gaussian-0 | 93.3 | 93.3 | 80.0 | 86.7 |
    | pca | 93.3 | 100.0 | 93.3 | 86.7 |

Tables, figures and findings: docs/ablation.md, docs/figures/ablation-{lambda,truncation}.png;
the raw numbers: OUT/ablation.json.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from bench.fuseloc_benchmark import (  # noqa: E402
    BENCH_SCENES,
    DATASETS,
    INDEX,
    POSE,
    ROOT,
    BenchDataset,
    _score,
    bench_config,
    interval_cells,
    prepare_bench_scene,
    prepare_dataset,
    run_folder,
    write_with_notes,
)
from fuseloc.jobs.localize_set import (  # noqa: E402
    build_codebook_stage,
    localize_queries,
    records_path,
)
from fuseloc.pipeline.evaluation import Evaluation, threshold_label  # noqa: E402
from fuseloc.pipeline.fusion import FusionConfig, TruncationConfig  # noqa: E402
from fuseloc.pipeline.index import IndexConfig  # noqa: E402
from fuseloc.pipeline.localize import LocalizerConfig  # noqa: E402

logger = logging.getLogger("ablation")

LAMBDAS = tuple(round(0.1 * i, 1) for i in range(1, 11))
TRUNCATIONS = ("random-0", "first", "center", "last", "gaussian-0", "pca")
SCALES = ("paper", "unit")
VARIANTS = ("light", "heavy")
#: (index, run-folder suffix) per dataset; IVF-32 = flat's localization recall on the city
INDEXES: dict[str, tuple[IndexConfig, str]] = {
    "city-small": (IndexConfig(kind="ivf-flat", nprobe=32), "-ivf32"),
    "strecha": (INDEX, ""),
    "strecha-hard": (INDEX, ""),
}


def fusion_for(lambda_: float, scale: str, truncation: str = "random-0") -> FusionConfig:
    """lambda = 1 is local-only whatever the scaling: one codebook (`fuse-l1-random-0`)."""
    if lambda_ == 1.0:
        return FusionConfig(lambda_=1.0)
    return FusionConfig(lambda_=lambda_, truncation=TruncationConfig(truncation),
                        global_scale="unit" if scale == "unit" else "none")


def localize_setting(ds: BenchDataset, fusion: FusionConfig, variant: str) -> Evaluation:
    """Codebook of `fusion` (built or reused) + localization with `variant` (run or reused);
    the benchmark's flat run is reused where it exists, else the dataset's index is used."""
    index, suffix = INDEXES[ds.name]
    variant = "light" if fusion.lambda_ == 1.0 else variant  # heavy = light without a global part
    flat = ds.out / f"{variant}-{fusion.tag}" / f"results-{variant}.txt"
    run_dir = ds.out / f"{variant}{suffix}-{fusion.tag}"
    results = run_dir / f"results-{variant}.txt"
    if records_path(flat).is_file():
        results = flat
    elif not records_path(results).is_file():
        t = time.perf_counter()
        codebook = build_codebook_stage(ds.model, ds.base.feature, ds.features, ds.db_globals, fusion, ds.out)
        t_cb = time.perf_counter() - t
        config = LocalizerConfig(variant=variant, pose=POSE, index=index)
        localize_queries(ds.manifest, codebook, config, run_dir, feature_dir=ds.features, global_dir=ds.out,
                         label=variant)
        logger.info("%s %s %s: codebook %.0f s, localization %.0f s", ds.name, variant, fusion.tag, t_cb,
                    time.perf_counter() - t - t_cb)
    e, _ = _score(ds.manifest, results)
    logger.info("%s %s %s: recall %s", ds.name, variant, fusion.tag, [f"{x:.1f}" for x in e.recall_percent])
    return e


# ----------------------------------------------------------------------------- benchmark scenes


#: the grid of the benchmark scenes (unit-norm global: the paper's scaling is inert here)
GRID_LAMBDAS = (0.5, 0.6, 0.7, 0.8, 0.9)
GRID_TRUNCATIONS = ("random-0", "pca", "pcaw")


def localize_preset_setting(ds: BenchDataset, fusion: FusionConfig, variant: str) -> Evaluation:
    """The pipeline preset `fuseloc-<variant>` as a user gets it (its localizer, verification
    and RANSAC) on the codebook of `fusion`: run folder `fuseloc-<variant>-<fusion tag>`, run
    once and reused. lambda = 1 is the benchmark's own local-only run."""
    if fusion.lambda_ == 1.0:
        label, config = "local-only", bench_config("vanilla", None)
    else:
        label, config = f"fuseloc-{variant}", bench_config(f"fuseloc-{variant}", None)
    run_dir = ds.out / run_folder(label, fusion)
    results = run_dir / f"results-{label}.txt"
    if not records_path(results).is_file():
        t = time.perf_counter()
        codebook = build_codebook_stage(ds.model, ds.base.feature, ds.features, ds.db_globals, fusion, ds.out)
        localize_queries(ds.manifest, codebook, config.localizer, run_dir, config.method, feature_dir=ds.features,
                         global_dir=ds.out, label=label)
        logger.info("%s %s %s: %.0f s", ds.name, label, fusion.tag, time.perf_counter() - t)
    return _score(ds.manifest, results)[0]


def grid_ablation(names, out_root: Path, lambdas=GRID_LAMBDAS, truncations=GRID_TRUNCATIONS,
                  variants=VARIANTS) -> dict:
    """{"settings": {(variant, truncation, lambda): {scene: Evaluation}}, "local-only": {scene:
    Evaluation}} over the datasets `names` (the benchmark's caches under `out_root`)."""
    scenes = {name: prepare_bench_scene(name, out_root) if name in BENCH_SCENES else prepare_dataset(name, out_root)
              for name in names}
    grid = {"settings": {}, "local-only": {n: localize_preset_setting(ds, FusionConfig(lambda_=1.0), "light")
                                            for n, ds in scenes.items()}}
    for truncation in truncations:
        for lambda_ in lambdas:
            for variant in variants:
                grid["settings"][(variant, truncation, lambda_)] = {
                    n: localize_preset_setting(ds, fusion_for(lambda_, "unit", truncation), variant)
                    for n, ds in scenes.items()}
    return grid


def _pooled(evaluations: dict[str, Evaluation]) -> list[str]:
    """Recall cells and precision, pooled over the scenes, with 95 % bootstrap intervals."""
    return interval_cells([(e, scene + "/", None) for scene, e in evaluations.items()])


def format_grid_table(grid: dict) -> str:
    """Rows (truncation, lambda); per variant: recall at (0.25 m, 2 deg) and precision, pooled
    over the scenes with intervals, and the recall of each scene alone."""
    from bench.common import markdown_table

    variants = list(dict.fromkeys(v for v, _, _ in grid["settings"]))
    scenes = list(grid["local-only"])
    head = ["truncation", "lambda"]
    for v in variants:
        head += [f"{v}: 0.25m/2°", f"{v}: precision", f"{v}: " + " / ".join(scenes)]
    rows = []
    for t, l in dict.fromkeys((t, l) for _, t, l in grid["settings"]):
        row = [t, f"{l:g}"]
        for v in variants:
            evs = grid["settings"][(v, t, l)]
            cells = _pooled(evs)
            row += [cells[0], cells[-1], " / ".join(f"{100 * e.recall[0]:.1f}" for e in evs.values())]
        rows.append(row)
    local = grid["local-only"]
    cells = _pooled(local)
    rows.append(["local-only", "1"] + [cells[0], cells[-1], " / ".join(f"{100 * e.recall[0]:.1f}" for e in local.values())]
                + ["", "", ""] * (len(variants) - 1))
    return markdown_table(head, rows)


def plot_grid(grid: dict, path: Path) -> Path:
    """Recall at (0.25 m, 2 deg) against lambda, pooled over the scenes, one panel per variant,
    one line per truncation with its 95 % interval shaded; local-only as a reference."""
    from bench.fuseloc_benchmark import _parse_cell
    from fuseloc.pipeline.viz import _save

    variants = list(dict.fromkeys(v for v, _, _ in grid["settings"]))
    fig, axes = _figure(len(variants))
    local, (llo, lhi) = _parse_cell(_pooled(grid["local-only"])[0])
    for ax, v in zip(axes, variants):
        for i, t in enumerate(dict.fromkeys(t for _, t, _ in grid["settings"])):
            ls = sorted(l for vv, tt, l in grid["settings"] if (vv, tt) == (v, t))
            cells = [_parse_cell(_pooled(grid["settings"][(v, t, l)])[0]) for l in ls]
            ax.plot(ls, [c[0] for c in cells], "-o", ms=4, color=f"C{i}", label=f"truncation {t}")
            ax.fill_between(ls, [c[1][0] for c in cells], [c[1][1] for c in cells], color=f"C{i}", alpha=0.15)
        ax.axhline(local, color="0.4", ls=":", label="local-only (lambda = 1)")
        ax.axhspan(llo, lhi, color="0.4", alpha=0.08)
        ax.set_title(f"fuseloc-{v}, {' + '.join(grid['local-only'])}")
        ax.set_xlabel("lambda (weight of the local descriptor)")
        ax.set_ylabel("recall at 0.25 m / 2° (%)")
        ax.grid(alpha=0.3)
    _legend(fig, axes[0])
    return _save(fig, path)


def hloc_evaluation(ds: BenchDataset) -> Evaluation:
    results = ds.out / "hloc-top10-mnn" / "results-hloc-top10-mnn.txt"
    if not records_path(results).is_file():
        raise SystemExit(f"{results} missing: run bench/fuseloc_benchmark.py --datasets {ds.name} first")
    return _score(ds.manifest, results)[0]


def lambda_ablation(ds: BenchDataset, lambdas=LAMBDAS, scales=SCALES, variants=VARIANTS) -> dict[str, dict]:
    """{"light paper": {lambda: [recall % x 3 thresholds]}, ...} plus the references
    "local-only" and "hloc" ({None: [...]})."""
    table: dict[str, dict] = {}
    for scale in scales:
        for variant in variants:
            table[f"{variant} {scale}"] = {l: list(localize_setting(ds, fusion_for(l, scale), variant).recall_percent)
                                           for l in lambdas}
    table["local-only"] = {None: list(localize_setting(ds, FusionConfig(lambda_=1.0), "light").recall_percent)}
    table["hloc"] = {None: list(hloc_evaluation(ds).recall_percent)}
    return table


def truncation_ablation(ds: BenchDataset, lambda_: float, scale: str, truncations=TRUNCATIONS,
                        variants=VARIANTS) -> dict[str, dict]:
    """{"light": {truncation: [recall % x 3]}, "heavy": {...}} at one lambda and scaling."""
    return {variant: {t: list(localize_setting(ds, fusion_for(lambda_, scale, t), variant).recall_percent)
                      for t in truncations} for variant in variants}


# ----------------------------------------------------------------------------- plots


def _figure(num_panels: int):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.2 * num_panels, 4.0), dpi=110, layout="constrained")
    return fig, [fig.add_subplot(1, num_panels, i + 1) for i in range(num_panels)]


def _legend(fig, ax) -> None:
    """One legend below the panels, where it hides no curve or bar."""
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 6), fontsize=8)


def plot_lambda(results: dict[str, dict], path: Path, k: int = 0) -> Path:
    """Figure 5: recall at threshold k vs lambda, one panel per dataset; local-only and hloc
    as horizontal references."""
    from fuseloc.pipeline.viz import _save

    fig, axes = _figure(len(results))
    styles = {"light paper": ("C0", "--"), "heavy paper": ("C1", "--"), "light unit": ("C0", "-"),
              "heavy unit": ("C1", "-")}
    for ax, (name, table) in zip(axes, results.items()):
        for label, (color, ls) in styles.items():
            if label in table["lambda"]:
                curve = table["lambda"][label]
                ls_ = sorted(curve)
                ax.plot(ls_, [curve[l][k] for l in ls_], ls, color=color, marker="o", ms=4, label=label)
        ax.axhline(table["lambda"]["local-only"][None][k], color="0.4", ls=":", label="local-only (lambda=1)")
        ax.axhline(table["lambda"]["hloc"][None][k], color="C3", ls="-.", label="hloc top-10 MNN")
        ax.set_title(f"{name} ({table['num_queries']} queries)")
        ax.set_xlabel("lambda (weight of the local descriptor)")
        ax.set_ylabel(f"recall at {table['thresholds'][k]} (%)")
        ax.set_xticks(LAMBDAS)
        ax.grid(alpha=0.3)
    _legend(fig, axes[0])
    return _save(fig, path)


def plot_truncation(results: dict[str, dict], path: Path, k: int = 0) -> Path:
    """Figure 6: grouped bars of recall at threshold k per truncation, light and heavy, for
    each scaling run; one panel per dataset."""
    from fuseloc.pipeline.viz import _save

    fig, axes = _figure(len(results))
    for ax, (name, table) in zip(axes, results.items()):
        groups = [(setting, variant) for setting in table["truncation"] for variant in VARIANTS
                  if variant in table["truncation"][setting]]
        truncs = list(next(iter(table["truncation"].values()))["light"])
        width = 0.8 / len(groups)
        x = np.arange(len(truncs))
        for i, (setting, variant) in enumerate(groups):
            values = [table["truncation"][setting][variant][t][k] for t in truncs]
            ax.bar(x + (i - (len(groups) - 1) / 2) * width, values, width, label=f"{variant} {setting}",
                   color=f"C{VARIANTS.index(variant)}", alpha=1.0 if "unit" in setting else 0.5,
                   hatch="" if "unit" in setting else "//")
        ax.axhline(table["lambda"]["local-only"][None][k], color="0.4", ls=":", label="local-only")
        ax.axhline(table["lambda"]["hloc"][None][k], color="C3", ls="-.", label="hloc")
        ax.set_xticks(x, truncs)
        ax.set_title(f"{name} ({table['num_queries']} queries)")
        ax.set_ylabel(f"recall at {table['thresholds'][k]} (%)")
        ax.grid(alpha=0.3, axis="y")
    _legend(fig, axes[0])
    return _save(fig, path)


# ----------------------------------------------------------------------------- tables


def _cell(values, k: int = 0) -> str:
    return f"{values[k]:.1f}"


def format_lambda_table(table: dict) -> str:
    curves = [c for c in table["lambda"] if c not in ("local-only", "hloc")]
    lambdas = sorted({l for c in curves for l in table["lambda"][c]})
    lines = ["| lambda | " + " | ".join(curves) + " |", "|" + "---|" * (len(curves) + 1)]
    for l in lambdas:
        lines.append(f"| {l:g} | " + " | ".join(_cell(table["lambda"][c][l]) if l in table["lambda"][c] else "-"
                                                 for c in curves) + " |")
    lines.append("")
    lines.append(f"References: local-only (lambda = 1) {_cell(table['lambda']['local-only'][None])}, "
                 f"hloc (top-10, MNN) {_cell(table['lambda']['hloc'][None])}.")
    return "\n".join(lines)


def format_truncation_table(table: dict) -> str:
    cols = [(s, v) for s in table["truncation"] for v in table["truncation"][s]]
    truncs = list(next(iter(table["truncation"].values()))["light"])
    lines = ["| truncation | " + " | ".join(f"{v} {s}" for s, v in cols) + " |", "|" + "---|" * (len(cols) + 1)]
    for t in truncs:
        lines.append(f"| {t} | " + " | ".join(_cell(table["truncation"][s][v][t]) for s, v in cols) + " |")
    return "\n".join(lines)


def run(datasets, out_root: Path, lambdas=LAMBDAS, truncations=TRUNCATIONS, truncation_paper: bool = False,
        paper_scaling_on=None, variants=VARIANTS) -> dict[str, dict]:
    """Both ablations on every dataset; `paper_scaling_on`: datasets that also get the paper's
    scaling in the lambda sweep (None: all)."""
    results = {}
    for name in datasets:
        t = time.perf_counter()
        ds = prepare_dataset(name, out_root)
        scales = SCALES if paper_scaling_on is None or name in paper_scaling_on else ("unit",)
        table: dict = {"lambda": lambda_ablation(ds, lambdas, scales, variants), "truncation": {}}
        if truncations:
            table["truncation"]["unit l0.7"] = truncation_ablation(ds, 0.7, "unit", truncations, variants)
            if truncation_paper:
                table["truncation"]["paper l0.5"] = truncation_ablation(ds, 0.5, "paper", truncations, variants)
        e = hloc_evaluation(ds)
        table["num_queries"] = e.num_queries
        table["thresholds"] = [threshold_label(tt, rr) for tt, rr in e.thresholds]
        table["seconds"] = time.perf_counter() - t
        results[name] = table
        logger.info("%s: %.0f s", name, table["seconds"])
    return results


def write_doc(results: dict, path: Path, figures: dict[str, Path], command: str, seconds: float) -> Path:
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    text = ["# Ablations: lambda and truncation", "",
            f"Produced by `.venv/bin/python {command}` on {when} (this invocation {seconds:.0f} s wall; "
            f"stages on disk are reused; load average at the end {load}; shared 2-core CPU machine).", "",
            DOC_SETUP, ""]
    for name, table in results.items():
        text += [f"## {name} ({table['num_queries']} queries)", "",
                 f"Recall (%) at {table['thresholds'][0]} vs lambda, truncation random-0:", "",
                 format_lambda_table(table), ""]
        if table["truncation"]:
            text += [f"Recall (%) at {table['thresholds'][0]} per truncation:", "", format_truncation_table(table), ""]
    for label, fig in figures.items():
        text += [f"![{label}]({os.path.relpath(fig, path.parent)})", ""]
    return write_with_notes(path, "\n".join(text))


def write_grid_doc(table: str, path: Path, figure: Path | None, command: str, seconds: float) -> Path:
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    text = ["# Ablations: lambda and truncation", "",
            f"Produced by `.venv/bin/python {command}` on {when} (this invocation {seconds:.0f} s wall; "
            f"stages on disk are reused; load average at the end {load}; shared 2-core CPU machine).", "",
            GRID_SETUP, "", table, ""]
    if figure is not None:
        text += [f"![recall against lambda per truncation]({os.path.relpath(figure, path.parent)})", ""]
    return write_with_notes(path, "\n".join(text))


GRID_SETUP = """The benchmark scenes of docs/benchmark.md (small-bench, small-bench-s1: 440 queries each,
day, underexposed, blur and night), SIFT 1024 keypoints, VLAD-64 global (8192-D) truncated to
the local dimension 128 and rescaled to unit norm (`global_scale="unit"`), the localizers of the
`fuseloc-light` and `fuseloc-heavy` presets as a user gets them (index, verification, RANSAC).
Truncations: `random-0` (128 of the 8192 entries), `pca` (the top 128 principal directions of
the database's global descriptors), `pcaw` (the same, whitened). Cells: recall at (0.25 m, 2°)
and precision (returned poses within 5 m, 10°), pooled over both seeds, with 95 % bootstrap
intervals over query poses; then each seed's recall alone. lambda = 1 is local-only."""


DOC_SETUP = """Setup as in docs/benchmark.md (SIFT 1024 keypoints, VLAD-64 global truncated 8192 -> 128,
PoseLib RANSAC-PnP 8 px, at most 10k iterations). `paper`: the paper's formula
`lambda * local + (1 - lambda) * trunc(global)`; `unit`: the truncated global rescaled to unit
norm first. lambda = 1 is local-only (one run for all curves). city-small searches with IVF
(nprobe 32; against flat search on the 6 settings that have both: same recall in 5, one query
fewer in light unit l0.5), or reuses the benchmark's flat run where one exists (paper l0.5,
unit l0.5, unit l0.7 with random-0); Strecha searches flat. One seed; one city query is 1.04
points, one Strecha query 6.7 points."""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["city-small", "strecha-hard"],
                    choices=DATASETS,
                    help="the benchmark scenes (small-bench small-bench-s1) run the lambda x truncation grid "
                         "with the presets' localizers, pooled over the scenes")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench")
    ap.add_argument("--lambdas", nargs="+", type=float, default=list(LAMBDAS))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--truncations", nargs="*", default=list(TRUNCATIONS))
    ap.add_argument("--truncation-paper", action="store_true",
                    help="also run the truncations at the paper's scaling, lambda 0.5")
    ap.add_argument("--paper-scaling-on", nargs="*", default=None,
                    help="datasets whose lambda sweep includes the paper's scaling (default: all)")
    ap.add_argument("--docs", type=Path, default=None, help="write the tables into this markdown file")
    ap.add_argument("--figures", type=Path, default=None, help="write ablation-lambda.png / -truncation.png here")
    ap.add_argument("--grid", action="store_true",
                    help="the lambda x truncation grid through the presets' localizers on these datasets too "
                         "(the benchmark scenes always get it)")
    ap.add_argument("--grid-lambdas", nargs="+", type=float, default=list(GRID_LAMBDAS))
    ap.add_argument("--grid-truncations", nargs="+", default=list(GRID_TRUNCATIONS))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    t = time.perf_counter()
    command = "-m bench.ablation " + " ".join(argv if argv is not None else sys.argv[1:])
    if args.grid or set(args.datasets) <= set(BENCH_SCENES):
        grid = grid_ablation(args.datasets, args.out, tuple(args.grid_lambdas), tuple(args.grid_truncations),
                             tuple(args.variants))
        table = format_grid_table(grid)
        print(table)
        figure = plot_grid(grid, args.figures / "ablation-grid.png") if args.figures is not None else None
        if args.docs is not None:
            print(f"wrote {write_grid_doc(table, args.docs, figure, command, time.perf_counter() - t)}")
        return 0
    if set(args.datasets) & set(BENCH_SCENES):
        ap.error("the benchmark scenes run their own grid: give them without the other datasets")
    if set(args.datasets) - set(INDEXES):
        ap.error(f"the earlier sweep runs on {', '.join(INDEXES)}; the others take --grid")
    results = run(args.datasets, args.out, tuple(round(l, 3) for l in args.lambdas), tuple(args.truncations),
                  args.truncation_paper, args.paper_scaling_on, tuple(args.variants))
    seconds = time.perf_counter() - t
    (args.out / "ablation.json").write_text(json.dumps(
        {n: {**tb, "lambda": {c: {str(l): v for l, v in cv.items()} for c, cv in tb["lambda"].items()}}
         for n, tb in results.items()}, indent=1))
    for name, table in results.items():
        print(f"## {name}\n\n{format_lambda_table(table)}\n")
        if table["truncation"]:
            print(format_truncation_table(table) + "\n")
    figures = {}
    if args.figures is not None:
        figures["lambda ablation"] = plot_lambda(results, args.figures / "ablation-lambda.png")
        if all(tb["truncation"] for tb in results.values()):
            figures["truncation ablation"] = plot_truncation(results, args.figures / "ablation-truncation.png")
    if args.docs is not None:
        print(f"wrote {write_doc(results, args.docs, figures, command, seconds)}")
    logger.info("total %.0f s", seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
