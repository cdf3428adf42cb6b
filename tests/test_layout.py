"""The package's layout is its architecture: each layer imports only the layers below it.

Layers, bottom to top (a module may import its own layer and those below, never above):
    errors                      the one exception type every layer raises
    envs                        the robots (MJX), their agents and observations
    learn, kernels              networks, normalisation, PPO, rollout, train state; Pallas steps
    credit                      semivalues, coalition games, credit modes and their extensions
    config                      TrainConfig, the record of a run's settings
    algorithm                   Algorithm 1: collect, fit the model, credit, PPO, in one scan
    run                         the loop around chunks: checkpoints, logging, devices, sizes
    views                       evaluation, plots, renders, credit views and their loading
    cli, train                  the command line
"""

from __future__ import annotations

import ast
import pathlib

import pytest

PKG = pathlib.Path(__file__).resolve().parent.parent / "mbca_jax"
LAYERS = [
    ("errors",),
    ("envs",),
    ("learn", "kernels"),
    ("credit",),
    ("config",),
    ("algorithm",),
    ("run",),
    ("views",),
    ("cli", "train"),
]
RANK = {part: i for i, parts in enumerate(LAYERS) for part in parts}


def _module(path: pathlib.Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: pathlib.Path) -> set[str]:
    """The mbca_jax modules a file imports (at any depth: local imports count too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("mbca_jax.")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "mbca_jax":
                out |= {f"mbca_jax.{a.name}" for a in node.names}
            elif node.module.startswith("mbca_jax."):
                out.add(node.module)
    return out


MODULES = {_module(p): _imports(p) for p in sorted(PKG.rglob("*.py"))}


def _layer(module: str) -> int:
    return RANK[module.split(".")[1]]


def test_every_module_has_a_layer():
    """A new top-level module or subpackage must be placed in LAYERS (and the docs' layout)."""
    tops = {m.split(".")[1] for m in MODULES if m != "mbca_jax"}
    assert tops <= set(RANK), sorted(tops - set(RANK))
    flat = sorted(p.stem for p in PKG.glob("*.py") if p.stem != "__init__")
    assert flat == ["algorithm", "cli", "config", "errors", "train"], flat


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m != "mbca_jax"))
def test_no_import_from_a_higher_layer(module):
    up = sorted(i for i in MODULES[module] if _layer(i) > _layer(module))
    assert not up, f"{module} imports from above its layer: {up}"


def test_no_import_cycle():
    """Within a layer too, the module graph has no cycle (a package's __init__ counts as the
    package)."""
    graph = {m: {i for i in deps if i in MODULES and i != m} for m, deps in MODULES.items()}
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                raise AssertionError(" -> ".join([*path, m, d]))
            if d not in state:
                visit(d, [*path, m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])


def test_ppo_math_does_not_read_the_config():
    assert not {i for i in MODULES["mbca_jax.learn.ppo"] if i.startswith("mbca_jax.config")}


def _code_lines(fn: ast.FunctionDef) -> int:
    """A function's lines, its docstring aside."""
    lines = fn.end_lineno - fn.lineno + 1
    first = fn.body[0]
    if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
        lines -= first.end_lineno - first.lineno + 1
    return lines


def test_functions_are_at_most_60_lines_of_code():
    """Small functions with one job: none of the package's has more than 60 lines besides its
    docstring (nested functions count in their parent too)."""
    long = [
        f"{p.relative_to(PKG.parent)}:{fn.lineno} {fn.name} ({_code_lines(fn)})"
        for p in sorted(PKG.rglob("*.py"))
        for fn in ast.walk(ast.parse(p.read_text()))
        if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef) and _code_lines(fn) > 60
    ]
    assert not long, long
