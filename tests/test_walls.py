"""The walls of DESIGN.md section 6, enforced on the source (not on what happens to be loaded).

Every ``.py`` under ``slamsteer/vo``, ``slamsteer/mapping``, ``slamsteer/labels`` and
``slamsteer/learn`` is parsed with :mod:`ast`:

- none of them may reach ``slamsteer.sim``: no import of it (absolute or relative, at module
  level or inside a function), no dotted name of it handed to ``importlib``, and no import of
  another ``slamsteer`` module that itself reaches it (the import graph is followed);
- the SLAM core (``vo``, ``mapping``, ``labels``) may not import ``torch`` or ``rerun`` when a
  module loads: only inside a function (the lazy place) or under ``if TYPE_CHECKING:``. A
  module-level import of another ``slamsteer`` module that imports them at module level counts.

The checker itself is tested on source strings, so a test that passes proves something.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass, field
from pathlib import Path

import pytest

PACKAGE_ROOT = Path(__file__).resolve().parents[1] / "slamsteer"
SIM_WALLED = ("vo", "mapping", "labels", "learn")
LAZY_WALLED = ("vo", "mapping", "labels")
LAZY_ONLY = ("torch", "rerun")
SIM = "slamsteer.sim"
_SIM_NAME = re.compile(r"slamsteer\.sim(\.\w+)*")


@dataclass
class Imports:
    """What one module imports: (module name, line, at module level) for each import."""

    imports: list[tuple[str, int, bool]] = field(default_factory=list)
    sim_strings: list[int] = field(default_factory=list)  # lines of "slamsteer.sim..." literals


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def parse_imports(source: str, module: str, is_package: bool = False) -> Imports:
    """Every import in ``source`` of the module named ``module`` (relative ones resolved).

    ``from a.b import c`` gives both ``a.b`` and ``a.b.c`` (``c`` may be a submodule). Imports
    under ``if TYPE_CHECKING:`` are left out (they never run).
    """
    package = module if is_package else module.rpartition(".")[0]
    out = Imports()

    def absolute(level: int, name: str | None) -> str:
        if level == 0:
            return name or ""
        parts = package.split(".")
        base = parts[: len(parts) - (level - 1)] if level > 1 else parts
        return ".".join(base + ([name] if name else []))

    def visit(node: ast.AST, top: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child, top)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                out.imports.append((alias.name, node.lineno, top))
        elif isinstance(node, ast.ImportFrom):
            base = absolute(node.level, node.module)
            out.imports.append((base, node.lineno, top))
            for alias in node.names:
                if alias.name != "*":
                    out.imports.append((f"{base}.{alias.name}", node.lineno, top))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if _SIM_NAME.fullmatch(node.value):
                out.sim_strings.append(node.lineno)
        inner = top and not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
        for child in ast.iter_child_nodes(node):
            visit(child, inner)

    for stmt in ast.parse(source).body:
        visit(stmt, True)
    return out


def _module_name(path: Path) -> tuple[str, bool]:
    rel = path.relative_to(PACKAGE_ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        return ".".join(parts[:-1]), True
    return ".".join(parts), False


def _all_modules() -> dict[str, Imports]:
    mods = {}
    for path in sorted(PACKAGE_ROOT.rglob("*.py")):
        name, is_pkg = _module_name(path)
        mods[name] = parse_imports(path.read_text(), name, is_pkg)
    return mods


def _loaded_with(name: str, mods: dict[str, Imports]) -> list[str]:
    """``name`` and its parent packages that exist in ``mods`` (importing it runs them all)."""
    parts = name.split(".")
    return [m for m in (".".join(parts[:k]) for k in range(1, len(parts) + 1)) if m in mods]


def reaches(start: str, mods: dict[str, Imports], target, module_level_only: bool) -> list[str]:
    """A chain of imports from module ``start`` to a module for which ``target(name)`` holds.

    Follows imports of ``slamsteer`` modules (only module-level ones if ``module_level_only``).
    Returns ``[start, ..., 'name:line']`` or ``[]`` when none.
    """
    seen = {start}
    stack = [(start, [start])]
    while stack:
        mod, chain = stack.pop()
        for name, line, top in mods[mod].imports:
            if module_level_only and not top:
                continue
            if target(name):
                return chain + [f"{name} (line {line} of {mod})"]
            for dep in _loaded_with(name, mods):
                if dep not in seen and dep.startswith("slamsteer"):
                    seen.add(dep)
                    stack.append((dep, chain + [dep]))
    return []


def _is_sim(name: str) -> bool:
    return name == SIM or name.startswith(SIM + ".")


def _is_lazy_only(name: str) -> bool:
    return name.split(".")[0] in LAZY_ONLY


def wall_breaches(mods: dict[str, Imports]) -> list[str]:
    """Every breach of the two walls in ``mods`` (module name -> its imports), one line each."""
    bad = []
    for mod in sorted(mods):
        layer = mod.split(".")[1] if mod.count(".") >= 1 else ""
        if layer in SIM_WALLED:
            chain = reaches(mod, mods, _is_sim, module_level_only=False)
            if chain:
                bad.append(f"{mod} reaches slamsteer.sim: {' -> '.join(chain)}")
            for line in mods[mod].sim_strings:
                bad.append(f"{mod} names slamsteer.sim in a string (line {line})")
        if layer in LAZY_WALLED:
            chain = reaches(mod, mods, _is_lazy_only, module_level_only=True)
            if chain:
                bad.append(f"{mod} imports torch/rerun when it loads: {' -> '.join(chain)}")
    return bad


def test_the_walled_layers_exist_and_are_parsed():
    mods = _all_modules()
    for layer in ("vo", "mapping", "labels"):
        found = [m for m in mods if m.startswith(f"slamsteer.{layer}.")]
        assert len(found) >= 3, (layer, found)  # the rglob really sees the layer's files
    assert "slamsteer.vo.odometry" in mods and "slamsteer.vo.local_ba" in mods
    assert any(_is_sim(name) for name, _, _ in mods["slamsteer.cli.sim"].imports)


def test_vo_mapping_labels_learn_keep_their_walls():
    assert wall_breaches(_all_modules()) == []


def _with(mods: dict[str, Imports], name: str, source: str) -> dict[str, Imports]:
    out = dict(mods)
    out[name] = parse_imports(source, name)
    return out


@pytest.mark.parametrize(
    "source",
    [
        "import slamsteer.sim\n",
        "def f():\n    import slamsteer.sim.town\n",
        "def f():\n    from slamsteer.sim.town import load_town\n",
        "class A:\n    def m(self):\n        from slamsteer import sim\n",
        "def f():\n    from ..sim import render\n",
        "def f():\n    from .. import sim\n",
        "try:\n    from ...slamsteer.sim import x\nexcept ImportError:\n    pass\n",
        "import importlib\n\ndef f():\n    return importlib.import_module('slamsteer.sim.town')\n",
        "def f():\n    import slamsteer.cli.sim  # the CLI's sim module imports the simulator\n",
    ],
)
def test_the_checker_catches_every_way_to_reach_the_simulator(source):
    mods = _all_modules()
    name = "slamsteer.vo.odometry"
    breaches = wall_breaches(_with(mods, name, mods_source(name) + "\n" + source))
    assert any(b.startswith(name) and "slamsteer.sim" in b for b in breaches), breaches


@pytest.mark.parametrize(
    "source, breach",
    [
        ("import torch\n", True),
        ("import rerun as rr\n", True),
        ("from torch import nn\n", True),
        ("try:\n    import rerun\nexcept ImportError:\n    rerun = None\n", True),
        ("class M:\n    import torch\n", True),  # a class body runs when the module loads
        # learn.model imports torch at module level: importing it is importing torch
        ("from slamsteer.learn import model\n", True),
        ("def f():\n    import torch\n", False),
        ("def f():\n    import rerun as rr\n    return rr\n", False),
        ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import torch\n", False),
    ],
)
def test_the_checker_tells_module_level_from_lazy_imports(source, breach):
    mods = _all_modules()
    name = "slamsteer.mapping.posegraph"
    breaches = wall_breaches(_with(mods, name, mods_source(name) + "\n" + source))
    assert any(b.startswith(name) and "torch/rerun" in b for b in breaches) == breach, breaches


def test_the_checker_follows_the_import_graph():
    mods = _all_modules()
    # a helper module that imports torch at module level, imported at module level by labels
    mods = _with(mods, "slamsteer.helper_x", "import torch\n")
    mods = _with(mods, "slamsteer.labels.label", mods_source("slamsteer.labels.label") + "\n"
                 "from slamsteer import helper_x\n")  # fmt: skip
    breaches = wall_breaches(mods)
    assert any(b.startswith("slamsteer.labels.label ") and "helper_x" in b for b in breaches)
    # ... and imported inside a function it is the lazy place
    mods = _with(mods, "slamsteer.labels.label", mods_source("slamsteer.labels.label") + "\n"
                 "def f():\n    from slamsteer import helper_x\n")  # fmt: skip
    assert wall_breaches(mods) == []
    # a module that reaches the simulator through another one, even inside a function
    mods = _with(mods, "slamsteer.helper_y", "from slamsteer.sim.weather import WEATHERS\n")
    mods = _with(mods, "slamsteer.mapping.loops", mods_source("slamsteer.mapping.loops") + "\n"
                 "def f():\n    import slamsteer.helper_y\n")  # fmt: skip
    assert any(b.startswith("slamsteer.mapping.loops ") for b in wall_breaches(mods))


def test_a_temp_copy_of_a_walled_file_with_a_function_level_sim_import_fails(tmp_path):
    src = PACKAGE_ROOT / "vo" / "frontend.py"
    copy = tmp_path / "frontend.py"
    copy.write_text(src.read_text() + "\n\ndef _peek():\n    import slamsteer.sim\n")
    mods = _all_modules()
    mods["slamsteer.vo.frontend"] = parse_imports(copy.read_text(), "slamsteer.vo.frontend")
    line = len(copy.read_text().splitlines())
    breaches = wall_breaches(mods)
    assert (
        "slamsteer.vo.frontend reaches slamsteer.sim: slamsteer.vo.frontend -> "
        f"slamsteer.sim (line {line} of slamsteer.vo.frontend)"
    ) in breaches
    # and every module that imports the front end inherits the breach
    assert any(b.startswith("slamsteer.mapping.build ") for b in breaches)


def mods_source(name: str) -> str:
    rel = Path(*name.split(".")[1:]).with_suffix(".py")
    return (PACKAGE_ROOT / rel).read_text()
