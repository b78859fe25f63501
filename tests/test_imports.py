"""The import graph of src/tether keeps DESIGN.md's one-way stack: no cycle between modules, no
import from a lower layer into a higher one, and no optional extra imported but through
tether.extras.require. Every import counts: module-level and function-local, absolute and
relative, and a string that names a tether module (an importlib.import_module table)."""

from __future__ import annotations

import ast
import functools
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from tether.extras import EXTRAS

SRC = Path(__file__).resolve().parents[1] / "src"

# Lowest first. A module may import from its own layer and the layers below it, never above.
# "pkg.*" is a package and everything in it; a plain name is that module alone.
LAYERS: list[tuple[str, tuple[str, ...], str]] = [
    ("base", ("tether._version", "tether.errors", "tether.atomic", "tether.extras", "tether.progress",
              "tether.domains", "tether.xla"),
     "leaves that every module may use: the version, the errors, atomic writes, the extras gate, "
     "progress lines, the domains of options and arguments"),
    ("data", ("tether.data.*",),
     "files and names → a validated Dataset; knows nothing of learning, environments or suites"),
    ("algos", ("tether.algos.*",),
     "pure update/act on prepared batches: no I/O, no engine, no environment"),
    ("policy files", ("tether.export_loader", "tether.export"),
     "a policy graph to and from NumPy and ONNX files: arrays in, files out; knows no run folder"),
    ("engine", ("tether.diagnostics", "tether.engine.*", "tether.runconfig"),
     "runs an algorithm over a Dataset into a run folder (with its monitors); knows no env"),
    ("envs", ("tether.envs.*",),
     "simulators, behaviour policies and the benchmark suites that generate Datasets"),
    ("rollouts", ("tether.rollouts", "tether.online"),
     "a run's policies acting in gymnasium environments, offline-trained or fine-tuned online"),
    ("ope", ("tether.ope.*",),
     "off-policy estimates of runs on a Dataset; model selection may roll policies out"),
    ("outputs", ("tether.report.*",),
     "what leaves tether for people: figures and the HTML report"),
    ("pipeline", ("tether.pipeline", "tether.finetune", "tether.trials", "tether.sweep"),
     "tether fit: a log to a decision, composing the engine, OPE and the report; finetune: that decision "
     "continued online in gated stages; trials and sweeps, here or on Ray"),
    ("lesson", ("tether.lesson",),
     "the lesson composes every layer below into one demonstration and its report"),
    ("face", ("tether", "tether.cli", "tether.__main__"),
     "the package face and the command: parse, call the library, print"),
]

# the import names of the optional extras (pyproject.toml's optional-dependencies)
EXTRA_MODULES = sorted({m for modules in EXTRAS.values() for m in modules})


# ---------------------------------------------------------------------- the graph, from the source


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted((SRC / "tether").rglob("*.py")):
        parts = path.relative_to(SRC).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """(imported module, line) of every import in the file: statements anywhere in it, and
    string constants that name a tether module. `from X import y` is X.y when that is a module."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.append((sub if sub in MODULES else base, node.lineno))
        elif (isinstance(node, ast.Constant) and isinstance(node.value, str)
              and "." in node.value and node.value in MODULES):  # "tether" alone is a word
            found.append((node.value, node.lineno))
    return found


def _owner(target: str) -> str | None:
    """The tether module an imported name lives in (tether.data.formats.parquet.read → ...parquet)."""
    while target and target not in MODULES:
        target = target.rpartition(".")[0]
    return target or None


@functools.cache
def graph() -> dict[str, dict[str, int]]:
    """Every tether module's imports of other tether modules, with a line of each (built on first
    use: both test workers collect this file, one runs it)."""
    graph: dict[str, dict[str, int]] = {}
    for name, path in MODULES.items():
        edges: dict[str, int] = {}
        for target, line in _imports(name, path):
            if target.split(".")[0] != "tether":
                continue
            owner = _owner(target)
            if owner is not None and owner != name:
                edges.setdefault(owner, line)
        graph[name] = edges
    return graph



def _layer(module: str) -> int:
    matches = [i for i, (_, entries, _) in enumerate(LAYERS) for e in entries
               if module == e.removesuffix(".*") or (e.endswith(".*") and module.startswith(e[:-1]))]
    assert len(matches) == 1, f"{module} is in {len(matches)} layers of LAYERS; put it in one"
    return matches[0]


def _where(module: str, line: int) -> str:
    return f"{MODULES[module].relative_to(SRC.parent)}:{line}"


# ---------------------------------------------------------------------- the rules


def test_the_graph_is_seen():
    # a parser that sees nothing passes every rule: these edges exist, one of each kind
    assert "tether.data.dataset" in graph()["tether.engine.run"]  # module level, absolute
    assert "tether.rollouts" in graph()["tether.lesson"]  # function-local
    assert "tether.report.lesson" in graph()["tether.report"]  # relative or absolute in a package
    assert "tether.data.formats.parquet" in graph()["tether.data.formats"]  # importlib by name
    assert len(MODULES) > 60


def test_every_module_has_a_layer():
    for module in MODULES:
        _layer(module)


def test_no_cycles():
    cycles, state, stack = [], {}, []

    def visit(m):  # depth first; a grey node met again closes a cycle
        state[m] = "grey"
        stack.append(m)
        for nxt in sorted(graph()[m]):
            if state.get(nxt) == "grey":
                chain = stack[stack.index(nxt):] + [nxt]
                cycles.append(" → ".join(f"{a} ({_where(a, graph()[a][b])})"
                                         for a, b in zip(chain, chain[1:], strict=False)) + f" → {nxt}")
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[m] = "black"

    for m in sorted(graph()):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_no_import_reaches_up_the_stack():
    upward = []
    for module, edges in sorted(graph().items()):
        for target, line in sorted(edges.items()):
            low, high = _layer(module), _layer(target)
            if high > low:
                upward.append(f"{_where(module, line)}: {module} ({LAYERS[low][0]}) imports "
                              f"{target} ({LAYERS[high][0]})")
    assert not upward, "imports from a lower layer into a higher one:\n" + "\n".join(upward)


def test_extras_are_imported_only_through_require():
    direct = sorted({f"{_where(name, line)}: imports {target}"
                     for name, path in MODULES.items() for target, line in _imports(name, path)
                     if target.split(".")[0] in EXTRA_MODULES})
    assert not direct, ("import these through tether.extras.require (the core must run without "
                        "them):\n" + "\n".join(direct))


# ---------------------------------------------------------------------- at run time


SCRIPT = textwrap.dedent("""
    import importlib, json, sys
    import numpy as np
    import tether
    from tether.data import Dataset, Discrete

    path = sys.argv[1] + "/x.parquet"
    obs = np.arange(8, dtype=np.float32).reshape(4, 2)
    Dataset.from_transitions(obs[:3], [0, 1, 0], [1.0, 0.0, 1.0], obs[1:], [0, 0, 1], [0, 0, 0],
                             Discrete(2)).save(path)
    out = {"file_steps": tether.load(path).num_steps,
           "suite_after_file": "tether.envs.suite" in sys.modules}
    # a training run from a file imports nothing it does not use (pandas came with pyarrow's
    # to_numpy where Ray Tune had installed it)
    tether.train(tether.load(path), "bc", {"hidden": [4]}, steps=2, chunk_size=2, progress=False)
    unused = ("pandas", "matplotlib", "gymnasium", "mujoco", "onnx", "onnxruntime", "scipy", "ray", "psycopg",
              "minari", "h5py", "tether.envs.suite", "tether.ope", "tether.report")
    out["training_imported"] = sorted(m for m in unused if m in sys.modules)
    named = tether.load("pendulum-medium-replay-v0")  # read from a shipped asset, no simulation
    out["name"] = [named.origin, named.num_steps, "tether.envs.suite" in sys.modules]
    for m in sys.argv[2].split(","):
        importlib.import_module(m)
    out["extras_loaded"] = sorted(m for m in sys.argv[3].split(",") if m in sys.modules)
    print(json.dumps(out))
""")


def test_loading_a_file_leaves_the_suite_alone_and_no_module_imports_an_extra(tmp_path):
    # one fresh interpreter: the first load is of a file, so nothing has imported the suite yet
    env = {**os.environ, "TETHER_DATA_DIR": str(tmp_path / "cache")}
    every = [m for m in MODULES if m != "tether.__main__"]  # that one runs the command
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), ",".join(every),
                           ",".join(EXTRA_MODULES)], capture_output=True, text=True, env=env,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.splitlines()[-1])
    assert out["file_steps"] == 3 and out["suite_after_file"] is False
    assert out["training_imported"] == []
    assert out["name"] == ["pendulum-medium-replay-v0", 1991, True]
    assert out["extras_loaded"] == [], "importing every tether module imported extras"


def test_the_suite_is_the_registered_source_of_names():
    from tether.data import registry
    from tether.envs import suite

    assert list(registry._SOURCES) == ["tether.envs.suite"]
    assert registry.names() == suite.names()
