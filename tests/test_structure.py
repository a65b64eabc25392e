"""The package's shape (issues 13, 22): no import cycle, no function over 120 lines, short module
docs, ``ops/`` kernels only (no host execution), no citation of a design file users do not have.

Read from the source with ``ast`` (nothing is imported), so a failure names the file and line.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "placechange_jax"
MAX_FUNCTION_LINES = 120
MAX_DOCSTRING_LINES = 14  # "what a module is for in a dozen lines"
# Host execution: threads, processes, hosts (jax.distributed) and the package's room for them.
HOST_MODULES = ("threading", "_thread", "concurrent", "multiprocessing", "subprocess",
                "jax.distributed", "jax.experimental.multihost_utils", "placechange_jax.runtime")  # fmt: skip
OLD_DESIGN = "DESIGN" + ".md"  # spelt apart, so this file does not name it


def _modules(package: Path = PACKAGE) -> dict[str, Path]:
    """Dotted module name -> source file, for every ``.py`` under ``package``."""
    found = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module an ``ImportFrom`` names (relative imports resolved)."""
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    """Module -> the package modules it imports, at module level or inside functions.

    ``from pkg import name`` where ``pkg.name`` is a module is an edge to ``pkg.name``; otherwise
    it is an edge to ``pkg`` (whose ``__init__`` runs). Importing ``a.b.c`` also runs ``a.b``'s
    ``__init__``, but a parent package importing its own submodule is not a cycle worth flagging,
    so only the named module counts.
    """
    modules = _modules(package)
    root = package.name
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        edges: set[str] = set()
        for node, targets in _imports(name, path):
            if isinstance(node, ast.ImportFrom):
                base, *named = targets
                targets = [t if t in modules else base for t in named]
            edges |= {t for t in targets if t in modules and t.split(".")[0] == root}
        edges.discard(name)
        graph[name] = edges
    return graph


def _imports(name: str, path: Path) -> Iterator[tuple[ast.AST, list[str]]]:
    """``(node, modules)`` for every import of module ``name`` (its source ``path``), at module
    level or inside functions: ``import a.b`` names ``a.b``; ``from m import x`` names ``m`` and
    ``m.x`` (relative imports resolved)."""
    is_package = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield node, [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(name, is_package, node)
            yield node, [base, *(f"{base}.{alias.name}" for alias in node.names)]


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The module graph collapsed to the package's top level (``pkg.sub.m`` -> ``pkg.sub``): a
    cycle here (``runtime/`` importing ``predictors/`` while ``predictors/`` imports
    ``runtime/``) is a layering loop even when no two modules import each other."""
    top = lambda m: ".".join(m.split(".")[:2])
    out: dict[str, set[str]] = {}
    for a, edges in graph.items():
        out.setdefault(top(a), set()).update(top(b) for b in edges if top(b) != top(a))
    return out


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, ..., a]``, or None when it is acyclic (iterative DFS)."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    for start in sorted(graph):
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def long_functions(package: Path = PACKAGE, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """``file:line name (n lines)`` for every function or method longer than ``limit`` lines."""
    found = []
    for path in sorted(package.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                first = min([node.lineno] + [d.lineno for d in node.decorator_list])
                n = node.end_lineno - first + 1
                if n > limit:
                    rel = path.relative_to(package.parent)
                    found.append(f"{rel}:{node.lineno} {node.name} ({n} lines)")
    return found


def long_docstrings(package: Path = PACKAGE, limit: int = MAX_DOCSTRING_LINES) -> list[str]:
    """``file (n lines)`` for every module docstring longer than ``limit`` lines."""
    found = []
    for path in sorted(package.rglob("*.py")):
        doc = ast.get_docstring(ast.parse(path.read_text(), str(path)), clean=False)
        if doc and len(doc.strip().splitlines()) > limit:
            n = len(doc.strip().splitlines())
            found.append(f"{path.relative_to(package.parent)} ({n} lines)")
    return found


def host_execution(package: Path, under: str) -> list[str]:
    """``file:line name`` for every import of a host-execution module in ``package/under``
    (module level or inside a function), and every ``jax.distributed`` used without one."""
    root, inside = package.name, f"{package.name}.{under.replace('/', '.')}"
    found = []
    for name, path in _modules(package).items():
        if not (name == inside or name.startswith(inside + ".")):
            continue
        uses = [(node, names) for node, names in _imports(name, path)]
        uses += [(node, ["jax.distributed"]) for node in ast.walk(ast.parse(path.read_text()))
                 if isinstance(node, ast.Attribute) and node.attr == "distributed"
                 and getattr(node.value, "id", "") == "jax"]  # fmt: skip
        for node, names in uses:
            names = [f"placechange_jax{n[len(root):]}" if n.split(".")[0] == root else n
                     for n in names]  # fmt: skip
            hits = sorted(
                {n for n in names for h in HOST_MODULES if n == h or n.startswith(f"{h}.")}
            )
            rel = path.relative_to(package.parent)
            found += [f"{rel}:{node.lineno} {h}" for h in hits[:1]]
    return sorted(found)


def files_naming(text: str, root: Path = REPO, skip: tuple[str, ...] = ("docs",)) -> list[str]:
    """``path:line`` of every tracked-looking text file under ``root`` (source, config, docs
    outside ``skip``) whose text contains ``text``."""
    found = []
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root)
        if (
            not path.is_file()
            or rel.parts[0] in skip
            or any(
                part.startswith(".") or part in ("__pycache__", "outputs", "multirun")
                for part in rel.parts
            )
        ):
            continue
        if path.suffix not in (".py", ".yaml", ".yml", ".toml", ".md", ".cfg", ".txt", ""):
            continue
        try:
            lines = path.read_text().splitlines()
        except (UnicodeDecodeError, OSError):
            continue
        found += [f"{rel}:{i}" for i, line in enumerate(lines, 1) if text in line]
    return found


# ----------------------------------------------------------------------------- the checks


def test_no_import_cycle_in_the_package():
    graph = import_graph()
    assert "placechange_jax.pipeline" in graph and graph["placechange_jax.pipeline"]
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_no_import_cycle_between_the_subpackages():
    graph = package_graph(import_graph())
    assert "placechange_jax.ranking" in graph["placechange_jax.pipeline"]
    cycle = find_cycle(graph)
    assert cycle is None, "subpackage cycle: " + " -> ".join(cycle)
    assert not graph["placechange_jax.runtime"] & {"placechange_jax.predictors"}


def test_no_function_over_120_lines():
    found = long_functions()
    assert not found, "functions over 120 lines:\n" + "\n".join(found)


def test_module_docstrings_are_short():
    found = long_docstrings()
    assert not found, f"module docstrings over {MAX_DOCSTRING_LINES} lines:\n" + "\n".join(found)


def test_ops_holds_kernels_only():
    """``ops/`` imports no host execution (threads, processes, jax.distributed, the runtime room):
    a kernel is a pure function that runtime/ and predictors/ spread over threads or hosts."""
    found = host_execution(PACKAGE, "ops")
    assert not found, "host execution in ops/:\n" + "\n".join(found)


def test_nothing_outside_docs_names_the_old_design_file():
    """The normative definitions are docs/design.md, inside the project: no module, config or
    message cites a design file users do not have."""
    found = files_naming(OLD_DESIGN)
    assert not found, f"{OLD_DESIGN} cited outside docs/ (cite docs/design.md):\n" + "\n".join(
        found
    )


# ----------------------------------------------------------------------------- the checkers


def _write(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root / "pkg"


def test_the_graph_sees_every_import_form(tmp_path):
    pkg = _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "from pkg.sub import b\n",  # `from package import module`
        "pkg/sub/__init__.py": "",
        "pkg/sub/b.py": "def f():\n    from ..c import g\n",  # relative, inside a function
        "pkg/c.py": "import pkg.a\ndef g(): pass\n",  # plain import
        "pkg/d.py": "from . import c\nimport os\nfrom pkg.c import g\n",
    })  # fmt: skip
    graph = import_graph(pkg)
    assert graph["pkg.a"] == {"pkg.sub.b"}
    assert graph["pkg.sub.b"] == {"pkg.c"}
    assert graph["pkg.c"] == {"pkg.a"}
    assert graph["pkg.d"] == {"pkg.c"}
    cycle = find_cycle(graph)
    assert cycle is not None and cycle[0] == cycle[-1]
    assert set(cycle) == {"pkg.a", "pkg.sub.b", "pkg.c"}
    del graph["pkg.c"]
    assert find_cycle(graph) is None


def test_long_functions_and_docstrings_are_found(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(120))
    doc = "\n".join(f"line {i}" for i in range(31))
    pkg = _write(tmp_path, {
        "pkg/__init__.py": f'"""{doc}"""\n',
        "pkg/m.py": f'"""Short."""\n\ndef big():\n{body}\n\ndef small():\n    pass\n',
    })  # fmt: skip
    assert long_functions(pkg) == ["pkg/m.py:3 big (121 lines)"]
    assert long_docstrings(pkg) == ["pkg/__init__.py (31 lines)"]


def test_host_execution_and_citations_are_found(tmp_path):
    pkg = _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/ops/__init__.py": "",
        "pkg/ops/k.py": "import jax\ndef f():\n    from concurrent.futures import ThreadPoolExecutor\n",
        "pkg/ops/d.py": "import jax\ndef g():\n    jax.distributed.initialize()\n",
        "pkg/ops/r.py": "from ..runtime import spread\n",
        "pkg/ops/pure.py": "import jax.numpy as jnp\nfrom jax import lax\n",
        "pkg/runtime/__init__.py": "",
        "pkg/runtime/spread.py": "import threading\n",
        "docs/x.md": f"see {OLD_DESIGN}\n",
        "conf/a.yaml": f"# {OLD_DESIGN} section 5\n",
    })  # fmt: skip
    assert host_execution(pkg, "ops") == [
        "pkg/ops/d.py:3 jax.distributed",
        "pkg/ops/k.py:3 concurrent.futures",
        "pkg/ops/r.py:1 placechange_jax.runtime",
    ]  # fmt: skip
    assert files_naming(OLD_DESIGN, tmp_path) == ["conf/a.yaml:1"]


def test_a_subpackage_loop_is_found_where_modules_do_not_loop(tmp_path):
    pkg = _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/run/__init__.py": "", "pkg/run/shard.py": "from pkg.model.fam import f\n",
        "pkg/model/__init__.py": "", "pkg/model/fam.py": "def f(): pass\n",
        "pkg/model/score.py": "from pkg.run.budget import g\n",
        "pkg/run/budget.py": "def g(): pass\n",
    })  # fmt: skip
    graph = import_graph(pkg)
    assert find_cycle(graph) is None  # no module imports one that imports it back
    cycle = find_cycle(package_graph(graph))
    assert cycle is not None and set(cycle) == {"pkg.run", "pkg.model"}
