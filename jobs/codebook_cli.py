"""`fuseloc codebook ...`: fused codebooks, and the versioned stores that hold them.

    fuseloc codebook build --model runs/fountain/map-.../model --global-descriptors runs/fountain/global-...-db.npz \\
        --fusion paper --lambda 0.3 --out runs/fountain      # features: from the map's map.json
    fuseloc codebook versions stores/city                    # every version: points, dim, feature, global, ...
    fuseloc codebook verify s3://maps/city                   # every chunk against its checksum; exit 1 if bad
    fuseloc codebook gc stores/city --keep 3 --dry-run       # what gc would remove
    fuseloc codebook export stores/city --version v000002 city-v2.npz
    fuseloc codebook import runs/fountain/codebook-....npz stores/fountain

A store is a folder or an fsspec URL (`s3://bucket/maps/city`: credentials and endpoint from the
environment, AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY / AWS_ENDPOINT_URL). `verify` exits 0
when every version checked is intact and 1 when one is not, naming the version, the array and the
chunk; a store that cannot be read at all is an error (exit 2). `gc` never removes a published
version unless `--keep` says so.
"""
from __future__ import annotations

import sys

from .cli_options import (
    add_feature_dir_arg,
    add_fusion_args,
    add_local_feature_args,
    add_version_arg,
    fusion_from_args,
    map_feature_config,
    renamed,
)


def _codebook_build(args) -> int:
    from pathlib import Path

    from ..pipeline.fusion import fusion_preset
    from .localize_set import FEATURES_DIR, build_codebook_stage

    feature, map_store = map_feature_config(args, args.model)
    if args.feature_dir:
        feature_dir = Path(args.feature_dir)
    elif map_store is not None:  # the map's store is <feature_dir>/<feature tag>
        feature_dir = map_store.parent
    else:
        feature_dir = Path(args.out) / FEATURES_DIR
    fusion = fusion_from_args(fusion_preset(args.fusion), args)
    print(build_codebook_stage(args.model, feature, feature_dir, args.global_descriptors, fusion, args.out,
                               overwrite=args.overwrite))
    return 0


# ----------------------------------------------------------------------------- stores


def open_store(url_or_path: str):
    """The CodebookStore at a folder or URL; a .npz file, a missing folder or a folder that is
    not a store is a clear error (FormatError) rather than an empty listing."""
    from pathlib import Path

    from ..core.errors import FormatError
    from ..storage.codebook_store import CodebookStore
    from ..storage.codebook_store.layout import STAGING, STORE_FILE, VERSIONS
    from ..storage.codebooks import is_url

    if not is_url(url_or_path):
        p = Path(url_or_path)
        if p.is_file():
            raise FormatError(p, None, "a codebook file, not a codebook store folder (the store commands take a store; "
                                       "`fuseloc codebook import` makes one from a .npz)")
        if not p.is_dir():
            raise FormatError(p, None, "no such codebook store folder")
    store = CodebookStore(url_or_path)
    if not (store.root.exists(STORE_FILE) or store.root.list(VERSIONS) or store.root.list(STAGING)):
        raise FormatError(store.url, None, "not a codebook store (no fuseloc-store.json, no versions)")
    return store


def _text(value) -> str:
    return "-" if value is None or value == "" else str(value)


def version_summary(store, version: str) -> dict:
    """One version's listing: its manifest (points, dim, parent, published) and what its meta
    says about how it was built (feature, global descriptor, fusion, observations). A version
    whose data cannot be opened is listed with `error`."""
    from ..core.errors import FuseLocError

    manifest = store.manifest(version)
    row = {"version": version, "points": manifest.get("num_points"), "dim": manifest.get("dim"),
           "parent": manifest.get("parent"), "published": manifest.get("published"), "observations": None,
           "feature": None, "global": None, "fusion": None, "error": None}
    try:
        meta = store.open(version).meta
    except FuseLocError as e:
        row["error"] = str(e)
        return row
    row["observations"] = meta.get("num_observations")
    row["feature"] = (meta.get("local_features") or {}).get("tag") or (meta.get("local_features") or {}).get("name")
    row["global"] = _global_tag(meta.get("global_descriptor") or {})
    row["fusion"] = meta.get("fusion_tag")
    return row


def _global_tag(recorded: dict) -> str | None:
    """The global descriptor's provenance tag (`vlad64-aliked-n16-k1024-r1024`), else its name."""
    if not recorded:
        return None
    try:
        from ..core.configs import config_from_dict
        from ..pipeline.global_features.base import GlobalConfig
        from .localize_set import global_tag

        return global_tag(config_from_dict(GlobalConfig, recorded["config"]))
    except Exception:  # noqa: BLE001 (an older or foreign meta: its name is still worth showing)
        return recorded.get("name")


VERSION_COLUMNS = ("version", "points", "dim", "observations", "feature", "global", "fusion", "parent", "published")


def _versions(args) -> int:
    import json

    store = open_store(args.store)
    rows = [version_summary(store, v) for v in store.versions()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print(f"{store.url}: no published version", file=sys.stderr)
        return 0
    table = [VERSION_COLUMNS] + [tuple(_text(r[c]) for c in VERSION_COLUMNS) for r in rows]
    widths = [max(len(line[i]) for line in table) for i in range(len(VERSION_COLUMNS))]
    for k, line in enumerate(table):
        print("  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip())
        if k and rows[k - 1]["error"]:
            print(f"  unreadable: {rows[k - 1]['error']}")
    return 0


def verify_version(store, version: str) -> list[str]:
    """Problems of one published version ([] when intact): every per-point chunk is read (each
    read is checked against the recorded checksums), then the whole version is verified."""
    from ..core.errors import FuseLocError

    try:
        reader = store.open(version)
    except FuseLocError as e:
        return [str(e)]
    problems = []
    for start, stop in reader.chunk_ranges():
        try:
            reader.read_range(start, stop)
        except FuseLocError as e:
            problems.append(str(e))
    if not problems:
        try:
            reader.verify()
        except FuseLocError as e:
            problems.append(str(e))
    return problems


def _verify(args) -> int:
    store = open_store(args.store)
    versions = [args.version] if args.version is not None else store.versions()
    if args.version is not None:
        store.manifest(args.version)  # VersionNotFound (exit 2) names the published ones
    bad = 0
    for v in versions:
        problems = verify_version(store, v)
        if problems:
            bad += 1
            print(f"{v}: CORRUPT")
            for p in problems:
                print(f"  {p}")
        else:
            print(f"{v}: ok")
    print(f"{store.url}: {len(versions) - bad} of {len(versions)} version(s) intact", file=sys.stderr)
    return 1 if bad else 0


def gc_plan(store, keep: int | None, stale_staging_s: float | None, orphan_age_s: float) -> dict[str, list[str]]:
    """What `CodebookStore.gc` removes with these settings, without removing anything:
    {"versions": ids, "staging": staged ids aborted, "data": data folders deleted as unreferenced}.
    The same rules as the store's gc (tests/test_codebook_cli.py runs both and compares)."""
    from ..storage.codebook_store.layout import DATA, STAGING
    from ..storage.codebook_store.store import _age_s

    versions = store.versions()
    removed = versions[:-keep] if keep is not None else []
    staged = [s for s in store.staging() if stale_staging_s is not None and _age_s(s) > stale_staging_s]
    kept = [v for v in versions if v not in removed]
    referenced = {store.manifest(v)["data"] for v in kept}
    referenced |= {f"{DATA}/{s}" for s in store.root.list(STAGING) if s not in staged}
    freed = {store.manifest(v)["data"] for v in removed} | {f"{DATA}/{s}" for s in staged}
    orphans = [f"{DATA}/{name}" for name in store.root.list(DATA)
               if f"{DATA}/{name}" not in referenced | freed and _age_s(name) > orphan_age_s]
    return {"versions": removed, "staging": staged, "data": orphans}


def _gc(args) -> int:
    from ..core.errors import ConfigError

    if args.keep is not None and args.keep < 1:
        raise ConfigError(f"--keep must be >= 1 (the latest version is always kept), got {args.keep}")
    store = open_store(args.store)
    plan = gc_plan(store, args.keep, args.stale_staging, args.orphan_age)
    verb = "would remove" if args.dry_run else "removed"
    if not args.dry_run:
        # keep=None: every published version stays (the store's gc counts from the newest).
        store.gc(keep=args.keep if args.keep is not None else sys.maxsize, stale_staging_s=args.stale_staging,
                 orphan_age_s=args.orphan_age)
    for v in plan["versions"]:
        print(f"{verb} version {v}")
    for s in plan["staging"]:
        print(f"{verb} staged version {s} (begun, never published)")
    for d in plan["data"]:
        print(f"{verb} unreferenced {d}")
    n = sum(len(v) for v in plan.values())
    print(f"{store.url}: {'nothing to remove' if not n else f'{verb} {n} item(s)'}"
          f"{' (dry run: nothing was removed)' if args.dry_run else ''}", file=sys.stderr)
    return 0


def _export(args) -> int:
    from ..storage.codebook_store import export_codebook

    store = open_store(args.store)
    print(export_codebook(store.url, args.out, version=args.version))
    return 0


def _import(args) -> int:
    from pathlib import Path

    from ..core.errors import FormatError
    from ..storage.codebook_store import import_codebook
    from ..storage.codebooks import is_url

    if not Path(args.npz).is_file():
        raise FormatError(args.npz, None, "no such codebook file")
    if not is_url(args.store) and Path(args.store).is_file():
        raise FormatError(args.store, None, "STORE must be a store folder or URL, not a file")
    if args.parent is not None:
        open_store(args.store).manifest(args.parent)  # VersionNotFound (exit 2) names the published ones
    print(import_codebook(args.npz, args.store, chunk_points=args.chunk_points, parent=args.parent))
    return 0


# ----------------------------------------------------------------------------- parsers


def _add_store_arg(p) -> None:
    p.add_argument("store", metavar="STORE", help="codebook store (folder or URL)")


def register(subparsers) -> None:
    c = subparsers.add_parser("codebook", help="fused codebooks: build one; list, verify, collect, export, import "
                                               "versions of a store")
    csub = c.add_subparsers(dest="codebook_command", metavar="ACTION", required=True)
    cb = csub.add_parser("build", help="COLMAP model + local features + database globals -> codebook-....npz")
    cb.add_argument("--model", required=True, metavar="MODEL",
                    help="COLMAP model of the map (its points2D index the stored keypoints)")
    cb.add_argument("--global-descriptors", required=True, metavar="NPZ",
                    help="global descriptors file (.npz; the database images', from `fuseloc global extract --names db`)")
    renamed(cb, "--global", "--global-descriptors",
            " (it takes a .npz file; elsewhere --global names a global descriptor preset)")
    add_fusion_args(cb, preset="default")
    cb.add_argument("--out", required=True, help="output folder")
    add_feature_dir_arg(cb, "default: the map's, from map.json beside the model; else OUT/features")
    cb.add_argument("--overwrite", action="store_true", help="recompute even if the output file exists")
    add_local_feature_args(cb, feature=None, resize_max=None, inherited="the map's, from map.json")
    cb.set_defaults(func=_codebook_build)

    v = csub.add_parser("versions", help="list a store's published versions and how each was built",
                        description="One line per published version, oldest first: points, descriptor dim, "
                                    "observations, local feature, global descriptor, fusion, parent version, "
                                    "publication time (UTC).")
    _add_store_arg(v)
    v.add_argument("--json", action="store_true", help="print the listing as JSON (a list of objects)")
    v.set_defaults(func=_versions)

    ve = csub.add_parser("verify", help="check every chunk of a store's versions against its checksums",
                         description="Reads each version in full and compares every chunk with the checksum "
                                     "recorded at publication. Exit 0: intact; 1: a version is corrupt (each bad "
                                     "chunk is named: version, array, chunk, points); 2: the store cannot be read.")
    _add_store_arg(ve)
    add_version_arg(ve, "the one to check; default: every published version")
    ve.set_defaults(func=_verify)

    g = csub.add_parser("gc", help="remove a store's unreferenced data (and, with --keep, old versions)",
                        description="Deletes data folders that no published or staged version references (left "
                                    "by crashed jobs, once older than --orphan-age), aborts staged versions older "
                                    "than --stale-staging, and with --keep removes all but the newest N versions.")
    _add_store_arg(g)
    g.add_argument("--keep", type=int, default=None, metavar="N",
                   help="published versions to keep, newest first (older ones are removed; default: all)")
    g.add_argument("--stale-staging", type=float, default=None, metavar="SECONDS",
                   help="abort staged versions begun more than this long ago (default: keep them; a job may "
                        "still be writing or resume them)")
    g.add_argument("--orphan-age", type=float, default=3600.0, metavar="SECONDS",
                   help="minimum age of an unreferenced data folder before it is deleted (default: 3600; a "
                        "version being begun has one for an instant)")
    g.add_argument("--dry-run", action="store_true", help="print what would be removed, remove nothing")
    g.set_defaults(func=_gc)

    e = csub.add_parser("export", help="one version of a store -> a .npz codebook")
    _add_store_arg(e)
    e.add_argument("out", metavar="OUT", help="output file (.npz codebook)")
    add_version_arg(e, "the one to export; default: the latest")
    e.set_defaults(func=_export)

    i = csub.add_parser("import", help="a .npz codebook -> a new published version of a store (created if needed)")
    i.add_argument("npz", metavar="NPZ", help="codebook file (.npz, as `fuseloc codebook build` writes it)")
    _add_store_arg(i)
    i.add_argument("--chunk-points", type=int, default=None, metavar="N",
                   help="points per store chunk (default: 65536)")
    i.add_argument("--parent", default=None, metavar="VERSION",
                   help="codebook store version this one derives from (recorded only; default: none)")
    i.set_defaults(func=_import)
