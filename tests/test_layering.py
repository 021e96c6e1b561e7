"""The package layering of SPEC §2: ``drma_agents -> drma_hw <- drma_sim``, the CLI composes
them and nothing imports the CLI.

Every import statement of every module is read from its syntax tree — those inside functions
too, which a lazy import hides from an import-time check — and resolved to the package it
names (relative imports included), and so is every string that is a module path (what
``importlib.import_module`` would take). ``drma_hw.cli`` is the composition root: it may import
everything; nothing else may import it. The one module named by a string against the
direction is the ``mujoco`` entry of the backend table (``drma_hw/backend_spec.py``, python-can's
interface table: the module is imported only when that backend is chosen).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: package -> the first-party packages it may import (besides itself)
ALLOWED = {
    "drma_hw": set(),
    "drma_sim": {"drma_hw"},
    "drma_agents": {"drma_hw"},
}
ROOTS = ("drma_hw.cli",)  # the composition root: imports anything, imported by nothing below it
FIRST_PARTY = ("drma_hw", "drma_sim", "drma_agents")
MODULE_PATH = re.compile(r"^(drma_hw|drma_sim|drma_agents)(\.[a-z_0-9]+)+$")
#: (file, module named by a string) allowed against the direction: the backend table's entry
BY_NAME = {("drma_hw/backend_spec.py", "drma_sim.backend")}


def _module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """(line, absolute name) of everything ``path`` imports, at any depth: a module, or
    ``module.name`` for ``from module import name`` (the name may be a submodule)."""
    module = _module_name(path, root)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out += [(node.lineno, f"{name}.{a.name}") for a in node.names]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and MODULE_PATH.match(node.value):
            if (path.relative_to(root).as_posix(), node.value) not in BY_NAME:
                out.append((node.lineno, node.value))
    return out


def _library_modules() -> list[Path]:
    files = []
    for pkg in FIRST_PARTY:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if not any(_module_name(path) == r or _module_name(path).startswith(r + ".") for r in ROOTS):
                files.append(path)
    return files


def _violations(path: Path, root: Path = ROOT) -> list[str]:
    own = _module_name(path, root).split(".")[0]
    bad = []
    for line, name in _imports(path, root):
        top = name.split(".")[0]
        rel = f"{path.relative_to(root)}:{line}"
        if any(name == r or name.startswith(r + ".") for r in ROOTS):
            bad.append(f"{rel} imports the CLI ({name}); nothing below the composition root may")
        elif top in FIRST_PARTY and top != own and top not in ALLOWED[own]:
            bad.append(f"{rel} imports {name}: {own} may import only {', '.join(sorted(ALLOWED[own])) or 'itself'}")
    return bad


def test_every_library_module_imports_only_down_the_layering() -> None:
    modules = _library_modules()
    assert len(modules) > 50  # the scan found the packages
    bad = [v for path in modules for v in _violations(path)]
    assert not bad, "imports against SPEC §2 (drma_agents -> drma_hw <- drma_sim, nothing imports the CLI):\n" + "\n".join(bad)


@pytest.mark.parametrize(
    ("where", "source", "finding"),
    [
        ("drma_sim/x.py", "def f():\n    from drma_agents.search import fewest_steps\n", "drma_sim may import only drma_hw"),
        ("drma_hw/x.py", "import drma_sim.scenes\n", "drma_hw may import only itself"),
        ("drma_agents/x.py", "from drma_sim import scenes\n", "drma_agents may import only drma_hw"),
        ("drma_hw/motion/x.py", "def f():\n    from ..cli import trial\n", "imports the CLI"),
        ("drma_agents/x.py", "from drma_hw.cli.trial import run_trial\n", "imports the CLI"),
        ("drma_agents/x.py", "from drma_hw import cli\n", "imports the CLI"),
        ("drma_hw/can/x.py", 'import importlib\nplant = importlib.import_module("drma_sim.plant")\n', "drma_hw may import only itself"),
    ],
)
def test_the_scan_finds_an_import_against_the_direction_even_inside_a_function(tmp_path, where, source, finding) -> None:
    # the same scan on a module written for the test, so it cannot pass by seeing nothing
    path = tmp_path / where
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(source, encoding="utf-8")
    (bad,) = _violations(path, tmp_path)
    assert finding in bad


def test_the_scan_allows_what_the_layering_allows(tmp_path) -> None:
    path = tmp_path / "drma_sim" / "x.py"
    path.parent.mkdir(parents=True)
    path.write_text("from drma_hw.scene import SceneLayout\nfrom .scenes import Scene\nimport numpy\n", encoding="utf-8")
    assert _violations(path, tmp_path) == []
