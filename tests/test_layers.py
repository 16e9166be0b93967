"""The import graph is one-way: every import (module top or inside a function) of every module under the project's
packages points down the layers, never up, and the task side and the hardware side never import each other.

The rule, written once (bottom to top):

    contract  ->  robots  ->  e3flow  ->  envs | deploy  ->  apps

A package may import its own modules and any package below it. ``envs`` and ``deploy`` are siblings: neither
imports the other. The application scripts in SCRIPTS sit with ``apps`` on top and may import across. The layers
below the task side import no simulator, and the contract imports nothing but numpy and torch (and the standard
library).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: bottom to top; packages that share a layer are siblings and may not import each other
LAYERS = [("contract",), ("robots",), ("e3flow",), ("envs", "deploy"), ("apps",)]
#: application scripts (run by path): they stand with the top layer and may import across
SCRIPTS = {"deploy/run_piper.py", "deploy/record.py", "deploy/calibrate.py", "deploy/check_rig.py", "envs/collect.py"}
#: third-party imports a package may not make at all
SIMULATORS = {"sapien", "mani_skill", "gymnasium", "gym", "robosuite", "mujoco", "mimicgen"}
FORBIDDEN = {"contract": SIMULATORS, "robots": SIMULATORS, "e3flow": SIMULATORS}
#: the only third-party imports a package may make (None: any)
ONLY = {"contract": {"numpy", "torch"}}

RANK = {pkg: i for i, layer in enumerate(LAYERS) for pkg in layer}
TOP = len(LAYERS) - 1


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path):
    """(line, imported module) for every import statement in the file, function-local ones included."""
    tree = ast.parse(path.read_text(), str(path))
    package = module_name(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolved against the importing module's package
                base = package[: len(package) - node.level + 1]
                yield node.lineno, ".".join(base + ([node.module] if node.module else []))
            else:
                yield node.lineno, node.module


def project_files():
    for pkg in RANK:
        yield from sorted((ROOT / pkg).rglob("*.py"))


def violations() -> list[str]:
    found = []
    for path in project_files():
        rel = path.relative_to(ROOT).as_posix()
        own = rel.split("/")[0]
        rank = TOP if rel in SCRIPTS else RANK[own]
        for line, name in imports(path):
            top = name.split(".")[0]
            where = f"{rel}:{line} imports {name}"
            if top in RANK:
                if RANK[top] > rank:
                    found.append(f"{where}: upward ({own} is below {top})")
                elif RANK[top] == rank and top != own and rel not in SCRIPTS:
                    found.append(f"{where}: sideways ({own} and {top} are siblings)")
            elif top in FORBIDDEN.get(own, ()):
                found.append(f"{where}: {own} imports no simulator")
            elif own in ONLY and top not in ONLY[own] and top not in sys.stdlib_module_names and top != "__future__":
                found.append(f"{where}: {own} imports only {sorted(ONLY[own])} and the standard library")
    return found


def test_every_package_of_a_layer_exists():
    for pkg in RANK:
        assert (ROOT / pkg / "__init__.py").is_file(), pkg
    for script in SCRIPTS:
        assert (ROOT / script).is_file(), script


def test_imports_point_down_the_layers():
    found = violations()
    assert not found, f"{len(found)} import(s) against the layers {LAYERS}:\n" + "\n".join(found)
