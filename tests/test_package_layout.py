"""The package's layout: the command line (``msfnet_caffe.cli``) is imported by nothing else, and its groups —
the root modules and the sub-packages — import each other without a circle (imports inside functions count;
``if TYPE_CHECKING:`` ones do not)."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "msfnet_caffe"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in PACKAGE.rglob("*.py")}


def _type_checking_only(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def imported_modules(name: str) -> set[str]:
    """The project's modules that module ``name`` imports, anywhere in it but ``if TYPE_CHECKING:`` blocks."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()
    stack = [ast.parse(path.read_text())]
    while stack:
        node = stack.pop()
        if _type_checking_only(node):
            continue
        stack.extend(ast.iter_child_nodes(node))
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[:len(package.split(".")) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            found.add(module)
            found.update(f"{module}.{alias.name}" for alias in node.names)
    resolved = set()
    for candidate in found:
        while candidate and candidate not in MODULES:
            candidate = candidate.rpartition(".")[0]
        if candidate and candidate != name:
            resolved.add(candidate)
    return resolved


def group(name: str) -> str:
    """A root module is its own group; a sub-package's modules are the sub-package's."""
    return ".".join(name.split(".")[:2])


def test_nothing_outside_the_command_line_imports_it():
    offenders = {name: sorted(m for m in imported_modules(name) if group(m) == "msfnet_caffe.cli")
                 for name in MODULES if group(name) not in ("msfnet_caffe.cli", "msfnet_caffe.__main__")}
    assert {name: found for name, found in offenders.items() if found} == {}


def test_the_groups_import_each_other_without_a_circle():
    edges: dict[str, set[str]] = {}
    for name in MODULES:
        for other in imported_modules(name):
            if group(other) != group(name) and group(other) != "msfnet_caffe":
                edges.setdefault(group(name), set()).add(group(other))

    def path_back(start: str) -> list[str] | None:
        """A chain of imports from ``start`` back to itself, if there is one (depth-first)."""
        stack = [(start, [start])]
        seen = set()
        while stack:
            node, chain = stack.pop()
            for nxt in edges.get(node, ()):
                if nxt == start:
                    return chain + [start]
                if nxt not in seen:
                    seen.add(nxt)
                    stack.append((nxt, chain + [nxt]))
        return None

    assert {start: path_back(start) for start in edges if path_back(start)} == {}
