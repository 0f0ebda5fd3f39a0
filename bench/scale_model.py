"""A cost model of map building and serving, fitted on measured end-to-end runs
(bench/city_scale.py), and the report that docs/scale.md holds.

    .venv/bin/python -m bench.scale_model outputs/city-scale-tiny/summary.json outputs/city-scale-small/summary.json \\
        outputs/city-scale/summary.json \\
        --doc docs/scale.md

Each stage's wall time is a fixed cost (process start, imports, Ray's start, model loading:
the stage's wall time on the smallest run, `tiny`) plus its work, which is split, Amdahl-style,
into a serial part (the driver: planning, triangulation, publishing) and a parallel part (the
Ray workers), from one run with `p` workers (fixed cost taken off):

    wall = serial + parallel / p,    cpu = serial + parallel
    =>  parallel = (cpu - wall) * p / (p - 1),   serial = cpu - parallel      (clamped to >= 0)

except where the job measured the split itself: the geometry job's map.json times its driver's
stages (planning, COLMAP's database, triangulation), and the rest of the stage's CPU is the
workers'. (Inferred from a loaded machine's wall time, waiting for a core reads as serial work.)

Both parts scale with the stage's unit of work: database images for the geometry (pairs grow
with images on a street drive), observations for the codebook, queries for encoding and the
batch runs. A cluster of N nodes x C cores then takes fixed + serial + parallel / (N C) per
stage. The model is fitted on the second smallest run (`small`) and checked against the larger
ones: the prediction error per stage is printed and written beside the projection.
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from bench.common import markdown_table

#: the stages the model projects, with their unit of work (a key of summary["map"])
UNITS = {"geometry": "db_images", "codebook": "observations", "queries": "queries",
         "batch-vanilla": "queries", "batch-light": "queries", "batch-heavy": "queries", "batch-hloc": "queries"}
BUILD_STAGES = ("geometry", "codebook")
#: a real city (issue 16): 100k database images, 10M points, 50M observations
REAL_CITY = {"db_images": 100_000, "points": 10_000_000, "observations": 50_000_000, "queries": 100_000}
NODE_CORES = 16
SECTION = "## End to end"


#: the geometry job's stages that run on the driver (jobs/map_geometry.py); extract and match
#: run on the workers
DRIVER_STAGES = ("plan", "reference", "ray start", "database", "triangulate")


def split(stage: dict, workers: int, driver_cpu: float | None = None) -> tuple[float, float]:
    """(serial, parallel) CPU seconds of a measured stage run with `workers` workers. Where the
    job recorded its driver's own CPU (`driver_cpu`), that is the serial part and the rest of the
    tree's CPU the parallel one; else they are inferred from wall and CPU time, which on a
    loaded machine counts waiting for a core as serial work."""
    wall, cpu = stage["wall_s"], stage["cpu_s"]
    if driver_cpu is not None:
        serial = min(cpu, driver_cpu)
        return serial, cpu - serial
    if workers <= 1:
        return cpu, 0.0
    parallel = min(cpu, max(0.0, (cpu - wall) * workers / (workers - 1)))
    return cpu - parallel, parallel


def fit(summary: dict, fixed: dict | None = None) -> dict[str, tuple[float, float, float]]:
    """Per stage: (fixed wall seconds, serial and parallel CPU seconds per unit of work).

    `fixed`: the stage records of a run with next to no work (the `tiny` scene): their wall and
    CPU time are each stage's fixed cost (process start, imports, Ray's start, model loading),
    taken off before the per-unit costs are fitted. Without it a small run's start-up reads as
    work per unit and a large run is overpredicted many times."""
    units = summary["map"]
    geometry = summary.get("geometry_stages")
    driver = {"geometry": sum(geometry[k]["cpu_s"] for k in DRIVER_STAGES if k in geometry)} if geometry else {}
    model = {}
    for stage, unit in UNITS.items():
        if stage in summary["stages"] and units.get(unit):
            st, base = summary["stages"][stage], (fixed or {}).get(stage) or {"wall_s": 0.0, "cpu_s": 0.0}
            work = {"wall_s": max(0.0, st["wall_s"] - base["wall_s"]), "cpu_s": max(0.0, st["cpu_s"] - base["cpu_s"])}
            s, p = split(work, summary["workers"], driver.get(stage))
            model[stage] = (base["wall_s"], s / units[unit], p / units[unit])
    return model


def predict(model: dict, units: dict, nodes: int, cores: int = NODE_CORES) -> dict[str, float]:
    """Wall seconds per stage on `nodes` x `cores`."""
    return {stage: f + units[UNITS[stage]] * (s + p / (nodes * cores)) for stage, (f, s, p) in model.items()}


def service_rates(summary: dict) -> dict[int, float]:
    """{replicas: localizations/s} at 4 clients, from the load test's output."""
    rates = {}
    for line in summary.get("service") or []:
        m = re.match(r"\s*replicas (\d+) clients 4: ([\d.]+)/s", line)
        if m:
            rates[int(m.group(1))] = float(m.group(2))
    return rates


def _largest_process(summaries: list[dict]) -> str:
    """The largest single process of the build stages, per measured run."""
    parts = []
    for s in summaries:
        build = [(st["peak_process_mb"], st.get("peak_process") or "?", name) for name, st in s["stages"].items()
                 if name.split("-")[0] in BUILD_STAGES and st.get("peak_process_mb") is not None]
        if build:
            mb, proc, stage = max(build)
            parts.append(f"`{s['preset']}` ({s['map']['db_images']:,} images) {mb:,} MB PSS ({proc}, {stage})")
    return ("the largest process of a build stage: " + ", ".join(parts) + ".") if parts else "not measured."


def _service_lines(lines: list[str]) -> list[str]:
    """The load test's own output, without Ray's log lines that reach its stdout (`(raylet) ...`,
    in terminal colours)."""
    return [line for line in lines if "(raylet)" not in line and "\x1b[" not in line]


def _mb(mb: int | None) -> str:
    return "n/a" if mb is None else f"{mb:,}"


def _fmt_s(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"


def _accuracy_cell(c: dict) -> str:
    """'31/33/40 (88)': recall at each threshold, then precision, in %."""
    precision = "n/a" if c["precision"] is None else f"{c['precision']:.0f}"
    return "/".join(f"{v:.0f}" for v in c["recall"]) + f" ({precision})"


def report(summaries: list[dict]) -> str:
    """The section, from runs sorted by size. With three or more, the smallest gives the fixed
    costs, the next the per-unit costs, and the others check them; with two, there are no fixed
    costs and the larger checks the smaller's."""
    fixed_run = summaries[0] if len(summaries) >= 3 else None
    fixed = fixed_run["stages"] if fixed_run else None
    base = summaries[1] if fixed_run else summaries[0]
    model = fit(base, fixed)
    out = [SECTION, "",
           "Measured with `.venv/bin/python -m bench.city_scale --preset P --out DIR` (one run per scene), "
           "report by `.venv/bin/python -m bench.scale_model DIR/summary.json ... --doc docs/scale.md`. "
           "Wall and CPU time and memory are those of each stage's whole process tree (Ray's processes "
           "included). Memory is the peak summed PSS (a shared page counted once: Ray's object store, "
           "libraries), against the idle cluster's; the summed RSS beside it counts shared pages once per "
           "process (an upper bound).", ""]
    for s in summaries:
        m = s["map"]
        idle = s["stages"].get("ray-idle", {})
        idle_pss, idle_rss = idle.get("peak_pss_mb"), idle.get("peak_rss_mb")
        out += [f"### `{s['preset']}` (seed {s['seed']}, {s['feature']}, {s['workers']} worker{'s' if s['workers'] != 1 else ''})", "",
                f"Map: {m['db_images']:,} database images, {m['points']:,} points, {m['observations']:,} "
                f"observations; {m['queries']:,} queries; fused store {m['store_bytes'] / 2**20:.0f} MB "
                f"(local-only {m['vanilla_store_bytes'] / 2**20:.0f} MB). Ray's idle footprint: "
                f"{_mb(idle_pss)} MB PSS ({_mb(idle_rss)} MB RSS).", ""]
        rows = []
        for name, st in s["stages"].items():
            pss = st.get("peak_pss_mb")
            above = ("" if name in ("ray-idle", "render") or pss is None or idle_pss is None
                     else f"{pss - idle_pss:+,}")
            largest = st.get("peak_process_mb")
            largest = "n/a" if largest is None else f"{largest:,} ({st.get('peak_process') or '?'})"
            rows.append([name, _fmt_s(st["wall_s"]), _fmt_s(st["cpu_s"]), _mb(pss), above, _mb(st.get("peak_rss_mb")),
                         largest, f"{st['load_start']:.1f} / {st['load_end']:.1f}"])
        total = sum(st["wall_s"] for n, st in s["stages"].items() if n not in ("render", "ray-idle"))
        out += [markdown_table(["stage", "wall", "CPU", "peak PSS MB", "vs idle Ray", "peak RSS MB",
                                "largest process, PSS MB", "load (start / end)"], rows), "",
                f"End to end without the render: {_fmt_s(total)}.", ""]
        acc = s.get("accuracy") or {}
        if acc:
            conds = list(next(iter(acc.values())))
            thresholds = next(iter(next(iter(acc.values())).values()))["thresholds"]
            th = " / ".join(f"{t:g} m {r:g}°" for t, r in thresholds)
            rows = [[method, *[_accuracy_cell(by[k]) for k in conds]] for method, by in acc.items()]
            out += [f"Recall at {th} (precision: returned poses within 5 m, 10°), %, per query condition:", "",
                    markdown_table(["method", *[f"{k} (n={next(iter(acc.values()))[k]['n']})" for k in conds]], rows), ""]
        rates = service_rates(s)
        if rates:
            out += ["Service (load test, 4 clients): "
                    + ", ".join(f"{r} replica{'s' if r > 1 else ''}: {v:.1f} localizations/s" for r, v in rates.items())
                    + ". Full output:", "", "```", *_service_lines(s["service"])[-12:], "```", ""]
    checked = [s for s in summaries if s is not base and s is not fixed_run]
    if checked:
        fixed_text = (f"each stage's fixed cost is its wall time on `{fixed_run['preset']}` "
                      f"({fixed_run['map']['db_images']} images, {fixed_run['map']['queries']} queries), "
                      "and the serial and parallel CPU seconds per unit of work are fitted " if fixed_run else
                      "serial and parallel CPU seconds per unit of work fitted ")
        out += ["### The cost model, checked", "",
                f"Wall = fixed + units x (serial + parallel / cores): {fixed_text}on `{base['preset']}` "
                f"(units: {', '.join(sorted(set(UNITS.values())))}), predicting the other runs on their own machine "
                "and worker count:", ""]
        rows = []
        for s in checked:
            pred = {k: v for k, v in predict(model, s["map"], 1, s["workers"]).items() if k in s["stages"]}
            for stage, wall in pred.items():
                measured = s["stages"][stage]["wall_s"]
                rows.append([s["preset"], stage, _fmt_s(wall), _fmt_s(measured), f"{100 * (wall - measured) / measured:+.0f} %"])
        out += [markdown_table(["run", "stage", "predicted", "measured", "error"], rows), ""]
    fitted = fit(summaries[-1], fixed)  # the largest run's unit costs project the real city
    rates = service_rates(summaries[-1])
    m = summaries[-1]["map"]
    bytes_per_point = m["store_bytes"] / max(1, m["points"])
    out += ["### A real city, projected", "",
            f"{REAL_CITY['db_images']:,} database images, {REAL_CITY['points']:,} points, "
            f"{REAL_CITY['observations']:,} observations, on N nodes of {NODE_CORES} cores (unit costs of "
            f"`{summaries[-1]['preset']}`; one core of a node = one core of the measuring machine):", ""]
    rows = []
    for nodes in (1, 4, 16, 64):
        pred = predict({k: v for k, v in fitted.items() if k in BUILD_STAGES}, REAL_CITY, nodes)
        rows.append([str(nodes), *[_fmt_s(pred.get(k, float("nan"))) for k in BUILD_STAGES], _fmt_s(sum(pred.values()))])
    out += [markdown_table(["nodes", *BUILD_STAGES, "build"], rows), ""]
    serial = {k: f + REAL_CITY[UNITS[k]] * v for k, (f, v, _) in fitted.items() if k in BUILD_STAGES}
    out += ["Serial (driver) part that no node count removes: "
            + ", ".join(f"{k} {_fmt_s(v)}" for k, v in serial.items()) + ".",
            f"Store: {bytes_per_point:.0f} bytes per point -> {REAL_CITY['points'] * bytes_per_point / 2**30:.1f} GiB "
            "for the real city (one version).",
            "Peak memory per worker: " + _largest_process(summaries)
            + " It is bounded by the extraction budget (docs/extraction.md) and one shard, and does not grow "
            "with the map (bench/build_memory.py).", ""]
    if rates:
        per_replica = max(v / r for r, v in rates.items())
        out += [f"Replicas for a target rate: {per_replica:.1f} localizations/s per replica measured here, so "
                + ", ".join(f"{q}/s needs {-(-q // max(per_replica, 1e-9)):.0f}" for q in (10, 100, 1000))
                + " replicas (one CPU each; the index of 10M points needs its own memory per replica, "
                "docs/deployment.md).", ""]
    return "\n".join(out).rstrip() + "\n"


def write_report(doc: str | Path, summary_paths: list[str | Path]) -> Path:
    """Replace the "End to end" section of `doc` (or append it), other sections untouched."""
    summaries = sorted((json.loads(Path(p).read_text()) for p in summary_paths),
                       key=lambda s: (s["map"] or {}).get("observations", 0))
    text = report(summaries)
    doc = Path(doc)
    old = doc.read_text() if doc.is_file() else "# Scale\n\n"
    start = old.find(SECTION)
    if start < 0:
        new = old.rstrip() + "\n\n" + text
    else:
        nxt = old.find("\n## ", start + len(SECTION))
        new = old[:start] + text + (old[nxt + 1:] if nxt >= 0 else "")
    doc.write_text(new)
    return doc


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("summaries", nargs="+", help="summary.json of bench.city_scale runs")
    p.add_argument("--doc", default=None, help="write the report into this markdown file")
    args = p.parse_args(argv)
    if args.doc:
        print(write_report(args.doc, args.summaries))
    else:
        print(report(sorted((json.loads(Path(s).read_text()) for s in args.summaries),
                            key=lambda s: (s["map"] or {}).get("observations", 0))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
