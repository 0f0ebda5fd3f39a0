"""Map geometry on Ray: 1 worker vs 2 workers (and the single-process path) on the same machine.

    .venv/bin/python -m bench.geometry_scaling --doc docs/scale.md
    .venv/bin/python -m bench.geometry_scaling --scene outputs/city-small --feature sift --actors 1 2 0 --rounds 1

The map of a rendered scene with known poses (default outputs/city-small: 304 database images
of 640 x 480, pairs from pose covisibility) is built by `jobs.map_geometry.triangulate_map_on_ray`
from scratch for each configuration (`--actors N`: N Ray workers; 0: the single-process path,
`pipeline.triangulation.triangulate_map`), each in a fresh folder (no features reused), with the
triangulation settings of `fuseloc run` (`MAP_TRIANGULATION`). One local Ray cluster of
`--num-cpus` CPUs serves every configuration; its start-up is timed once, apart.

Per stage (map.json's `stages`): wall seconds and CPU seconds (the driver's, plus the workers'
for the Ray stages extract and match; the single-process path matches and writes the database in
one pass; `reference` is the Ray path's copy of the posed model for the workers). The bar (issue 16): 2 workers at least 1.7x faster than 1, end to end (stages summed,
Ray start-up excluded). Configurations run in the order given, `--rounds` times (the median is
reported); the load average is printed beside the figures, since on a shared machine only
ratios taken in the same run compare, and a share probe first times two busy processes against
one: on a machine that shares its cores between sessions (autogroup scheduling, loaded) it
gives about 1x, and no worker count can be faster than that. `--small N` also times 2 workers
against the single process on the first N images (what the default's size threshold rests on). `--doc FILE` writes the table into FILE's section
"Map geometry on Ray" (created when missing; other sections are kept).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import time
from pathlib import Path

from bench.common import ROOT, load_average, markdown_table

os.environ.setdefault("OMP_NUM_THREADS", "1")  # the driver as the Ray workers: one thread each

SECTION = "Map geometry on Ray"
STAGES = ("plan", "reference", "extract", "match", "match+database", "database", "triangulate")


def _reference(manifest, images: int | None):
    """The scene's posed database model, or its first `images` images by name."""
    from fuseloc.storage.colmap import add_posed_image, read_model

    rec = read_model(manifest.model)
    if images is None:
        return rec
    subset = type(rec)()
    for image in sorted(rec.images.values(), key=lambda im: im.name)[:images]:
        add_posed_image(subset, image.name, image.camera, image.cam_from_world())
    return subset


def _spin(seconds: float, out) -> None:
    t, c = time.perf_counter(), time.process_time()
    while time.perf_counter() - t < seconds:
        pass
    out.put(time.process_time() - c)


def share_probe(seconds: float = 4.0) -> dict:
    """How much more CPU two busy processes of this session get than one, in `seconds` each: 2.0
    on an idle machine of >= 2 cores; about 1.0 on a loaded one that shares its cores between
    sessions (the kernel's autogroup scheduling), where no multi-process speed-up can show."""
    import multiprocessing as mp

    cores = {}
    for n in (1, 2):
        q = mp.Queue()
        procs = [mp.Process(target=_spin, args=(seconds, q)) for _ in range(n)]
        for proc in procs:
            proc.start()
        for proc in procs:
            proc.join()
        cores[n] = sum(q.get() for _ in procs) / seconds
    return {"cores_1": round(cores[1], 2), "cores_2": round(cores[2], 2),
            "gain": round(cores[2] / max(cores[1], 1e-9), 2), "load": load_average()}


def run_one(manifest, reference, feature, actors: int, work: Path) -> dict:
    from fuseloc.jobs.map_geometry import GeometryConfig, triangulate_map_on_ray
    from fuseloc.pipeline.matchers import MatcherConfig
    from fuseloc.pipeline.triangulation import MAP_TRIANGULATION
    from fuseloc.storage.colmap import model_stats, read_model

    shutil.rmtree(work, ignore_errors=True)
    t0 = time.perf_counter()
    model = triangulate_map_on_ray(manifest.images, reference, feature, MatcherConfig(), work,
                                   config=MAP_TRIANGULATION, geometry=GeometryConfig(actors=actors), progress=False)
    wall = time.perf_counter() - t0
    info = json.loads((model.parent / "map.json").read_text())
    stages = {k: v for k, v in info["stages"].items() if k in STAGES}
    return {"actors": actors, "wall_s": round(wall, 2), "stages": stages,
            "stages_wall_s": round(sum(v["wall_s"] for v in stages.values()), 2),
            "stages_cpu_s": round(sum(v["cpu_s"] for v in stages.values()), 2),
            "pairs": info["pairs"], "stats": model_stats(read_model(model)), "load": load_average()}


def _median_run(runs: list[dict]) -> dict:
    """The run with the median end-to-end wall time (its stages stay consistent)."""
    runs = sorted(runs, key=lambda r: r["stages_wall_s"])
    return runs[(len(runs) - 1) // 2]


def _label(actors: int) -> str:
    return "single process" if actors == 0 else f"Ray, {actors} worker{'s' if actors > 1 else ''}"


def table(results: dict[int, dict]) -> str:
    order = list(results)
    head = ["stage"] + [f"{_label(a)}: wall s / CPU s" for a in order]
    rows = []
    for stage in STAGES:
        if any(stage in results[a]["stages"] for a in order):
            rows.append([stage] + [f"{s['wall_s']:.1f} / {s['cpu_s']:.1f}" if (s := results[a]["stages"].get(stage))
                                   else "-" for a in order])
    rows.append(["**total**"] + [f"**{results[a]['stages_wall_s']:.1f}** / {results[a]['stages_cpu_s']:.1f}"
                                 for a in order])
    rows.append(["cores used by extract + match (CPU s / wall s)"] + [f"{_cores(results[a]):.2f}" for a in order])
    return markdown_table(head, rows)


def _cores(result: dict) -> float:
    """CPU seconds per wall second over the sharded stages: how much of the machine the run got."""
    stages = [v for k, v in result["stages"].items() if k in ("extract", "match", "match+database")]
    return sum(v["cpu_s"] for v in stages) / max(sum(v["wall_s"] for v in stages), 1e-9)


def section(args, results: dict[int, dict], ray_start_s: float, command: str, small_n: int, small: dict,
            probe: dict | None, measured_at: str) -> str:
    any_run = next(iter(results.values()))
    stats = any_run["stats"]
    lines = [f"## {SECTION}", "",
             f"Command: `{command}` (measured {measured_at}, {os.cpu_count()} cores, "
             f"a local Ray cluster of {args.num_cpus} CPUs started once in {ray_start_s:.1f} s, not counted below).", "",
             f"Scene `{args.scene}`: {stats['registered_images']} database images with known poses"
             f"{f' (the first {args.images} by name)' if args.images else ''}, "
             f"{any_run['pairs']} pairs from pose covisibility; feature `{args.feature}` "
             f"(`{any_run['feature_tag']}`), mutual nearest neighbours + ratio 0.8, verification against the "
             f"known poses, triangulation settings of `fuseloc run`; map: {stats['points']} points, "
             f"{stats['observations']} observations. Every configuration starts from an empty folder "
             f"(no features reused); each stage's CPU is the driver's plus, for extract and match, the "
             f"workers'. {args.rounds} round(s), median reported.", "",
             table(results), ""]
    if 1 in results and 2 in results:
        ratio = results[1]["stages_wall_s"] / results[2]["stages_wall_s"]
        lines += [f"2 workers vs 1: **{ratio:.2f}x** end to end (bar: >= 1.7x); extract "
                  f"{results[1]['stages']['extract']['wall_s'] / results[2]['stages']['extract']['wall_s']:.2f}x, "
                  f"match {results[1]['stages']['match']['wall_s'] / results[2]['stages']['match']['wall_s']:.2f}x.", ""]
    if 0 in results and 2 in results:
        lines += [f"2 Ray workers vs the single process: "
                  f"{results[0]['stages_wall_s'] / results[2]['stages_wall_s']:.2f}x.", ""]
    if probe:
        lines += [f"Share probe (`share_probe`, {probe.get('when', 'before the runs')}, {probe['load']}): two busy processes of the benchmark's session got "
                  f"{probe['gain']:.2f}x the CPU of one ({probe['cores_2']:.2f} vs {probe['cores_1']:.2f} cores); "
                  "2.0x is what an idle machine gives, and the most 2 workers can gain over 1.", ""]
    autogroup = Path("/proc/sys/kernel/sched_autogroup_enabled")
    autogroup = autogroup.read_text().strip() == "1" if autogroup.is_file() else False
    lines += ["Reading the figures: 2 workers can only be faster than 1 when they get more of the machine; the "
              "last row says how many cores each configuration had. "
              + ("The kernel's autogroup scheduling is on here (/proc/sys/kernel/sched_autogroup_enabled): on a "
                 "busy machine the cores are shared between sessions rather than processes, so a second worker in "
                 "the same session need not get more CPU, and only a quiet machine shows the scaling." if autogroup
                 else ""), ""]
    loads = {a: r["load"].removeprefix("load average ") for a, r in results.items()}
    busy = max(float(v.split()[0]) for v in loads.values()) > (os.cpu_count() or 1)
    # The load average counts every runnable thread, those of other sessions' lowest-priority work
    # too; the share probe says whether this benchmark had the cores all the same.
    had_cores = bool(probe) and probe["gain"] >= 1.8
    caveat = ""
    if busy and had_cores:
        caveat = (" The load average counts other sessions' work too, but the share probe shows the benchmark had "
                  "the cores (other work ran at the lowest priority in its own scheduler groups).")
    elif busy:
        caveat = (" The machine was shared and loaded beyond its cores: these figures are ratios under load, "
                  "not the scaling of an idle machine; rerun the command on a quiet one.")
    lines += ["Load average at each configuration's end: " + "; ".join(f"{_label(a)}: {v}" for a, v in loads.items())
              + "." + caveat, ""]
    if small:
        lines += [f"Small maps (the first {small_n} images, {small[2]['pairs']} pairs): 2 Ray workers "
                  f"{small[2]['stages_wall_s']:.1f} s, single process {small[0]['stages_wall_s']:.1f} s "
                  f"(load average {small[2]['load'].removeprefix('load average ')} / "
                  f"{small[0]['load'].removeprefix('load average ')}): the actor pools' start-up "
                  f"{'is already repaid' if small[2]['stages_wall_s'] < small[0]['stages_wall_s'] else 'is not repaid yet'} "
                  f"at this size.", ""]
    from fuseloc.jobs.map_geometry import AUTO_ACTORS, GeometryConfig

    lines += [f"The default (`--actors` unset, `GeometryConfig(actors=None)`): {AUTO_ACTORS} Ray workers for a map "
              f"of `ray_min_images` ({GeometryConfig().ray_min_images}) images or more, the single process below "
              "(jobs/map_geometry.py says which measurement set them); `--actors N` forces N workers (0: the single "
              "process).", ""]
    return "\n".join(lines)


def write_section(doc: Path, text: str) -> None:
    """Replace (or append) the section in `doc`, keeping every other section as it is."""
    old = doc.read_text() if doc.is_file() else "# Scale\n\nMeasured scaling figures, one section per measurement.\n"
    pattern = re.compile(rf"^## {re.escape(SECTION)}\n.*?(?=^## |\Z)", re.S | re.M)
    new = pattern.sub(lambda _: text + "\n", old) if pattern.search(old) else old.rstrip("\n") + "\n\n" + text
    doc.write_text(new.rstrip("\n") + "\n")


def measure(args) -> dict:
    """Run every configuration; the raw results (also written to `--json` after each one)."""
    from fuseloc.jobs.ray_runtime import init_ray
    from fuseloc.pipeline.features.registry import default_config
    from fuseloc.storage.manifest import load_manifest

    manifest = load_manifest(Path(args.scene)).check().resolve()
    feature = default_config(args.feature)
    work = Path(args.work)
    t = time.perf_counter()
    init_ray(num_cpus=args.num_cpus, temp_dir=work / "ray")
    small_n = args.small
    data = {"args": vars(args), "measured_at": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "ray_start_s": time.perf_counter() - t, "runs": {}, "small": {},
            "share_probe": share_probe()}
    print(f"share probe: {data['share_probe']}", flush=True)

    def save():
        if args.json:  # after every configuration: an interrupted run keeps what it measured
            Path(args.json).write_text(json.dumps(data, indent=1))

    reference = _reference(manifest, args.images)
    for r in range(args.rounds):
        for actors in args.actors:
            result = run_one(manifest, reference, feature, actors, work / f"actors-{actors}")
            result["feature_tag"] = feature.tag
            data["runs"].setdefault(str(actors), []).append(result)
            print(f"round {r + 1}, {_label(actors)}: {result['stages_wall_s']:.1f} s wall, "
                  f"{result['stages_cpu_s']:.1f} s CPU, {result['load']}", flush=True)
            save()
    if small_n:
        small_reference = _reference(manifest, small_n)
        for actors in (2, 0):
            result = data["small"][str(actors)] = run_one(manifest, small_reference, feature, actors,
                                                          work / f"small-actors-{actors}")
            print(f"first {small_n} images, {_label(actors)}: {result['stages_wall_s']:.1f} s wall, "
                  f"{result['load']}", flush=True)
            save()
    return data


def render(data: dict) -> str:
    args = argparse.Namespace(**data["args"])
    results = {int(a): _median_run(rs) for a, rs in data["runs"].items()}
    small = {int(a): r for a, r in data.get("small", {}).items()}
    command = ".venv/bin/python -m bench.geometry_scaling " + " ".join(
        ["--scene", args.scene, "--feature", args.feature, "--actors", *map(str, args.actors),
         "--rounds", str(args.rounds), "--num-cpus", str(args.num_cpus), "--small", str(args.small)]
        + (["--images", str(args.images)] if args.images else []) + (["--doc", args.doc] if args.doc else []))
    return section(args, results, data["ray_start_s"], command, args.small, small, data.get("share_probe"),
                   data.get("measured_at", time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())))


def write_doc(doc: str, text: str) -> None:
    path = Path(doc) if Path(doc).is_absolute() else ROOT / doc
    write_section(path, text)
    print(f"wrote section {SECTION!r} of {path}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="outputs/city-small", help="dataset folder or manifest with known poses")
    p.add_argument("--feature", default="sift", help="local feature (default: sift, the fastest to extract)")
    p.add_argument("--actors", type=int, nargs="+", default=[1, 2, 0], help="configurations (0: single process)")
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--images", type=int, default=None, help="only the first N database images (default: all)")
    p.add_argument("--small", type=int, default=64, metavar="N",
                   help="also time 2 workers vs the single process on the first N images, a small map (0: skip)")
    p.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray cluster")
    p.add_argument("--work", default="/tmp/geometry-scaling", help="scratch folder (deleted per configuration)")
    p.add_argument("--doc", default=None, help="markdown file to write the section into (e.g. docs/scale.md)")
    p.add_argument("--json", default=None, help="also write the raw results here")
    p.add_argument("--from-json", default=None, metavar="FILE",
                   help="write the section from the results a run saved with --json (nothing is measured)")
    args = p.parse_args(argv)

    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.from_json:
        data = json.loads(Path(args.from_json).read_text())
        data["args"]["doc"] = args.doc or data["args"].get("doc")
    else:
        data = measure(args)
    text = render(data)
    print(text)
    if args.doc:
        write_doc(args.doc, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
