"""Every built-in plugin is checked against its protocol by mypy (`make lint`): its module
ends with `_: type[Protocol] = Class` (or a tuple of such classes), which fails to type-check
when the class drifts from `drat_cli.api`. This test checks that no built-in lacks that line."""

from __future__ import annotations

import ast
from importlib.metadata import distribution
from pathlib import Path

import pytest

from drat_cli.api import PLUGIN_GROUPS
from drat_cli.discovery import BUILTIN_DISTRIBUTION

SRC = Path(__file__).resolve().parents[1] / "src"
# the protocols a built-in of each group may be asserted against
PROTOCOLS = {
    "drat.envs": {"TaskFamily", "GoalFamily", "AnalyticFamily", "MujocoFamily"},
    "drat.backends": {"Backend"},
    "drat.bases": {"Base"},
    "drat.relabelers": {"Relabeler"},
    "drat.targets": {"ValueTarget"},
}


def builtins() -> list[tuple[str, str, str]]:
    """(group, module, class) of every entry point drat-cli registers (pyproject.toml)."""
    eps = distribution(BUILTIN_DISTRIBUTION).entry_points
    return sorted((ep.group, ep.module, ep.attr) for ep in eps if ep.group in PLUGIN_GROUPS)


def asserted(module: str) -> dict[str, str]:
    """Class name -> protocol name of the module's `_: type[P] = C` lines."""
    path = SRC / Path(*module.split(".")).with_suffix(".py")
    found: dict[str, str] = {}
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        ann, value = node.annotation, node.value
        if isinstance(ann, ast.Subscript) and ast.unparse(ann.value) == "tuple":
            assert isinstance(ann.slice, ast.Tuple)
            ann = ann.slice.elts[0]
        if not (isinstance(ann, ast.Subscript) and ast.unparse(ann.value) == "type"):
            continue
        proto = ast.unparse(ann.slice).split(".")[-1]
        names = value.elts if isinstance(value, ast.Tuple) else [value]
        found.update({ast.unparse(n): proto for n in names if n is not None})
    return found


@pytest.mark.parametrize(("group", "module", "cls"), builtins())
def test_every_builtin_is_typed_as_its_protocol(group, module, cls):
    protocol = asserted(module).get(cls)
    assert protocol is not None, f"{module} has no `_: type[...] = {cls}` line for mypy"
    assert protocol in PROTOCOLS[group], f"{cls} is asserted a {protocol}, not a {group} plugin"
