"""The library never imports the command line (the CLI layer only parses and calls)."""

from __future__ import annotations

import ast

from conftest import REPO


def test_library_modules_do_not_import_the_cli():
    offenders = []
    for path in (REPO / "ppacap").rglob("*.py"):
        relative = path.relative_to(REPO)
        if relative.parts[1] == "cli" or relative.name == "__main__.py" and len(relative.parts) == 2:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module:
                names.append(node.module)
            offenders += [f"{relative}: {name}" for name in names if name.startswith(("ppacap.cli", "typer"))]
    assert not offenders
