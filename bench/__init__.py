"""FuseLoc's benchmarks. Run each from the repository root as a module, e.g.
`.venv/bin/python -m bench.query_speed --help`; shared helpers are in `bench.common`."""
