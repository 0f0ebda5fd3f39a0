"""The layer contracts, checked on the source: every `import` (module level or inside a
function) of every package module, resolved to the FuseLoc module it names.

    core      <- storage <- pipeline <- serving
                                     <- jobs (build, update, batch: never serving)
    the command-line modules (jobs/*_cli.py, jobs/cli.py, jobs/demo.py) tie jobs and serving together
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("core", "storage", "pipeline", "serving", "jobs", "infra")
#: what each layer may import (besides itself)
ALLOWED = {
    "core": set(),
    "storage": {"core"},
    "pipeline": {"core", "storage"},
    "serving": {"core", "storage", "pipeline"},
    "jobs": {"core", "storage", "pipeline"},
    "infra": {"core", "storage", "pipeline", "serving"},  # manifests are rendered from ServeConfig
}
#: the modules that compose the layers for the user: they may import anything
COMPOSERS = {"jobs.cli", "jobs.demo", "fuseloc.__main__"}


def _is_cli(module: str) -> bool:
    return module in COMPOSERS or (module.startswith("jobs.") and module.endswith("_cli"))


def _modules():
    for layer in LAYERS:
        for path in sorted((ROOT / layer).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            yield ".".join(parts), path, path.name == "__init__.py"


def _imports(module: str, path: Path, is_package: bool) -> set[str]:
    """The FuseLoc layers' modules `path` imports, as `layer.sub.module` names."""
    package = module.split(".") if is_package else module.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            names = [name]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        for name in names:
            name = name.removeprefix("fuseloc.")
            if name.split(".")[0] in LAYERS:
                out.add(name)
    return out


MODULES = list(_modules())


def test_the_contracts_see_every_package_module():
    assert len(MODULES) > 100 and {m.split(".")[0] for m, _, _ in MODULES} == set(LAYERS)


@pytest.mark.parametrize("module,path,is_package", MODULES, ids=[m for m, _, _ in MODULES])
def test_module_imports_only_its_layer_and_below(module, path, is_package):
    if _is_cli(module):
        return
    layer = module.split(".")[0]
    bad = sorted(i for i in _imports(module, path, is_package)
                 if i.split(".")[0] != layer and i.split(".")[0] not in ALLOWED[layer])
    assert not bad, f"{module} ({layer}) imports {bad}: the {layer} layer may use {sorted(ALLOWED[layer]) or 'nothing'}"


def test_the_checker_resolves_relative_imports(tmp_path):
    """The checker itself: a relative import two levels up is resolved to its layer."""
    f = tmp_path / "m.py"
    f.write_text("from ...serving.app import build_app\nimport fuseloc.core.errors\n")
    assert _imports("jobs.build.m", f, False) == {"serving.app", "core.errors"}


def test_package_code_cites_only_the_repository():
    """Facts the code relies on live in docs/, not in files outside the repository."""
    cited = [str(p.relative_to(ROOT)) for _, p, _ in MODULES if "DESIGN.md" in p.read_text()]
    assert not cited, f"{cited} cite DESIGN.md (move the fact into docs/dependencies.md)"
