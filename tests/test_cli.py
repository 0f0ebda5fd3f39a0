"""The `fuseloc` command line as a whole: one vocabulary of flags over every subcommand's --help,
-v/-q anywhere, --version from one place, `python -m fuseloc`, other libraries' logging routed
through ours and quiet by default. (`fuseloc run --config` reading back the config.json a run wrote
is tested in tests/test_byod.py, on the real fountain-P11 run that module makes anyway.)

"Meaning" of an argument, for the vocabulary checks: its dest, its action kind, its value type
(str and Path are both text), its choices, and the gist of its help: the text before the first
"(", ";" or ":", lower-cased (helps are written "GIST (details; default: ...)"). An argument's
"name" is its long option, or for a positional its metavar (or dest) as an option would spell
it: `localize MANIFEST CODEBOOK` and `batch localize MANIFEST --codebook` use one name twice.
"""
from __future__ import annotations

import argparse
import logging
import os
import re
import shlex
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest
import tomllib

import fuseloc
from fuseloc.jobs.cli import build_parser, iter_parsers, main

ROOT = Path(__file__).resolve().parents[1]

#: (name, aspect) -> why the same name may differ in that aspect. Every entry must be needed
#: (test_every_exception_is_needed); aspects: dest, kind, type, choices, gist, default.
EXCEPTIONS = {
    ("--preset", "gist"): "--preset is the named configuration of the command itself (jobs/cli.py's rule): a "
                          "pipeline for run, a build for map build, a scene for scene make, a service for serve, "
                          "a global descriptor for global extract; each help says which kind",
    ("--preset", "default"): "each command's own preset table has its own default",
    ("--config", "gist"): "--config is the configuration file of the command itself: run's config.json, "
                          "serve's Serve config YAML",
    ("--out", "gist"): "--out is where the command writes: a folder, or a file where the output is one file "
                       "(localize-images, submission merge-cmu, codebook export)",
    ("--out", "default"): "demo writes to outputs/demo and infra render to the repository's infra/kuberay when "
                          "not told; every other command requires --out or writes beside its input",
    ("--variant", "choices"): "only localize offers hloc: the hierarchical baseline matches 2D-2D against the "
                              "database images' local features, which batch localize, serve and "
                              "localize-images (codebook only) do not load",
    ("--version", "kind"): "before any command, `fuseloc --version` prints FuseLoc's version (argparse's "
                           "version action); after a command, --version selects a codebook store version, the "
                           "store's own word (the two never share a parser)",
    ("--version", "gist"): "see (--version, kind)",
}
#: Names exempt from "one meaning, one name": by the rule above their gist names the kind of
#: configuration, which other commands choose with the component's own flag (`--global`, `--scene`,
#: infra render's `--serve-preset` / `--serve-config`).
COMMAND_OWN = {"--preset", "--config"}


def _gist(help_text: str) -> str:
    return re.split(r"[(;:]", help_text, maxsplit=1)[0].strip().rstrip(".,").lower()


def _type(action) -> str:
    return {None: "text", str: "text", Path: "text"}.get(action.type, getattr(action.type, "__name__", str(action.type)))


def _name(action) -> str:
    longs = [o for o in action.option_strings if o.startswith("--")]
    if longs:
        return longs[0]
    word = action.metavar if isinstance(action.metavar, str) else action.dest
    return "--" + word.lower().replace("_", "-")


def _arguments():
    """(command, name, meaning, default, shown) of every visible argument of every (sub)command;
    `shown`: how --help spells it."""
    for path, parser in iter_parsers(build_parser()):
        for a in parser._actions:
            if isinstance(a, (argparse._SubParsersAction, argparse._HelpAction)) or a.help == argparse.SUPPRESS:
                continue
            meaning = {"dest": a.dest, "kind": type(a).__name__, "type": _type(a),
                       "choices": None if a.choices is None else tuple(sorted(a.choices)), "gist": _gist(a.help or "")}
            shown = a.option_strings[-1] if a.option_strings else (a.metavar if isinstance(a.metavar, str) else a.dest)
            yield " ".join(("fuseloc", *path)), _name(a), meaning, a.default, shown


ARGUMENTS = list(_arguments())


def _differences() -> dict[tuple[str, str], dict]:
    """(name, aspect) -> {value: [commands]} wherever one name is used with several values."""
    seen: dict[tuple[str, str], dict] = defaultdict(lambda: defaultdict(list))
    for command, name, meaning, default, _ in ARGUMENTS:
        for aspect, value in meaning.items():
            seen[name, aspect][value].append(command)
        if default not in (None, argparse.SUPPRESS, False):
            seen[name, "default"][repr(default)].append(command)
    return {key: dict(values) for key, values in seen.items() if len(values) > 1}


def test_the_walk_sees_every_command():
    commands = {c for c, *_ in ARGUMENTS}
    for expected in ("fuseloc codebook versions", "fuseloc codebook gc", "fuseloc map update", "fuseloc batch localize",
                     "fuseloc run", "fuseloc serve", "fuseloc infra render", "fuseloc submission cambridge"):
        assert expected in commands
    assert len(ARGUMENTS) > 250


@pytest.mark.parametrize("path", [p for p, _ in iter_parsers(build_parser())], ids=lambda p: " ".join(p) or "fuseloc")
def test_every_help_renders_every_argument(path, capsys):
    with pytest.raises(SystemExit) as e:
        main([*path, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: fuseloc{''.join(' ' + p for p in path)}")
    command = " ".join(("fuseloc", *path))
    for c, name, meaning, _, shown in ARGUMENTS:
        if c == command:
            assert meaning["gist"], f"{command}: {name} has no help"
            assert shown in text, (command, name)


def test_one_name_one_meaning():
    """The same option name means the same thing in every command (dest, kind, type, choices,
    help gist, and the defaults that are not "inherited" (None))."""
    bad = {key: values for key, values in _differences().items() if key not in EXCEPTIONS}
    assert not bad, "one name, several meanings:\n" + "\n".join(
        f"  {name} ({aspect}): " + "; ".join(f"{v!r} in {', '.join(cs)}" for v, cs in values.items())
        for (name, aspect), values in bad.items())


def test_one_meaning_one_name():
    """The same thing has the same name everywhere: one dest, one name; one help gist, one name."""
    names_of = defaultdict(set)
    for command, name, meaning, _, _ in ARGUMENTS:
        names_of["dest", meaning["dest"]].add(name)
        if name not in COMMAND_OWN:
            names_of["gist", meaning["gist"]].add(name)
    bad = {key: sorted(names) for key, names in names_of.items() if len(names) > 1}
    assert not bad, f"one meaning, several names: {bad}"


def test_every_exception_is_needed():
    differences = _differences()
    assert not [key for key in EXCEPTIONS if key not in differences], "stale entries in EXCEPTIONS"
    assert all(len(reason) > 20 for reason in EXCEPTIONS.values())


def test_every_command_accepts_verbose_and_quiet():
    for command in {c for c, *_ in ARGUMENTS} | {"fuseloc"}:
        names = {name for c, name, *_ in ARGUMENTS if c == command}
        assert {"--verbose", "--quiet"} <= names, command


def test_fuseloc_help_states_the_vocabulary_with_real_flags():
    from fuseloc.jobs.cli import VOCABULARY

    names = {name for _, name, *_ in ARGUMENTS} | {"--help"}
    mentioned = set(re.findall(r"--[a-z][a-z-]+", VOCABULARY))
    assert len(mentioned) > 10 and mentioned <= names, sorted(mentioned - names)


def _examples(text: str):
    """Example command lines: lines in ``` blocks or indented by 4+ spaces that start with
    `fuseloc `, continuation lines joined, shell comments and a trailing ` ...` (more flags) cut."""
    fenced = False
    for line in text.replace("\\\n", " ").splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        command = line.strip()
        if (fenced or line.startswith("    ")) and command.startswith("fuseloc "):
            command = re.split(r"\s#\s|\s{2,}#|;\s*done", command)[0].strip()
            yield command.removesuffix(" ...")


def test_every_documented_example_parses():
    """The commands README.md, docs/ and the command modules' docstrings show are accepted by
    the parser (renamed flags cannot linger in the documentation)."""
    import ast

    texts = {str(p.relative_to(ROOT)): p.read_text() for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]}
    for path in sorted((ROOT / "jobs").glob("*.py")):
        texts[str(path.relative_to(ROOT))] = ast.get_docstring(ast.parse(path.read_text()), clean=False) or ""
    parser = build_parser()
    examples = [(where, c) for where, text in texts.items() for c in _examples(text)]
    assert len(examples) > 50 and any(w == "README.md" for w, _ in examples)
    for where, command in examples:
        try:
            parser.parse_args(shlex.split(command)[1:])
        except SystemExit:
            pytest.fail(f"{where}: the parser rejects `{command}`")


# ----------------------------------------------------------------------------- -v/-q, --version


def test_verbosity_before_or_after_the_subcommand():
    parser = build_parser()
    build = ["map", "build", "model", "--images", "images", "--store", "store"]
    for argv, verbose, quiet in ((["-v", *build], 1, 0), ([*build, "-v"], 1, 0), (["map", "-v", *build[1:]], 1, 0),
                                 (["-v", *build, "-v"], 1, 0), ([*build, "-vv"], 2, 0), ([*build, "-q"], 0, 1),
                                 (["--verbose", "codebook", "versions", "s", "--quiet"], 1, 1), (build, 0, 0)):
        args = parser.parse_args(argv)
        assert (getattr(args, "verbose", 0), getattr(args, "quiet", 0)) == (verbose, quiet), argv


def test_version_is_written_once(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"fuseloc {fuseloc.__version__}"
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "fuseloc.__version__"}
    # setuptools itself resolves it with this package-dir layout (what `pip install` will record)
    from setuptools.config.pyprojecttoml import read_configuration

    cwd = os.getcwd()
    try:
        os.chdir(ROOT)
        assert read_configuration(ROOT / "pyproject.toml")["project"]["version"] == fuseloc.__version__
    finally:
        os.chdir(cwd)


def test_python_m_fuseloc():
    run = subprocess.run([sys.executable, "-m", "fuseloc", "--version"], capture_output=True, text=True, timeout=60,
                         check=False)
    assert run.returncode == 0 and run.stdout.strip() == f"fuseloc {fuseloc.__version__}"
    run = subprocess.run([sys.executable, "-m", "fuseloc", "codebook", "verify", "/nonexistent/store"],
                         capture_output=True, text=True, timeout=60, check=False)
    assert run.returncode == 2 and "fuseloc: error:" in run.stderr and "no such codebook store folder" in run.stderr


@pytest.mark.parametrize("argv,message", [
    (["map", "update", "m", "--new-images", "x", "--images", "i", "--store", "s", "--out", "o"],
     "--new-images was renamed --new-model"),
    (["batch", "localize", "d", "--codebook", "c", "--out", "o", "--features", "f"], "--features was renamed --feature-dir"),
    (["batch", "localize", "d", "--codebook", "c", "--out", "o", "--plots"], "--no-plots turns them off"),
    (["run", "d", "--out", "o", "--num-clusters", "16"], "--num-clusters was renamed --vlad-clusters"),
    (["codebook", "build", "--model", "m", "--global", "g.npz", "--out", "o"], "--global was renamed --global-descriptors"),
])
def test_renamed_flags_fail_naming_the_new_one(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err


# ----------------------------------------------------------------------------- logging


def _log_probe(capsys, *flags) -> str:
    """Run a command with `flags`, then log from FuseLoc, FAISS and Ray; what reached stderr."""
    assert main([*flags, "run", "--list-presets"]) == 0
    capsys.readouterr()
    logging.getLogger("fuseloc.jobs.probe").info("ours-info")
    logging.getLogger("fuseloc.jobs.probe").debug("ours-debug")
    logging.getLogger("fuseloc.jobs.probe").warning("ours-warning")
    logging.getLogger("faiss.loader").info("faiss-info")
    logging.getLogger("faiss.loader").warning("faiss-warning")
    return capsys.readouterr().err


def test_other_libraries_are_quiet_unless_verbose(capsys):
    err = _log_probe(capsys)
    assert "ours-info" in err and "ours-debug" not in err and "faiss-info" not in err and "faiss-warning" in err
    assert re.search(r"\d\d:\d\d:\d\d INFO fuseloc\.jobs\.probe: ours-info", err)
    err = _log_probe(capsys, "-v")
    assert "ours-debug" in err and re.search(r"INFO faiss\.loader: faiss-info", err)
    err = _log_probe(capsys, "-q")
    assert "ours-info" not in err and "ours-warning" in err and "faiss-warning" not in err
    _log_probe(capsys)  # leave the default behind


def test_ray_logging_goes_through_ours(tmp_path, capsys):
    """A Ray command (`serve --write-config`: no cluster is started) imports Ray before logging
    is set up; Ray's own console handler is gone and its records obey -v."""
    codebook = tmp_path / "codebook.npz"
    codebook.write_bytes(b"")
    assert main(["serve", str(codebook), "--write-config", str(tmp_path / "serve.yaml")]) == 0
    ray_logger = logging.getLogger("ray")
    assert ray_logger.propagate and not [h for h in ray_logger.handlers if isinstance(h, logging.StreamHandler)]
    capsys.readouterr()
    logging.getLogger("ray._private.worker").info("ray-info")
    assert "ray-info" not in capsys.readouterr().err
    assert main(["serve", str(codebook), "--write-config", str(tmp_path / "serve.yaml"), "-v"]) == 0
    capsys.readouterr()
    logging.getLogger("ray._private.worker").info("ray-info")
    assert re.search(r"INFO ray\._private\.worker: ray-info", capsys.readouterr().err)
    assert main(["-q", "run", "--list-presets"]) == 0 and main(["run", "--list-presets"]) == 0  # back to default


def test_pycolmap_glog_follows_the_verbosity():
    """pycolmap logs through glog (C++): its threshold follows -v, set before pycolmap is
    imported (GLOG_minloglevel, inherited by Ray's local workers) and after (pycolmap.logging)."""
    script = ("import sys; from fuseloc.jobs.cli import main\n"
              "main(['run', '--list-presets']); import pycolmap; pycolmap.logging.info('glog-default')\n"
              "main(['-v', 'run', '--list-presets']); pycolmap.logging.info('glog-verbose')\n"
              "main(['run', '--list-presets']); pycolmap.logging.info('glog-again')\n")
    env = {k: v for k, v in os.environ.items() if k != "GLOG_minloglevel"}
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env,
                         check=False)
    assert run.returncode == 0, run.stderr
    assert "glog-default" not in run.stderr and "glog-verbose" in run.stderr and "glog-again" not in run.stderr
