"""The library never imports the command layer (idol_rl.cli, idol_rl.commands), issue 13.

Commands sit above the library, as TorchRL keeps its scripts apart from it: a library module
that imported a command (or the CLI's hydra composition) would tie every user of the library
to the command-line configuration and make the packages depend on each other in a circle.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "idol_rl"
COMMAND_LAYER = ("idol_rl.cli", "idol_rl.commands")


def _imports(tree: ast.AST) -> list[str]:
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
    return names


def test_no_library_module_imports_the_command_layer():
    offenders = []
    for file in sorted(PACKAGE.rglob("*.py")):
        rel = file.relative_to(PACKAGE.parent).as_posix()
        if rel == "idol_rl/cli.py" or rel.startswith("idol_rl/commands/"):
            continue
        for name in _imports(ast.parse(file.read_text(), rel)):
            if any(name == c or name.startswith(c + ".") for c in COMMAND_LAYER):
                offenders.append(f"{rel} imports {name}")
    assert offenders == []


def test_every_command_lives_in_the_command_layer():
    from idol_rl.cli import COMMANDS

    assert all(target.startswith("idol_rl.commands.") for target, _ in COMMANDS.values())
