"""The package's layers import one way only (`avss_jax/__init__.py`).

Every module of `avss_jax` belongs to a layer, bottom to top:

    model < nn < controllers < sim < config < studies < cli < entry

(`avss_jax._x64`, `avss_jax._runtime` and `avss_jax._signals` are utilities below every layer:
they import no module of the package; `avss_jax._entry` and `avss_jax/cli/__main__.py`, the
`avss` command, and `avss_jax/__init__.py`, the lazy public API, are the top). The checks read
the source with `ast`, module-level and function-level imports alike, relative and absolute:

- no module imports a module of a higher layer;
- no two modules import each other, directly or round a loop (function-level imports included);
- a function-level import of the package or of a third-party package carries a comment, on its
  line or the line above, saying why it is not at module level (keeping JAX, NumPy or matplotlib
  out of the stdlib-only start-up of `import avss_jax` and of the `avss` command). Function-level
  imports of the standard library need none.

`check` runs them on any package; the tests run it on `avss_jax` and on small synthetic packages
that break each rule.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "avss_jax"

LAYERS = ("model", "nn", "controllers", "sim", "config", "studies", "cli", "entry")
UTILITIES = ("_x64", "_runtime", "_signals")  # below every layer; import nothing of the package
# the top: the `avss` command (`_entry`, and `cli/__main__.py` of `python -m avss_jax.cli`) and
# the package's own `__init__.py` (`""`), the lazy public API
TOP = {"_entry": "entry", "cli.__main__": "entry", "": "entry"}


def modules(root: Path, name: str) -> dict[str, Path]:
    """Dotted module name -> file, for every `.py` file under the package folder `root`."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join([name, *parts])] = path
    return out


def _in_function(tree: ast.AST) -> set[int]:
    """The ids of the import nodes inside a function (at any depth)."""
    inner = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            for sub in ast.walk(node):
                if isinstance(sub, (ast.Import, ast.ImportFrom)):
                    inner.add(id(sub))
    return inner


def imports(mod: str, path: Path, known: dict[str, Path]):
    """`(line, target, top-level name, at function level)` for every import in `path`: `target`
    is the module of the package imported (None for another package), resolved relative to `mod`."""
    tree = ast.parse(path.read_text(), str(path))
    inner = _in_function(tree)
    is_pkg = path.name == "__init__.py"
    here = mod.split(".") if is_pkg else mod.split(".")[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = alias.name if alias.name in known else None
                yield node, target, alias.name.split(".")[0], id(node) in inner
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)]
                absolute = ".".join(base + ([node.module] if node.module else []))
            else:
                absolute = node.module or ""
            for alias in node.names:
                sub = f"{absolute}.{alias.name}"
                target = sub if sub in known else absolute if absolute in known else None
                yield node, target, absolute.split(".")[0], id(node) in inner


def layer_of(mod: str, name: str) -> int:
    """The layer's index (-1: a utility)."""
    dotted = mod[len(name) + 1 :]
    rest = dotted.split(".")
    if rest[0] in UTILITIES:
        return -1
    if dotted in TOP:
        return LAYERS.index(TOP[dotted])
    if rest[0] not in LAYERS:
        raise AssertionError(f"{mod}: in no layer (add it to tests/test_layers.py)")
    return LAYERS.index(rest[0])


def _has_comment(lines: list[str], node: ast.stmt, import_lines: set[int]) -> bool:
    """A comment on the import's own lines, or on the line above it or above the run of import
    lines it is part of (one comment may explain a block of imports)."""

    def comment(line: str) -> bool:
        return "#" in line and line.split("#", 1)[1].strip() not in ("", "noqa")

    if any(comment(x) for x in lines[node.lineno - 1 : node.end_lineno]):
        return True
    above = node.lineno - 1  # 1-based number of the line above
    while above in import_lines:
        above -= 1
    return above >= 1 and lines[above - 1].strip().startswith("#")


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def check(root: Path, name: str) -> list[str]:
    """Every breach of the three rules in the package at `root` (named `name`), one line each."""
    known = modules(root, name)
    problems, graph = [], {m: set() for m in known}
    for mod, path in known.items():
        lines = path.read_text().splitlines()
        where = f"{path.relative_to(root.parent)}"
        found = list(imports(mod, path, known))
        import_lines = {i for node, *_ in found for i in range(node.lineno, node.end_lineno + 1)}
        reported = set()
        for node, target, top, in_function in found:
            if target is not None and target != mod:
                graph[mod].add(target)
                if layer_of(mod, name) == -1:
                    problems.append(f"{where}:{node.lineno}: utility {mod} imports {target}")
                elif layer_of(target, name) > layer_of(mod, name):
                    problems.append(f"{where}:{node.lineno}: {mod} imports the higher layer's {target}")
            third_party = top not in sys.stdlib_module_names and top != "__future__"
            lazy = in_function and (target is not None or third_party)
            if lazy and id(node) not in reported and not _has_comment(lines, node, import_lines):
                reported.add(id(node))
                problems.append(
                    f"{where}:{node.lineno}: function-level import of {target or top} without a "
                    "comment saying why"
                )
    for comp in cycles(graph):
        problems.append(f"import cycle: {' <-> '.join(comp)}")
    return problems


def test_avss_jax_layers():
    problems = check(PACKAGE, "avss_jax")
    assert not problems, "\n".join(problems)


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "pkg"
    for rel, text in {"__init__.py": "", **files}.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    for folder in {p.parent for p in root.rglob("*.py")}:
        (folder / "__init__.py").touch()
    return root


def test_checker_accepts_a_clean_package(tmp_path):
    root = _package(
        tmp_path,
        {
            "model/a.py": "import os\n",
            "sim/b.py": "from ..model import a\nimport numpy\n",
            "cli/c.py": (
                "def f():\n    # keeps JAX out of the command's start-up\n    from ..sim import b\n"
                "    import json\n    return b, json\n"
            ),
            "_x64.py": "import sys\n",
        },
    )
    assert check(root, "pkg") == []


def test_checker_finds_each_breach(tmp_path):
    root = _package(
        tmp_path,
        {
            "model/a.py": "from ..sim.b import x\n",  # upwards
            "sim/b.py": "x = 1\n",
            "nn/c.py": "def f():\n    from . import d  # keeps d lazy\n",  # a loop c <-> d
            "nn/d.py": "from .c import f\n",
            "cli/e.py": "def g():\n    import numpy\n    return numpy\n",  # no comment
            "_x64.py": "from .model import a\n",  # a utility importing the package
        },
    )
    problems = check(root, "pkg")
    text = "\n".join(problems)
    assert "pkg.model.a imports the higher layer's pkg.sim.b" in text
    assert "import cycle: pkg.nn.c <-> pkg.nn.d" in text
    assert "function-level import of numpy without a comment" in text
    assert "utility pkg._x64 imports pkg.model.a" in text
    assert len(problems) == 4, text
