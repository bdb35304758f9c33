"""The packages depend in one direction: pfc_core <- bench_sim <- services.

Every import statement is read from the source (function-local ones too: an
import inside a function hides a cycle, it does not remove it).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Lower rank = lower layer; a module may import its own package or a lower one.
LAYERS = {"pfc_core": 0, "bench_sim": 1, "services": 2}


def project_imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported module) for every import of a project package in ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = path.relative_to(ROOT).parts[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: stays inside its own package
                names = [package]
            else:
                names = [node.module or ""]
        else:
            continue
        found += [(node.lineno, n) for n in names if n.split(".")[0] in LAYERS]
    return found


def sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_no_package_imports_a_higher_one(package):
    upward = [
        f"{path.relative_to(ROOT)}:{line} imports {module}"
        for path in sources(package)
        for line, module in project_imports(path)
        if LAYERS[module.split(".")[0]] > LAYERS[package]
    ]
    assert not upward, "imports pointing up the layers:\n" + "\n".join(upward)


def test_the_checker_sees_function_local_imports(tmp_path, monkeypatch):
    """The check must catch the kind of import that used to hide the cycle."""
    fake_root = tmp_path
    (fake_root / "bench_sim").mkdir()
    module = fake_root / "bench_sim" / "m.py"
    module.write_text("import numpy\n\ndef f():\n    from services.config import load_config\n    import services.wire\n")
    monkeypatch.setitem(globals(), "ROOT", fake_root)
    assert project_imports(module) == [(4, "services.config"), (5, "services.wire")]


def test_the_configuration_is_a_leaf():
    """services.config may use only the constant table of kinds from the project."""
    imported = {module for _, module in project_imports(ROOT / "services" / "config.py")}
    assert imported <= {"pfc_core.kinds"}, imported
    kinds = {module for _, module in project_imports(ROOT / "pfc_core" / "kinds.py")}
    assert not kinds


def test_only_assembly_builds_the_bench():
    """The config-to-objects mapping lives in services.assembly; nobody else constructs a Bench."""
    builders = []
    for package in LAYERS:
        for path in sources(package):
            if path.name in ("bench.py", "assembly.py"):
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "Bench":
                    builders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not builders, builders
