"""The package's import graph: acyclic, with every import counted (those inside functions too),
no module loaded by name at run time, and every module importable in a fresh interpreter."""
import ast
import subprocess
import sys
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import imap_jax

PACKAGE = Path(imap_jax.__file__).parent
# Modules allowed to load a module by name, and why: none (evaluate.py imports its renderers
# statically, inside the functions that draw).
IMPORTLIB_USERS = set()
# the bottom module: keys and errors (ConfigError, the KEY=value parser); it imports nothing of
# the package or of envs, so any module may import it
BOTTOM = "imap_jax.keys"
NOT_IMPORTED = {"imap_jax.__main__"}   # runs the command line when imported
# the compiled stages: each gets its own settings section (keys.Section), never the whole Config
STAGES = ("imap_jax.ppo", "imap_jax.awbc", "imap_jax.networks", "imap_jax.rollout", "imap_jax.preferences",
          "imap_jax.reward_model", "imap_jax.bt_reward_model", "imap_jax.advantages", "imap_jax.algorithms")


def _modules():
    """`{dotted name: path}` of every module of the package (packages by their `__init__.py`)."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = ("imap_jax",) + path.relative_to(PACKAGE).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imports(name, path, modules):
    """Modules of the package that `name` imports anywhere in its file, and whether it names
    importlib or `__import__`."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found, dynamic = set(), False
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
            dynamic |= any(alias.name.split(".")[0] == "importlib" for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            dynamic |= base.split(".")[0] == "importlib"
            # `from pkg import mod` depends on pkg.mod when that is a module, else on pkg
            found |= {f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names}
        elif isinstance(node, ast.Name) and node.id == "__import__":
            dynamic = True
    return {m for m in found if m in modules and m != name}, dynamic


def test_the_import_graph_is_acyclic_and_static():
    modules = _modules()
    assert {"imap_jax.judges.registry", "imap_jax.judges.base", "imap_jax.preferences"} <= set(modules)
    graph, dynamic = {}, set()
    for name, path in modules.items():
        graph[name], uses_importlib = _imports(name, path, modules)
        if uses_importlib:
            dynamic.add(name)
    assert dynamic <= IMPORTLIB_USERS, f"modules loading modules by name: {sorted(dynamic - IMPORTLIB_USERS)}"
    try:
        order = list(TopologicalSorter(graph).static_order())
    except CycleError as err:
        cycle = " -> ".join(reversed(err.args[1]))
        raise AssertionError(f"import cycle (each imports the next): {cycle}") from None
    # the judges' wing depends on nothing of the trainer (the bottom module aside)
    wing = {m for m in modules if m.startswith("imap_jax.judges")}
    for name in wing:
        assert graph[name] <= wing | {BOTTOM}, f"{name} imports {sorted(graph[name] - wing - {BOTTOM})}"
    assert order.index("imap_jax.judges.registry") < order.index("imap_jax.config")
    assert graph[BOTTOM] == set(), f"{BOTTOM} imports {sorted(graph[BOTTOM])}"
    assert BOTTOM in graph["imap_jax.config"]   # config re-exports ConfigError and the parser


def test_the_stages_take_their_section_not_the_config():
    """No stage (nor a judge) imports the Config or has a parameter named `config`: each reads
    the section the trainer hands it, so a key outside it cannot be read (issue 29, item 2)."""
    modules = _modules()
    readers = STAGES + tuple(m for m in modules if m.startswith("imap_jax.judges"))
    for name in readers:
        path = modules[name]
        found, _ = _imports(name, path, modules)
        assert "imap_jax.config" not in found, f"{name} imports imap_jax.config"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.Lambda)):
                names = {a.arg for a in node.args.args + node.args.kwonlyargs}
                assert "config" not in names, f"{name}:{node.lineno} takes `config`; give it its section"


# the host side: files, clocks, processes; the compiled core (every other module) imports none of it
HOST_SIDE = {"imap_jax.host", "imap_jax.checkpoint", "imap_jax.evaluate", "imap_jax.policy", "imap_jax.sweep",
             "imap_jax.cli", "imap_jax.__main__"}
# scripts of experiments/ and benchmarks/ that read internals of the core, and why
INTERNAL_READERS = {
    "experiments/reward_model_offline.py": "fits the IPL reward source itself offline (its section, "
                                           "discounted_sum, gather_episodes, networks.mix)",
}


def test_the_core_imports_nothing_of_the_host_side():
    modules = _modules()
    for name, path in modules.items():
        if name in HOST_SIDE or name == "imap_jax":
            continue
        found, _ = _imports(name, path, modules)
        assert not found & HOST_SIDE, f"core module {name} imports the host side: {sorted(found & HOST_SIDE)}"


def test_experiments_and_benchmarks_use_the_public_api():
    """Scripts import the package through `imap_jax`'s public names (`imap_jax.__all__`) or the
    judges' wing (`imap_jax.judges`, for the judge tools); INTERNAL_READERS say why they do not."""
    root = PACKAGE.parent
    for path in sorted([*root.glob("experiments/*.py"), *root.glob("benchmarks/*.py")]):
        rel = path.relative_to(root).as_posix()
        for node in ast.walk(ast.parse(path.read_text(), rel)):
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "imap_jax":
                module = node.module
                if module.startswith("imap_jax.judges") or rel in INTERNAL_READERS:
                    continue
                assert module == "imap_jax", f"{rel}:{node.lineno} imports {module}; use imap_jax's public API"
                private = [a.name for a in node.names if a.name not in imap_jax.__all__]
                assert not private, f"{rel}:{node.lineno}: {private} are not in imap_jax.__all__"
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    assert alias.name == "imap_jax" or not alias.name.startswith("imap_jax."), \
                        f"{rel}:{node.lineno} imports {alias.name}; use imap_jax's public API"


def test_the_public_api_names_resolve():
    for name in imap_jax.__all__:
        assert getattr(imap_jax, name) is not None, name


def _top_level_imports(path):
    """The top-level package of every module `path` imports anywhere in its file (relative
    imports as the package itself)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            found.add("imap_jax" if node.level else (node.module or "").split(".")[0])
    return found


def test_the_bottom_module_imports_only_the_standard_library():
    path = _modules()[BOTTOM]
    imported = _top_level_imports(path)
    assert not imported & {"imap_jax", "envs"}, f"{BOTTOM} imports {sorted(imported & {'imap_jax', 'envs'})}"
    assert imported <= set(sys.stdlib_module_names) | {"__future__"}, sorted(imported)
    from imap_jax import config, keys   # re-exported: every old import keeps working
    assert config.ConfigError is keys.ConfigError
    assert (config.key_value, config.split_keys) == (keys.key_value, keys.split_keys)


def test_every_module_imports_in_a_fresh_interpreter():
    names = sorted(set(_modules()) - NOT_IMPORTED)
    code = "import importlib, sys\nfor name in sys.argv[1:]:\n    importlib.import_module(name)\n"
    result = subprocess.run([sys.executable, "-c", code, *names], capture_output=True, text=True,
                            cwd=PACKAGE.parent, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
