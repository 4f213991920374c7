"""The folders keep meaning what they say: each imports only the folders below it, and the library
never imports the command line (the CLI layer only parses and calls)."""

from __future__ import annotations

import ast

from conftest import REPO

SHARED = {"errors", "topics", "progress", "__version__"}
"""Top-level modules every folder may use."""

BELOW_STAGES = {"messages", "geometry", "artifacts", "pipeline", "backends", "sim", "perception", "planning", "reconstruction", "bodyfit"}
ALLOWED = {
    "messages": set(),
    "geometry": {"messages"},
    "artifacts": {"messages", "geometry"},
    "pipeline": {"messages", "geometry", "artifacts"},
    "backends": {"messages", "geometry", "artifacts"},
    "sim": {"messages", "geometry", "artifacts", "backends", "pipeline"},  # pipeline: the cache directory (the body preview)
    "perception": {"messages", "geometry", "pipeline", "sim"},  # sim: train-heading walks the simulated actor
    "planning": {"messages", "geometry", "pipeline", "backends", "sim"},  # sim: the truth-mesh planners ray cast the actor
    "reconstruction": {"messages", "geometry", "artifacts", "pipeline"},
    "bodyfit": {"messages", "geometry", "artifacts", "pipeline", "sim", "reconstruction"},  # sim: the anny body model
    "stages": BELOW_STAGES,
    "live": BELOW_STAGES | {"stages"},
    "evaluation": BELOW_STAGES | {"stages", "live"},
    "viewer": {"messages", "geometry", "artifacts", "pipeline"},  # pipeline: the input checks
    "cli": BELOW_STAGES | {"stages", "live", "evaluation", "viewer"},
}
"""The ppacap folders each folder may import. A new folder is added here with its place."""


def ppacap_imports(tree: ast.AST) -> list[str]:
    """The first name under ``ppacap`` of every ppacap import (``ppacap.geometry.camera`` -> geometry)."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "ppacap":
            parts = node.module.split(".")
            found += [parts[1]] if len(parts) > 1 else [alias.name for alias in node.names]
        elif isinstance(node, ast.Import):
            found += [alias.name.split(".")[1] for alias in node.names if alias.name.startswith("ppacap.")]
    return found


def test_every_folder_imports_only_the_folders_below_it():
    offenders, folders = [], set()
    for path in sorted((REPO / "ppacap").rglob("*.py")):
        relative = path.relative_to(REPO / "ppacap")
        if len(relative.parts) == 1:
            continue  # __init__, __main__ and the shared top-level modules
        folder = relative.parts[0]
        folders.add(folder)
        allowed = ALLOWED.get(folder, set()) | SHARED | {folder}
        offenders += [f"{relative}: imports ppacap.{name}" for name in ppacap_imports(ast.parse(path.read_text())) if name not in allowed]
    assert folders == set(ALLOWED), "every folder has its place in ALLOWED"
    assert not offenders


def test_shared_top_level_modules_import_no_folder():
    for name in ("errors", "topics", "progress"):
        assert set(ppacap_imports(ast.parse((REPO / "ppacap" / f"{name}.py").read_text()))) <= SHARED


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
