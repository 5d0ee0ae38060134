"""The shape of the code base, checked from its source (DESIGN §2 and ARCHITECTURE.md).

These are the house rules a reviewer would otherwise check by eye, and they drift silently:
dependencies point one way (vcu/planner/sim → bridge → dbc), no import cycles between modules,
no function longer than ~120 lines without a stated reason, tests and benchmarks import only the
packages and ``tests.helpers`` (never another test module, never by editing ``sys.path``).
The checks read the source with :mod:`ast`, so they see every import, also those inside functions
and under ``TYPE_CHECKING``.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("bridge", "vcu", "planner", "sim", "dbc")
#: Longest function (lines from ``def`` to its last line) allowed without a reason.
MAX_FUNCTION_LINES = 120
#: A comment that states why a function must stay long; it must sit inside the function.
LONG_REASON = "# long function:"
#: Allowed package-to-package imports (DESIGN §2): the key may import the packages in its value.
ALLOWED = {
    "dbc": set(),
    "bridge": {"dbc"},
    "vcu": {"bridge", "dbc"},
    "planner": {"bridge", "dbc"},
    "sim": {"bridge", "dbc"},
}


def _sources(*folders: str) -> Iterator[Path]:
    for folder in folders:
        yield from sorted((ROOT / folder).rglob("*.py"))


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Absolute names of the modules ``path`` imports (relative imports resolved).

    Imports under ``if TYPE_CHECKING:`` count too: a cycle of type references is still two modules
    that cannot be understood (or moved) one without the other.
    """
    tree = ast.parse(path.read_text(), filename=str(path))
    here = _module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            found.add(base)
            # ``from pkg import module`` imports the module too
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


def _graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in _sources(*PACKAGES)}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        graph[name] = {m for m in _imports(path) if m in modules and m != name}
    return graph


def test_packages_import_only_in_the_allowed_direction() -> None:
    bad = []
    for module, targets in _graph().items():
        top = module.split(".")[0]
        for target in targets:
            other = target.split(".")[0]
            if other != top and other not in ALLOWED[top]:
                bad.append(f"{module} imports {target}")
    assert not bad, "DESIGN §2: vcu/planner/sim → bridge → dbc only:\n" + "\n".join(sorted(bad))


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, it = work[-1]
            for nxt in it:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        m = stack.pop()
                        on_stack.discard(m)
                        comp.append(m)
                        if m == node:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def test_the_cycle_finder_finds_a_cycle_and_only_cycles() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles_between_modules() -> None:
    # A package's __init__ importing its own submodules is not a cycle of design: leave those edges out.
    graph = {m: {t for t in ts if not t.startswith(m + ".")} for m, ts in _graph().items()}
    cycles = _cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" ⇄ ".join(c) for c in cycles)


def _long_functions(path: Path) -> Iterator[tuple[str, int]]:
    source = path.read_text()
    lines = source.splitlines()
    for node in ast.walk(ast.parse(source, filename=str(path))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            start = min([node.lineno] + [d.lineno for d in node.decorator_list])
            length = (node.end_lineno or node.lineno) - start + 1
            body = "\n".join(lines[node.lineno - 1 : node.end_lineno])
            if length > MAX_FUNCTION_LINES and LONG_REASON not in body:
                yield f"{path.relative_to(ROOT)}:{node.lineno} {node.name}", length


def test_the_length_check_sees_a_long_function(tmp_path: Path) -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    long = tmp_path / "long.py"
    long.write_text(f"def f():\n{body}\n")
    reasoned = tmp_path / "reasoned.py"
    reasoned.write_text(f"def f():\n    {LONG_REASON} one table of cases\n{body}\n")
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        assert [n for n, _ in _long_functions(long)] == ["long.py:1 f"]
        assert list(_long_functions(reasoned)) == []
    finally:
        ROOT = saved


def test_no_function_is_longer_than_the_limit_without_a_reason() -> None:
    found = [f"{name}: {n} lines" for p in _sources(*PACKAGES, "benchmarks") for name, n in _long_functions(p)]
    assert not found, (
        f"functions over {MAX_FUNCTION_LINES} lines (split them, or say why in a '{LONG_REASON}' comment):\n"
        + "\n".join(found)
    )


@pytest.mark.parametrize("folder", ["tests", "benchmarks"])
def test_tests_and_benchmarks_import_no_test_module_and_edit_no_sys_path(folder: str) -> None:
    bad = []
    for path in _sources(folder):
        if "helpers" in path.relative_to(ROOT).parts:
            continue
        for name in _imports(path):
            if name.startswith("tests") and not name.startswith("tests.helpers") and name != "tests":
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
        text = path.read_text()
        if ("sys.path.insert" in text or "sys.path.append" in text) and path.name != Path(__file__).name:
            bad.append(f"{path.relative_to(ROOT)} edits sys.path")
    assert not bad, "\n".join(sorted(set(bad)))
