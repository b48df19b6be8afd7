"""The packages' layers (docs/architecture.md): envs <- agent <- league <- selfplay, services.

A module may import its own layer and those below it, never one above: every ``import`` of every
module is read with ``ast`` (those inside functions too), so a lazy import counts as much as one at
the top.
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
LAYERS = ("envs", "agent", "league", "selfplay", "services")
"""From the lowest up; selfplay and services are both on top."""
ABOVE = {
    "envs": {"agent", "league", "selfplay", "services"},
    "agent": {"league", "selfplay", "services"},
    "league": {"selfplay", "services"},
}
"""What each lower layer must not import."""


def imported_packages(path: pathlib.Path, root: pathlib.Path = ROOT) -> dict[str, int]:
    """The top-level packages ``path`` imports, each with the first line that does (relative imports: its own)."""
    package = path.relative_to(root).parts[0]
    found: dict[str, int] = {}
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [package] if node.level else [node.module]
        else:
            continue
        for name in names:
            found.setdefault(name.split(".")[0], node.lineno)
    return found


def modules(layer: str) -> list[pathlib.Path]:
    return sorted((ROOT / layer).rglob("*.py"))


@pytest.mark.parametrize("layer", LAYERS)
def test_every_layer_is_a_package_with_modules(layer):
    assert (ROOT / layer / "__init__.py").is_file() and len(modules(layer)) >= 2


@pytest.mark.parametrize("layer", sorted(ABOVE))
def test_no_module_of_a_lower_layer_imports_a_higher_one(layer):
    wrong = [
        f"{path.relative_to(ROOT)}:{line} imports {package}"
        for path in modules(layer)
        for package, line in imported_packages(path).items()
        if package in ABOVE[layer]
    ]
    assert not wrong, f"{layer} may import only the layers below it: " + "; ".join(wrong)


def test_the_agent_imports_only_the_environments_of_the_project():
    imported = {package for path in modules("agent") for package in imported_packages(path)}
    assert imported & set(LAYERS) <= {"envs", "agent"}


def test_the_check_sees_lazy_and_relative_imports(tmp_path):
    module = tmp_path / "league" / "example.py"
    module.parent.mkdir()
    module.write_text(
        "from . import store\n\ndef late():\n    from selfplay.config import TrainConfig\n"
        "    import services.league_service\n"
    )
    assert imported_packages(module, tmp_path) == {"league": 1, "selfplay": 4, "services": 5}


def test_the_moved_modules_have_one_home():
    for name in ("policy", "networks", "gaussian", "features"):
        assert (ROOT / "agent" / f"{name}.py").is_file() and not (ROOT / "selfplay" / f"{name}.py").exists()
