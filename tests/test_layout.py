"""The package's layout holds its import rule: every import points down (hel_torch/*/__init__.py say so).

Each module's imports of ``hel_torch`` are read from its syntax tree, lazy ones inside functions included.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "hel_torch"

# What each part may import of the package besides itself (the root modules config and configtools are parts too).
MAY_IMPORT = {
    "configtools": set(),
    "envs": set(),
    "config": {"configtools"},
    "learning": {"envs"},
    "skills": {"learning", "envs", "config", "configtools"},
    "explorers": {"skills", "learning", "envs", "config", "configtools"},
    "planning": {"skills", "envs", "configtools"},
    "experiments": {"explorers", "planning", "skills", "learning", "envs", "config", "configtools", "__init__"},
}


def part_of(module: str) -> str:
    """``hel_torch.learning.replay`` -> ``learning``; ``hel_torch`` itself -> ``__init__``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def imports_of(path: Path) -> set[str]:
    """The ``hel_torch`` modules a file imports (``from hel_torch import x`` counts as ``hel_torch.x``)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name.split(".")[0] == "hel_torch"}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "hel_torch":
            if node.module == "hel_torch":
                found |= {f"hel_torch.{alias.name}" for alias in node.names}
            else:
                found.add(node.module)
    return found


MODULES = sorted(p for p in PACKAGE.rglob("*.py") if p.parent != PACKAGE or p.stem in MAY_IMPORT)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_every_import_points_down(path):
    relative = path.relative_to(PACKAGE)
    part = relative.parts[0] if len(relative.parts) > 1 else relative.stem
    upward = {m for m in imports_of(path) if part_of(m) not in MAY_IMPORT[part] | {part}}
    assert not upward, f"{relative} ({part}) imports {sorted(upward)}; it may import only {sorted(MAY_IMPORT[part])}"


def test_every_module_belongs_to_a_part():
    loose = sorted(p.name for p in PACKAGE.glob("*.py") if p.stem not in MAY_IMPORT and p.name != "__init__.py")
    assert not loose, f"modules at the package root outside the layout: {loose}"
    for part in MAY_IMPORT:
        if (PACKAGE / part).is_dir():
            doc = ast.get_docstring(ast.parse((PACKAGE / part / "__init__.py").read_text()))
            assert doc and "import" in doc.lower(), f"hel_torch/{part}/__init__.py: what lives there, what it imports"


def test_the_import_reader_sees_top_level_and_lazy_imports():
    """Else every rule above would hold vacuously: the agent's imports at the top of the module and
    preflight's inside a function are both found."""
    assert "hel_torch.skills.options" in imports_of(PACKAGE / "explorers" / "agent.py")
    assert "hel_torch.explorers.explorer" in imports_of(PACKAGE / "experiments" / "preflight.py")  # lazy
    assert "hel_torch.experiments" in imports_of(PACKAGE / "experiments" / "report.py")  # from a package import
