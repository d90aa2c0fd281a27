"""The package's import graph: no circle anywhere in src/, and the configuration stays free of JAX."""

import ast
import subprocess
import sys
from pathlib import Path

import maxentdp
from maxentdp import policies

SRC = Path(maxentdp.__file__).parent


def import_graph(src: Path, parents: bool = False) -> dict:
    """module -> the modules of the package at ``src`` that it imports anywhere (top level or in functions).

    A module's import of a package above it (``from . import __version__``) is left out unless ``parents``:
    Python has run a package before any of its modules, so such an import closes a cycle only through the
    package's top-level imports, which test_the_package_runs_only_the_configuration_at_import checks.
    """

    def name(path: Path) -> str:
        parts = path.relative_to(src.parent).with_suffix("").parts
        return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)

    files = {name(p): p for p in src.rglob("*.py")}
    graph = {}
    for mod, path in files.items():
        package = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")
                    base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
                # `from pkg import name`: name is a submodule or an attribute of pkg
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            else:
                continue
            deps.update(n for n in names if n in files and n != mod and (parents or not mod.startswith(n + ".")))
        graph[mod] = deps
    return graph


def find_cycle(graph: dict):
    """One import cycle as a list of modules [m, ..., m], or None."""
    state = {}  # 1: on the current path, 2: done

    def visit(m, path):
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                return path[path.index(d) :] + [d]
            if d not in state and (cycle := visit(d, path + [d])):
                return cycle
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (cycle := visit(m, [m])):
            return cycle
    return None


def test_no_import_cycle_in_src():
    graph = import_graph(SRC)
    assert {"maxentdp.learner", "maxentdp.policies.gaussian", "maxentdp.trainer"} <= set(graph)
    assert "maxentdp.policies" in graph["maxentdp.learner"] and "maxentdp.policies" in graph["maxentdp.config"]
    # the learner imports the registry's policies by name (importlib)
    graph["maxentdp.learner"] |= {f"maxentdp.policies.{v.split(':')[0]}" for v in policies.POLICIES.values()}
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


def test_the_package_runs_only_the_configuration_at_import():
    # maxentdp/__init__.py imports the configuration at its top level and the API only inside functions;
    # nothing the configuration imports imports the package back (it would see it half initialised).
    tree = ast.parse((SRC / "__init__.py").read_text())
    top = {n.module for n in tree.body if isinstance(n, ast.ImportFrom)}
    top |= {a.name for n in tree.body if isinstance(n, ast.Import) for a in n.names}
    assert top <= {"_version", "config"}, top
    graph, seen, todo = import_graph(SRC, parents=True), set(), ["maxentdp.config"]
    while todo:
        m = todo.pop()
        seen.add(m)
        todo += [d for d in graph[m] if d not in seen]
    assert "maxentdp" not in seen, "the configuration imports the package back"


def test_no_module_imports_the_package_itself():
    # `from . import __version__` in a module runs maxentdp/__init__.py first (and closes a cycle when the package
    # imports that module); the version lives in maxentdp/_version.py, which imports nothing
    graph = import_graph(SRC, parents=True)
    importers = sorted(m for m, deps in graph.items() if m != "maxentdp" and "maxentdp" in deps)
    assert not importers, f"{importers} import from the package itself: import from its module instead"
    assert "maxentdp._version" in graph["maxentdp.checkpoint"] and not graph["maxentdp._version"]


def test_the_installed_version_is_the_package_version():
    import importlib.metadata

    if sys.version_info >= (3, 11):
        import tomllib
    else:
        import tomli as tomllib

    project = tomllib.loads((SRC.parent.parent / "pyproject.toml").read_text())
    # pyproject.toml declares no version of its own: setuptools reads maxentdp/_version.py
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "maxentdp._version.__version__"}
    assert importlib.metadata.version("maxentdp") == maxentdp.__version__


def test_the_check_finds_a_cycle_closed_inside_a_function(tmp_path):
    # as agent.py and sac.py had: a top-level import one way, an import inside a function the other
    src = tmp_path / "pkg"
    src.mkdir()
    (src / "__init__.py").write_text("")
    (src / "a.py").write_text("def f():\n    from .b import g\n")
    (src / "b.py").write_text("from . import c\nfrom .a import f\n")
    (src / "c.py").write_text("import os\n")
    graph = import_graph(src)
    assert graph == {"pkg": set(), "pkg.a": {"pkg.b"}, "pkg.b": {"pkg.a", "pkg.c"}, "pkg.c": set()}
    assert find_cycle(graph) == ["pkg.a", "pkg.b", "pkg.a"]


def test_the_configuration_and_the_registry_import_no_jax():
    code = (
        "import sys, maxentdp.config, maxentdp.policies as p; "
        "assert not any(m == 'jax' or m.startswith('jax.') for m in sys.modules), 'jax imported'; "
        "algo = [o for o in maxentdp.config.options() if o.name == 'algo'][0]; "
        "assert algo.choices == tuple(p.POLICIES) and set(algo.choices) == {'maxentdp', 'sac'}, algo.choices"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_sweep_and_the_checkpoint_listing_import_no_jax():
    # `maxentdp sweep`'s refusals of its options (--pin with Ray, more pinned trials than cores) come from
    # maxentdp.sweep, so importing it must not import JAX (2-3 s); flax is imported where a state is (de)serialised
    code = (
        "import sys, maxentdp.sweep, maxentdp.checkpoint as c; "
        "assert not any(m in ('jax', 'flax') or m.startswith(('jax.', 'flax.')) for m in sys.modules), 'jax imported'; "
        "assert c.latest_step(__import__('pathlib').Path('/nonexistent')) == 0"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
