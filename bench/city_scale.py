"""The rendered city end to end, as a user runs it, stage by stage, resumable.

    .venv/bin/python -m bench.city_scale --out outputs/city-scale                 # the `city` preset
    .venv/bin/python -m bench.city_scale --preset small --out outputs/city-scale-small
    .venv/bin/python -m bench.city_scale --out outputs/city-scale --doc docs/scale.md   # + the report

Every stage is a `fuseloc` command (or a `bench.*` module) run in a child process, exactly as
a user would type it:

1. render      `fuseloc scene make --preset P --seed S` (database + queries + depth)
2. ray-idle    a local Ray cluster doing nothing: the footprint the build's memory is set against
3. geometry    `fuseloc map triangulate` (features, pairs, verification, triangulation)
4. codebook    `fuseloc map build` on Ray into a Zarr store, the default fusion; codebook-vanilla:
               the same with lambda 1 (local only), into a second store
5. queries     the queries' local features and global descriptors, once (the map's QueryEncoder)
6. batch-*     `fuseloc batch localize` for local-only (vanilla), light, heavy and hloc
7. service     `bench.load_test` against the fused store: localizations/s and p50/p99

A finished stage leaves `OUT/stages/NAME.json` (its command, wall time, CPU time and peak summed
memory); a re-run skips it, so an interrupted run picks up where it stopped (the stages
themselves resume too: the build's spill folder, the batch job's records).

Wall and CPU time and memory are those of the stage's whole process tree: the command and every
process it starts (a local Ray cluster's GCS, raylet and workers are its descendants), sampled
every 0.25 s with psutil (`bench.common.TreeSampler`). Memory is the peak of the tree's summed
PSS, which counts a shared page (Ray's object store, libraries) once, beside its summed RSS,
which counts it once per process (an upper bound); CPU time is the last sample of each process
(a process that lives less than one period may be missed: the figure is a lower bound).

`--doc` writes the measured figures and the cost model (bench/scale_model.py) into the
"End to end" section of a markdown file, leaving its other sections as they are.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from bench.common import ROOT, TreeSampler, load_average

FUSELOC = [sys.executable, "-m", "fuseloc"]
SAMPLE_S = 0.25
#: the batch runs: name -> `fuseloc batch localize` flags (vanilla uses the local-only store)
METHODS = {"vanilla": ["--localizer", "light"], "light": ["--localizer", "light"],
           "heavy": ["--localizer", "heavy"], "hloc": ["--variant", "hloc"]}


@dataclass
class Run:
    """Where the run writes and what it runs."""

    out: Path
    preset: str
    seed: int
    feature: str
    workers: int

    @property
    def scene(self) -> Path:
        return self.out / "scene"

    @property
    def manifest(self) -> Path:
        return self.scene / "dataset.json"

    def stage_record(self, name: str) -> Path:
        return self.out / "stages" / f"{name}.json"

    def records(self) -> dict:
        """Every finished stage's record, in the order they finished."""
        found = [json.loads(p.read_text()) for p in (self.out / "stages").glob("*.json")]
        return {r["stage"]: r for r in sorted(found, key=lambda r: r["finished"])}

    def stage(self, name: str, cmd: list[str], *, log_name: str | None = None, ok_codes=(0,)) -> dict:
        """Run `cmd` once (skipped when its record exists); returns the record. An exit code
        outside `ok_codes` fails the run."""
        record = self.stage_record(name)
        if record.is_file():
            return json.loads(record.read_text())
        record.parent.mkdir(parents=True, exist_ok=True)
        log = self.out / "logs" / f"{log_name or name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        print(f"[{time.strftime('%H:%M:%S')}] {name}: {shlex.join(cmd)}  (log: {log})", flush=True)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        t0, load0 = time.perf_counter(), os.getloadavg()[0]
        with open(log, "w") as fh:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=fh, env=env, cwd=ROOT, text=True)
            sampler = TreeSampler(proc.pid, SAMPLE_S)
            sampler.start()
            stdout, _ = proc.communicate()
            usage = sampler.stop()
        cpu = usage.cpu_s
        wall = time.perf_counter() - t0
        (self.out / "logs" / f"{log_name or name}.out").write_text(stdout)
        if proc.returncode not in ok_codes:
            raise SystemExit(f"stage {name} failed (exit {proc.returncode}); see {log}")
        result = {"stage": name, "command": shlex.join(cmd), "wall_s": round(wall, 1), "cpu_s": round(cpu, 1),
                  "peak_rss_mb": round(usage.peak_rss / 2**20), "peak_pss_mb": round(usage.peak_pss / 2**20),
                  "peak_process_mb": round(usage.peak_process_pss / 2**20), "peak_process": usage.peak_process,
                  "load_start": round(load0, 2),
                  "load_end": round(os.getloadavg()[0], 2), "exit_code": proc.returncode, "finished": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                  "stdout_tail": stdout.strip().splitlines()[-40:]}
        record.write_text(json.dumps(result, indent=2) + "\n")
        print(f"    {wall:.0f} s wall, {cpu:.0f} s CPU, peak {usage.peak_pss / 2**20:.0f} MB PSS "
              f"({usage.peak_rss / 2**20:.0f} MB RSS)", flush=True)
        return result


def _last_line(record: dict) -> str:
    return record["stdout_tail"][-1].strip()


def run_all(run: Run, stages: set[str] | None = None) -> dict:
    """Every stage in order (those in `stages` only, if given); returns {stage: record}."""
    def want(name):
        return stages is None or name in stages or name.split("-")[0] in stages

    records = {}
    if want("render") or not run.manifest.is_file():
        records["render"] = run.stage("render", [*FUSELOC, "scene", "make", "--preset", run.preset, "--seed",
                                                 str(run.seed), "--workers", str(run.workers), str(run.scene)])
    if want("ray-idle"):
        records["ray-idle"] = run.stage("ray-idle", [sys.executable, "-m", "bench.city_scale", "--idle-cluster"])
    if want("geometry"):
        records["geometry"] = run.stage("geometry", [*FUSELOC, "map", "triangulate", str(run.manifest), "--feature",
                                                     run.feature, "--out", str(run.out / "map")])
    if stages is not None and not {n.split("-")[0] for n in stages} & {"codebook", "queries", "batch", "service"}:
        return records
    geometry = run.stage_record("geometry")
    if not geometry.is_file():
        raise SystemExit("the later stages need the map: run the geometry stage first")
    model = _last_line(json.loads(geometry.read_text()))
    images = json.loads(run.manifest.read_text())["images"]
    images = str((run.scene / images).resolve())
    store, vanilla_store = run.out / "store", run.out / "store-vanilla"
    if want("codebook"):
        records["codebook"] = run.stage("codebook", [*FUSELOC, "map", "build", model, "--images", images,
                                                     "--store", str(store)])
        records["codebook-vanilla"] = run.stage("codebook-vanilla", [*FUSELOC, "map", "build", model, "--images",
                                                                     images, "--store", str(vanilla_store),
                                                                     "--lambda", "1"])
    query_features, query_globals = run.out / "queries" / "features", run.out / "queries" / "globals.npz"
    if want("queries"):
        records["queries"] = run.stage("queries", [sys.executable, "-m", "bench.city_scale", "--encode-queries",
                                                   str(run.manifest), str(store), str(run.out / "queries")])
    qflags = ["--feature-dir", str(_single_dir(query_features)), "--global-descriptors", str(query_globals)]
    for method, flags in METHODS.items():
        if want(f"batch-{method}"):
            codebook = vanilla_store if method == "vanilla" else store
            records[f"batch-{method}"] = run.stage(
                f"batch-{method}", [*FUSELOC, "batch", "localize", str(run.manifest), "--codebook", str(codebook),
                                    *flags, *qflags, "--extract-actors", "1", "--match-actors", str(run.workers),
                                    "--label", method, "--out", str(run.out / "batch" / method)])
    if want("service"):
        queries = json.loads(run.manifest.read_text())
        records["service"] = run.stage("service", [
            sys.executable, "-m", "bench.load_test", "--codebook", str(store), "--query-features",
            str(_single_dir(query_features)), "--query-globals", str(query_globals),
            "--queries", str((run.scene / queries["queries"]).resolve()), "--replicas", "1", "2",
            "--clients", "4", "--seconds", "20", "--requests", "600"],
            ok_codes=(0, 1))  # 1: measured, but the load test's own latency bar was not met
    return records


def _single_dir(features_root: Path) -> Path:
    """The one feature store folder (named by the feature's tag) under `features_root`."""
    found = [p for p in features_root.iterdir() if p.is_dir()] if features_root.is_dir() else []
    return found[0] if len(found) == 1 else features_root / "MISSING"


# ----------------------------------------------------------------------------- helper stages


def idle_cluster(seconds: float = 12.0) -> None:
    """A local Ray cluster as the jobs start it, idle for `seconds` (the ray-idle stage)."""
    from fuseloc.jobs.ray_runtime import init_ray

    init_ray()
    time.sleep(seconds)


def encode_queries_stage(manifest: str, store: str, out: str) -> None:
    """The queries' local features (a FeatureStore) and global descriptors through the map's own
    QueryEncoder, written once so every batch run and the load test read the same inputs."""
    from fuseloc.jobs.localize_set import _manifest, encode_queries, global_path
    from fuseloc.pipeline.query_encoder import QueryEncoder
    from fuseloc.storage.codebook_file import read_global_descriptors, write_global_descriptors
    from fuseloc.storage.codebooks import open_codebook
    from fuseloc.storage.queries import read_query_list

    m = _manifest(manifest)
    _, book = open_codebook(store)
    encoder = QueryEncoder.from_codebook(book)
    names = [q.name for q in read_query_list(m.queries)]
    out_dir = Path(out)
    encode_queries(encoder, m.images, names, out_dir / "features", out_dir)
    cached = global_path(out_dir, encoder.global_config, "queries")
    g = read_global_descriptors(cached)
    write_global_descriptors(out_dir / "globals.npz", g.names, g.descriptors, meta=g.meta)
    print(out_dir)


# ----------------------------------------------------------------------------- figures


def map_figures(run: Run, records: dict) -> dict:
    """Images, points, observations of the map; bytes of the two stores."""
    import pycolmap

    rec = pycolmap.Reconstruction(_last_line(records["geometry"]))
    points = rec.points3D
    observations = sum(p.track.length() for p in points.values())

    def du(path: Path) -> int:
        return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.exists() else 0

    queries = json.loads(run.manifest.read_text())
    num_queries = sum(1 for line in (run.scene / queries["queries"]).read_text().splitlines() if line.strip())
    return {"db_images": rec.num_reg_images(), "queries": num_queries, "points": len(points),
            "observations": observations, "store_bytes": du(run.out / "store"),
            "vanilla_store_bytes": du(run.out / "store-vanilla")}


def geometry_stages(records: dict) -> dict | None:
    """The map job's own per-stage wall and CPU seconds (its map.json: the driver's stages and
    the workers' extract and match), which the cost model splits the geometry stage by."""
    info = Path(_last_line(records["geometry"])).parent / "map.json"
    return json.loads(info.read_text()).get("stages") if info.is_file() else None


def accuracy(run: Run) -> dict:
    """Per method: recall at the thresholds and precision, overall and per query condition."""
    from bench.fuseloc_benchmark import condition_of
    from fuseloc.pipeline.evaluation import evaluate
    from fuseloc.storage.poses import read_poses
    from fuseloc.storage.records import read_records

    queries = json.loads(run.manifest.read_text())
    truth = read_poses((run.scene / queries["ground_truth"]).resolve())
    out = {}
    for method in METHODS:
        path = run.out / "batch" / method / f"records-{method}.parquet"
        if not path.is_file():
            continue
        records = read_records(path)
        rows = {}
        for cond in ["all", *sorted({condition_of(r.name) for r in records})]:
            subset = [r for r in records if cond == "all" or condition_of(r.name) == cond]
            e = evaluate({r.name: r.cam_from_world for r in subset}, {r.name: truth[r.name] for r in subset})
            rows[cond] = {"n": len(subset), "recall": [round(100 * x, 1) for x in e.recall],
                          "precision": None if math.isnan(e.precision) else round(100 * e.precision, 1),
                          "thresholds": [list(t) for t in e.thresholds]}
        out[method] = rows
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "city-scale")
    p.add_argument("--preset", default="city", help="scene preset (default: city)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--feature", default="xfeat",
                   help="local feature of the map (default: xfeat, the one whose extraction fits the time; "
                        "docs/extraction.md)")
    p.add_argument("--workers", type=int, default=2, help="render processes and Ray actors (default: 2)")
    p.add_argument("--stages", nargs="+", default=None, help="run only these stages (default: all)")
    p.add_argument("--doc", type=Path, default=None, help="write the report into this markdown file")
    p.add_argument("--idle-cluster", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--encode-queries", nargs=3, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.idle_cluster:
        idle_cluster()
        return 0
    if args.encode_queries:
        encode_queries_stage(*args.encode_queries)
        return 0
    run = Run(args.out, args.preset, args.seed, args.feature, args.workers)
    print(f"city end to end: preset {args.preset} seed {args.seed} feature {args.feature}, {load_average()}")
    t0 = time.perf_counter()
    run_all(run, set(args.stages) if args.stages else None)
    records = run.records()
    summary = {"preset": args.preset, "seed": args.seed, "feature": args.feature, "workers": args.workers,
               "stages": {k: {f: v.get(f) for f in ("wall_s", "cpu_s", "peak_pss_mb", "peak_rss_mb", "peak_process_mb",
                                                   "peak_process", "load_start", "load_end")}
                          for k, v in records.items()},
               "map": map_figures(run, records) if "geometry" in records else None,
               "geometry_stages": geometry_stages(records) if "geometry" in records else None,
               "accuracy": accuracy(run), "service": records.get("service", {}).get("stdout_tail"),
               "this_call_s": round(time.perf_counter() - t0, 1)}
    (run.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps({k: summary[k] for k in ("stages", "map")}, indent=1))
    if args.doc:
        from bench.scale_model import write_report

        write_report(args.doc, [run.out / "summary.json"])
        print(f"wrote {args.doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
