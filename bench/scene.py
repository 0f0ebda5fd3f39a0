"""Render time of the embedded scene presets, and what they contain.

    .venv/bin/python -m bench.scene [--presets tiny small] [--workers 2] [--seed 0] [--out /tmp/fuseloc-scene-bench] [--keep]

Prints, per preset: wall time of `make_scene`, CPU seconds of this process and its workers,
image counts, wall and CPU seconds per rendered pose, and the aliasing summary from scene.json (designs,
landmarks, how often shared designs are reused). Measure when the machine is quiet: the
figures scale with the cores you actually get.
"""
from __future__ import annotations

import argparse
import json
import logging
import resource
import shutil
import sys
import time
from pathlib import Path

from fuseloc.pipeline.scene import make_scene


def _cpu() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["tiny", "small"])
    ap.add_argument("--workers", type=int, default=None, help="default: all cores")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="/tmp/fuseloc-scene-bench")
    ap.add_argument("--keep", action="store_true", help="keep the rendered datasets")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    for name in args.presets:
        out = Path(args.out) / name
        shutil.rmtree(out, ignore_errors=True)
        c0, t0 = _cpu(), time.perf_counter()
        make_scene(out, name, seed=args.seed, workers=args.workers)
        wall, cpu = time.perf_counter() - t0, _cpu() - c0
        js = json.loads((out / "scene.json").read_text())
        n_db = js["num_database_images"]
        n_q = js["num_query_poses"] * len(js["conditions"])
        poses = n_db + js["num_query_poses"]
        mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
        a = js["aliasing"]
        cam = js["camera"]
        print(f"{name:<6} {cam['width']}x{cam['height']}  wall {wall:7.1f} s  cpu {cpu:7.1f} s  "
              f"{n_db} db + {n_q} query images ({js['num_query_poses']} poses x {len(js['conditions'])} conditions)  "
              f"{wall / poses:.2f} s/pose wall  {cpu / poses:.2f} s/pose cpu  {mb:.0f} MB")
        print(f"       {len(js['quads'])} quads, {len(js['buildings'])} buildings, {a['num_designs']} designs "
              f"({a['num_landmarks']} landmarks), {a['num_shared_designs']} shared designs on {a['facade_quads']} facades: "
              f"mean {a['mean_uses_of_shared']:.1f} uses, max {a['max_uses']}")
        sys.stdout.flush()
        if not args.keep:
            shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
