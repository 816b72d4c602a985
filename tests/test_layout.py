"""The package's folders are the pipeline's stages, and imports only run forward: a module
imports the shared utilities, its own stage and the stages before it, never a later one."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "hrftc_gen"
#: The stages in pipeline order; the top-level modules are the shared utilities (0) and the
#: command line, which sits on everything.
STAGES = {"symbolic": 1, "emit": 2, "run": 3, "studies": 4}
CLI = 5


def _rank(parts: tuple[str, ...]) -> int:
    """The stage of the module at ``parts`` (inside the package)."""
    if parts and parts[0] in STAGES:
        return STAGES[parts[0]]
    return CLI if parts == ("cli",) else 0


def _imported(module: tuple[str, ...], tree: ast.AST) -> set[tuple[str, ...]]:
    """What ``module`` imports from the package, as paths inside it (function-level imports
    included): the module a name comes from, or the module or name a package gives."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                source = module[:len(module) - node.level]
                source += tuple(node.module.split(".")) if node.module else ()
            elif node.module and node.module.split(".")[0] == "hrftc_gen":
                source = tuple(node.module.split(".")[1:])
            else:
                continue
            if _is_package(source):  # from a package: its modules or its own names
                found.update(source + (a.name,) for a in node.names)
            else:
                found.add(source)
        elif isinstance(node, ast.Import):
            found.update(tuple(a.name.split(".")[1:]) for a in node.names
                         if a.name.split(".")[0] == "hrftc_gen")
    return found


def _is_package(target: tuple[str, ...]) -> bool:
    return (PACKAGE.joinpath(*target) / "__init__.py").exists()


def _exists(target: tuple[str, ...]) -> bool:
    """``target`` is a module or package of hrftc_gen, or a name a package's __init__ defines."""
    path = PACKAGE.joinpath(*target)
    if path.with_suffix(".py").exists() or _is_package(target):
        return True
    init = PACKAGE.joinpath(*target[:-1]) / "__init__.py"
    if not target or not init.exists():
        return False
    defined = {name.id for node in ast.parse(init.read_text()).body if isinstance(node, ast.Assign)
               for name in node.targets if isinstance(name, ast.Name)}
    return target[-1] in defined


def test_every_module_lives_in_a_stage_folder_or_is_shared():
    top = sorted(p.stem for p in PACKAGE.glob("*.py"))
    assert top == ["__init__", "cli", "errors", "files", "tomlfile"]
    assert sorted(p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()) == sorted(STAGES)


def test_imports_run_forward():
    backward, missing = [], []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = path.relative_to(PACKAGE).with_suffix("").parts
        if module[-1] == "__init__":
            module = module[:-1] + ("__init__",)
        for target in _imported(module, ast.parse(path.read_text())):
            if _rank(target) > _rank(module):
                backward.append(f"{'.'.join(module)} imports {'.'.join(target)}")
            if not _exists(target):  # a lazy import left behind by a move fails only when run
                missing.append(f"{'.'.join(module)} imports {'.'.join(target)}")
    assert not backward, backward
    assert not missing, missing
    # the check sees imports at all (a walk that found none would pass)
    assert ("symbolic", "model") in _imported(("symbolic", "estimation"),
                                              ast.parse((PACKAGE / "symbolic" / "estimation.py").read_text()))
