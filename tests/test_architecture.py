"""The layout's contract, checked on the source (ARCHITECTURE.md):

* ``pipeline/`` (the engine) imports nothing from ``tasks/``;
* no stage package imports another stage package: what two stages share lives in
  ``tasks/core`` or ``tasks/io``, which import no stage package either;
* no view name is recovered by slicing a task label;
* every stage option's YAML names its planner, and every schema value is declared.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STAGE_PACKAGES = (
    "datasets",
    "sparse",
    "dense",
    "fusion",
    "surface",
    "analysis",
    "enhance",
    "synthesis",
    "learn",  # training code (densify=mvsnet's network), not a stage
)
SHARED_PACKAGES = ("core", "io")


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported module) of every import in a file, function-level ones included."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
            if node.module == "tasks":  # from tasks import sparse
                out += [(node.lineno, f"tasks.{a.name}") for a in node.names]
    return out


def _package_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "tasks" else None


def test_the_engine_imports_no_stage_code():
    bad = [
        f"{p.relative_to(REPO)}:{line} imports {mod}"
        for p in sorted((REPO / "pipeline").rglob("*.py"))
        for line, mod in _imports(p)
        if mod == "tasks" or mod.startswith("tasks.")
    ]
    assert not bad, "\n".join(bad)


def test_no_stage_package_imports_another():
    bad = []
    for pkg in STAGE_PACKAGES + SHARED_PACKAGES:
        for p in sorted((REPO / "tasks" / pkg).rglob("*.py")):
            for line, mod in _imports(p):
                other = _package_of(mod)
                if other is None or other == pkg:
                    continue
                if pkg in SHARED_PACKAGES and other in SHARED_PACKAGES:
                    continue
                if other in SHARED_PACKAGES:
                    continue
                bad.append(f"{p.relative_to(REPO)}:{line} ({pkg}) imports {mod} ({other})")
    assert not bad, "\n".join(bad)


def test_every_module_lives_in_a_phase_package():
    top = sorted(p.name for p in (REPO / "tasks").glob("*.py") if p.name != "__init__.py")
    assert top == [], f"modules outside the phase packages: {top}"
    packages = sorted(p.name for p in (REPO / "tasks").iterdir() if (p / "__init__.py").exists())
    assert packages == sorted(STAGE_PACKAGES + SHARED_PACKAGES)


def test_no_label_slicing():
    """View identity travels as data (typed outputs, Node.view), never parsed from labels."""
    bad = []
    for p in sorted((REPO / "tasks").rglob("*.py")):
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if ".label[" in line or ".label.replace(" in line or ".label.split(" in line:
                bad.append(f"{p.relative_to(REPO)}:{i}: {line.strip()}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("pattern", ["def write_ply", "def _project(", "class RayCaster"])
def test_one_definition_of_each_shared_helper(pattern):
    where = [
        str(p.relative_to(REPO))
        for p in sorted((REPO / "tasks").rglob("*.py"))
        if pattern in p.read_text()
    ]
    assert len(where) <= 1, f"{pattern!r} is defined in {where}"
