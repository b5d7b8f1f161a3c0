"""The package's layout is its architecture: floors that import only downwards, no import circles, one
concern per module (size bound), no global JAX configuration in library code, no references to files a
clone of the project does not have.

The import graph is read from the source (every ``import`` statement, at module level or inside a
function), so a circle hidden behind a late import is caught too.
"""

from __future__ import annotations

import ast
import os
import pathlib
import re
import subprocess
import sys

import pytest

PKG = pathlib.Path(__file__).resolve().parents[1] / "quadload_jax"

#: Floors, lowest first.  A module may import modules of its own floor or below; a name ending in '.*'
#: is a package with all its modules.  The applications (floor 8) do not import each other.
FLOORS = (
    ("model", "model.params", "model.vehicles", "options", "numerics", "model.draws"),
    ("model.rotors", "model.integrators", "missions", "missions.square", "missions.library", "missions.polynomial",
     "missions.heading", "missions.spec", "model.wind", "model.turbulence",
     "model.dynamics"),
    ("model.plant", "model.cable", "model.cable_events", "model.estimator", "model.prescribed"),
    ("controllers", "controllers.common", "controllers.condensed", "controllers.kalman", "controllers.laws",
     "controllers.mpc", "controllers.mpc_axes", "controllers.mpc_weights", "controllers.pd", "controllers.qp",
     "controllers.registry", "controllers.smc", "controllers.smc_adaptive",
     "controllers.mpc_actuated", "controllers.actuated_model",
     "controllers.pid_antiswing",
     "model.sensing", "model.environment", "model.wind_spec", "model.cable_step"),
    ("simulation.metrics", "missions.schedules", "missions.load_handling", "simulation.records", "simulation.sensors"),
    ("simulation.physics", "simulation.rollout"),
    ("simulation", "presets", "simulation.batch", "simulation.logfiles", "io", "plots", "controllers.gains_io", "simulation.executables"),
    ("paper",),
    ("sweep.*", "critical_mass.*", "tune.*", "stability.*", "flight.*", "viz.*", "env.*"),
    ("commands.*",),
    ("cli", "bigsweep", "__init__"),  # and every package's __main__
)
APPLICATIONS = ("sweep", "critical_mass", "tune", "stability", "flight", "viz", "env")
MAX_LINES = 400
#: functions longer than this (lines, docstring and nested functions included) are split by concern
MAX_FUNCTION_LINES = 80
#: modules directly in the package (besides ``__init__`` and ``__main__``): the rest live in packages by concern
MAX_TOP_MODULES = 10


def _modules() -> dict:
    """Dotted module name (relative to the package, '' parts joined by '.') -> file path."""
    out = {}
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__" and len(parts) > 1:
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _floor(name: str) -> int:
    if name.endswith("__main__"):  # `python -m quadload_jax.<package>`: an entry point, on the top floor
        return len(FLOORS) - 1
    for i, floor in enumerate(FLOORS):
        for entry in floor:
            if entry.endswith(".*"):
                if name == entry[:-2] or name.startswith(entry[:-1]):
                    return i
            elif name == entry:
                return i
    raise AssertionError(f"module {name!r} is on no floor: add it to FLOORS in {__file__}")


def _package_of(name: str, path: pathlib.Path) -> list:
    """The package a module's relative imports start from, as parts."""
    parts = name.split(".") if name != "__init__" else []
    return parts if path.name == "__init__.py" else parts[:-1]


def _imports(name: str, path: pathlib.Path) -> set:
    """Internal modules ``name`` imports (resolved to module names of :data:`MODULES`)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()

    def resolve(parts):
        dotted = ".".join(parts)
        if dotted in MODULES:
            return dotted
        return None

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == "quadload_jax":
                    found.add("__init__")
                elif alias.name.startswith("quadload_jax."):
                    parts = alias.name.split(".")[1:]
                    while parts and resolve(parts) is None:
                        parts = parts[:-1]
                    if parts:
                        found.add(resolve(parts))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = _package_of(name, path)
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
            elif node.module and node.module.split(".")[0] == "quadload_jax":
                base = []
            else:
                continue
            mod = (node.module or "").split(".") if node.module else []
            if not node.level:
                mod = mod[1:]
            target = base + [p for p in mod if p]
            for alias in node.names:
                sub = resolve(target + [alias.name])
                if sub is not None:
                    found.add(sub)
                elif resolve(target) is not None:
                    found.add(resolve(target))
                elif not target:
                    found.add("__init__")
    found.discard(name)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _app(name: str):
    head = name.split(".")[0]
    return head if head in APPLICATIONS else None


def test_every_module_is_on_a_floor():
    for name in MODULES:
        _floor(name)


def test_no_import_goes_up_a_floor():
    bad = [f"{a} (floor {_floor(a)}) imports {b} (floor {_floor(b)})"
           for a, deps in GRAPH.items() for b in deps if _floor(b) > _floor(a)]
    assert not bad, "upward imports:\n" + "\n".join(sorted(bad))


def test_applications_do_not_import_each_other():
    bad = [f"{a} imports {b}" for a, deps in GRAPH.items() for b in deps
           if _app(a) and _app(b) and _app(a) != _app(b)]
    assert not bad, "\n".join(sorted(bad))


def _cycle():
    """One import cycle of GRAPH as a list of names, or None (a package's ``__init__`` re-exporting its own
    modules is not a cycle with them unless a module imports the package back)."""
    state = {}
    stack = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(GRAPH.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state:
                c = visit(m)
                if c:
                    return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(GRAPH):
        if n not in state:
            c = visit(n)
            if c:
                return c
    return None


def test_no_import_circle():
    assert _cycle() is None, "import circle: " + " -> ".join(_cycle())


def test_the_graph_reader_sees_a_planted_circle(monkeypatch):
    # The checks above would pass on an empty graph: show that the reader finds real edges and a circle.
    assert "model.plant" in GRAPH["simulation.rollout"] and "model.params" in GRAPH["model.plant"]
    assert "controllers.pd" in GRAPH["controllers.registry"]
    monkeypatch.setitem(GRAPH, "model.params", GRAPH["model.params"] | {"simulation.rollout"})
    assert _cycle() is not None


def test_modules_are_small():
    big = {name: n for name, path in MODULES.items() if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert not big, f"modules over {MAX_LINES} lines (split them by concern): {big}"


def _long_functions(source: str, limit: int) -> list:
    """``(name, lines)`` of the functions (methods and nested ones too) in ``source`` longer than ``limit``."""
    return [(node.name, n) for node in ast.walk(ast.parse(source))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and (n := node.end_lineno - node.lineno + 1) > limit]


def test_functions_are_short():
    long = [f"{name}.{fn} ({n} lines)" for name, path in MODULES.items()
            for fn, n in _long_functions(path.read_text(), MAX_FUNCTION_LINES)]
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (split them): {long}"


def test_the_length_check_sees_a_long_function():
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    assert _long_functions(f"def f():\n{body}\n\ndef g():\n    pass\n", MAX_FUNCTION_LINES) == [
        ("f", MAX_FUNCTION_LINES + 1)]


def test_few_modules_at_the_top():
    top = sorted(p.name for p in PKG.glob("*.py") if p.name not in ("__init__.py", "__main__.py"))
    assert len(top) <= MAX_TOP_MODULES, f"{len(top)} modules at the package's top (move them into packages): {top}"


def _config_writes(tree) -> list:
    """Lines of ``tree`` that change JAX's global configuration: ``<...>.config.update(...)``, ``<...>.update(
    "jax_...")`` and writes of JAX/XLA environment variables (``os.environ[...] = ...``, ``.setdefault``)."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            f = node.func
            first = node.args[0] if node.args else None
            named_jax = isinstance(first, ast.Constant) and str(first.value).startswith(("jax_", "JAX_", "XLA_"))
            if f.attr == "update" and (named_jax or (isinstance(f.value, ast.Attribute) and f.value.attr == "config")):
                lines.append(node.lineno)
            if f.attr in ("setdefault", "putenv") and named_jax:
                lines.append(node.lineno)
        if isinstance(node, ast.Assign):
            for t in node.targets:
                if (isinstance(t, ast.Subscript) and isinstance(t.slice, ast.Constant)
                        and str(t.slice.value).startswith(("JAX_", "XLA_"))):
                    lines.append(node.lineno)
    return sorted(lines)


def test_library_code_sets_no_global_jax_config():
    # Precision and device counts are chosen at the command boundary (commands/), never by the library.
    bad = [f"{name}:{i}" for name, path in MODULES.items() if not (name.startswith("commands") or name == "cli")
           for i in _config_writes(ast.parse(path.read_text()))]
    assert not bad, "library code changes JAX's global configuration at " + ", ".join(bad)


def test_the_config_check_sees_the_ways_to_change_it():
    planted = ("import jax, os\njax.config.update('jax_enable_x64', True)\ncfg = jax.config\n"
               "cfg.update('jax_num_cpu_devices', 2)\nos.environ['XLA_FLAGS'] = '-x'\n"
               "os.environ.setdefault('JAX_ENABLE_X64', '1')\n")
    assert _config_writes(ast.parse(planted)) == [2, 4, 5, 6]


_ELSEWHERE = re.compile(r"NOTES\.md|\.\./shared|shared/paper")


def test_the_repository_stands_on_its_own():
    # What a clone holds must not send its reader to files it does not have.
    root = PKG.parent
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=root,
                           capture_output=True, text=True, check=True).stdout.split()
    bad = []
    for rel in files:
        f = root / rel
        if f.suffix not in (".py", ".md", ".ipynb", ".toml", ".txt", "") or f.resolve() == pathlib.Path(__file__):
            continue
        if not f.is_file():
            continue
        for i, line in enumerate(f.read_text(errors="replace").splitlines(), 1):
            if _ELSEWHERE.search(line):
                bad.append(f"{rel}:{i}")
    assert not bad, "references to files outside the repository: " + ", ".join(bad)


@pytest.mark.parametrize("module", ["quadload_jax.simulation.rollout", "quadload_jax.simulation.batch", "quadload_jax.cli"])
def test_modules_import_alone_without_setting_x64(module):
    # A fresh interpreter: importing the library leaves JAX at its float32 default.
    code = (f"import {module}, jax; import jax.numpy as jnp; "
            "assert not jax.config.jax_enable_x64; assert jnp.zeros(1).dtype == jnp.float32")
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "JAX_ENABLE_X64": "0"})


def _private_uses(path: pathlib.Path) -> list:
    """``module._name`` reads and ``from ... import _name`` imports of the package's modules in ``path``: a
    private name is its own module's business."""
    tree = ast.parse(path.read_text(), filename=str(path))
    internal = set()  # local names bound to the package's modules
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("quadload_jax")):
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__"):
                    bad.append(f"{path.name}:{node.lineno} imports {alias.name}")
                internal.add(alias.asname or alias.name)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("quadload_jax"):
                    internal.add((alias.asname or alias.name).split(".")[0])
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in internal
                and node.attr.startswith("_") and not node.attr.startswith("__")
                and node.attr not in ("_replace", "_asdict", "_fields", "_field_defaults", "_make")):
            bad.append(f"{path.name}:{node.lineno} reads {node.value.id}.{node.attr}")
    return bad


def test_no_private_name_crosses_a_module():
    bad = [b for path in MODULES.values() for b in _private_uses(path)]
    assert not bad, f"private names used outside their module (make them public or keep them home): {bad}"
