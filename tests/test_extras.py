"""The optional extras: each feature that needs one, without it, is one line naming the extra to
install (in-process: a module set to None in sys.modules cannot be imported); the wheel carries
the continuous suite's assets; a clean install without extras trains, reads the no-MuJoCo
benchmark sets and gives each of those lines (slow: it installs from the package index)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

import tether
from tether.errors import ConfigError, TetherError
from tether.extras import EXTRAS, require

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "src" / "tether" / "envs" / "assets"


def missing(feature: str, extra: str) -> str:
    return f"{feature} needs the {extra} extra: pip install 'tether[{extra}]'"


def _hdf5(tmp: Path) -> Path:
    path = tmp / "d4rl.hdf5"
    path.write_bytes(b"\x89HDF\r\n\x1a\n not really")
    return path


def _sql(tmp: Path):
    from tether.data import import_sql

    return import_sql("SELECT 1", "postgresql://nobody@127.0.0.1:1/none", episode="e", step="s",
                      obs=["o"], action="a", reward="r")


def _minari_read(tmp: Path):
    from tether.data import read_minari

    return read_minari("tether/none-v0")


def _minari_write(tmp: Path):
    from tether.data import Dataset, Discrete, write_minari

    ds = Dataset.from_transitions([[0.0], [1.0]], [0, 1], [1.0, 0.0], [[1.0], [2.0]], [0, 1],
                                  [0, 0], Discrete(2))
    return write_minari(ds, tmp / "minari")


def _export_onnx(tmp: Path):
    from tether.export import export

    return export(tmp / "some-run", tmp / "policy.onnx", "onnx")


def _suite_mujoco(tmp: Path):
    return tether.load("hopper-random-v0")  # refused before a single step is simulated


def _evaluate_mujoco(tmp: Path):
    from tether.rollouts import make_vector_env

    return make_vector_env("HalfCheetah-v5", 1)


ONNX = "tether export --format onnx"
MINARI_READ = "reading Minari datasets (tether dataset import-minari)"
MINARI_WRITE = "writing Minari datasets (tether dataset export-minari)"

# (module made absent, what is tried, the line's feature, the extra it names)
CASES = [
    ("mujoco", _suite_mujoco, "the Hopper-v5 environment (MuJoCo)", "mujoco"),
    ("mujoco", _evaluate_mujoco, "the HalfCheetah-v5 environment (MuJoCo)", "mujoco"),
    ("psycopg", _sql, "reading from PostgreSQL (--db postgresql://...)", "sql"),
    ("minari", _minari_read, MINARI_READ, "minari"),
    ("minari", _minari_write, MINARI_WRITE, "minari"),
    ("h5py", _minari_read, MINARI_READ, "minari"),
    ("h5py", lambda tmp: tether.load(_hdf5(tmp)), "reading D4RL .hdf5 files", "d4rl"),
    ("onnx", _export_onnx, ONNX, "onnx"),
    ("onnxruntime", _export_onnx, ONNX, "onnx"),
]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TETHER_DATA_DIR", str(tmp_path / "cache"))


@pytest.mark.parametrize(("module", "attempt", "feature", "extra"), CASES,
                         ids=[f"{c[3]}-{c[0]}-{c[1].__name__.strip('_<>')}" for c in CASES])
def test_a_missing_extra_is_one_line_naming_it(tmp_path, monkeypatch, cache, module, attempt,
                                                feature, extra):
    monkeypatch.setitem(sys.modules, module, None)
    with pytest.raises(ConfigError) as err:
        attempt(tmp_path)
    assert str(err.value) == missing(feature, extra)


def test_the_cli_says_it_in_one_line_with_exit_code_2(tmp_path, monkeypatch, capsys):
    from tether.cli import main

    monkeypatch.setitem(sys.modules, "onnx", None)
    with pytest.raises(SystemExit) as code:
        main(["export", str(tmp_path / "run"), "--format", "onnx", "--out", str(tmp_path / "p.onnx")])
    assert code.value.code == 2
    assert capsys.readouterr().err == f"tether: error: {missing(ONNX, 'onnx')}\n"

    monkeypatch.setitem(sys.modules, "h5py", None)
    with pytest.raises(SystemExit) as code:
        main(["dataset", "info", str(_hdf5(tmp_path))])
    assert code.value.code == 2
    assert capsys.readouterr().err == f"tether: error: {missing('reading D4RL .hdf5 files', 'd4rl')}\n"


def test_an_extra_that_is_installed_but_broken_says_why(tmp_path, monkeypatch):
    # an extra whose own dependency is missing: "install it" alone would mislead
    fake = tmp_path / "onnx"
    fake.mkdir()
    (fake / "__init__.py").write_text("import tether_no_such_dependency\n")
    monkeypatch.delitem(sys.modules, "onnx", raising=False)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError) as err:
        require("onnx", extra="onnx", feature=ONNX)
    assert str(err.value) == (f"{ONNX} needs the onnx extra, and importing onnx failed (No module "
                              f"named 'tether_no_such_dependency'): pip install 'tether[onnx]'")
    assert isinstance(err.value, TetherError)


def test_a_non_mujoco_environment_needs_no_extra(monkeypatch):
    from tether.extras import require_env

    monkeypatch.setitem(sys.modules, "mujoco", None)
    for env_id in ("CartPole-v1", "Pendulum-v1", "NoSuchEnv-v0"):
        require_env(env_id)


def test_pyproject_declares_the_extras_tether_names():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    named = {extra for extra in extras if extra not in ("all", "dev")}
    assert named == set(EXTRAS)
    assert extras["all"] == [f"tether[{','.join(EXTRAS)}]"]
    assert "tether[all]" in extras["dev"]  # make test installs .[dev]: every extra is tested

    def names(reqs):
        return {r.split("[")[0].split("=")[0].split(";")[0].strip().lower() for r in reqs}

    core = names(project["dependencies"])
    for extra, modules in EXTRAS.items():
        assert not set(modules) & core, f"the core depends on what {extra} adds"
        for module in modules:  # an extra's import name is a requirement of it (psycopg[binary])
            assert module in names(extras[extra]), (extra, module)
    assert "gymnasium[classic-control]==1.4.0" in project["dependencies"]  # the lesson's CartPole


# ---------------------------------------------------------------------- the wheel


@pytest.fixture(scope="session")
def wheel(tmp_path_factory) -> Path:
    """The wheel of this checkout, built once from a copy of it (no build/ left in the tree)."""
    tmp = tmp_path_factory.mktemp("wheel")
    tree = tmp / "tree"
    tree.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, tree / name)
    shutil.copytree(ROOT / "src", tree / "src",
                    ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", str(tree), "--no-deps",
                           "--no-build-isolation", "-q", "-w", str(tmp / "dist")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (found,) = (tmp / "dist").glob("tether-*.whl")
    return found


def test_the_wheel_carries_the_assets_and_declares_the_extras(wheel):
    with zipfile.ZipFile(wheel) as z:
        files = set(z.namelist())
        (meta,) = [n for n in files if n.endswith(".dist-info/METADATA")]
        metadata = z.read(meta).decode()
    shipped = sorted(p.name for p in ASSETS.iterdir())
    assert shipped and all(f"tether/envs/assets/{n}" in files for n in shipped)
    assert {"tether/py.typed", "tether/_version.py", "tether/extras.py"} <= files
    assert not any(n.startswith(("tests/", "tools/")) for n in files)
    assert f"Version: {tether.__version__}" in metadata.splitlines()
    for extra in (*EXTRAS, "all", "dev"):
        assert f"Provides-Extra: {extra}" in metadata.splitlines()
    core = [line for line in metadata.splitlines()
            if line.startswith("Requires-Dist:") and "extra ==" not in line]
    assert not [line for line in core if any(m in line for ms in EXTRAS.values() for m in ms)]


# ---------------------------------------------------------------------- a clean install


@pytest.mark.slow
def test_a_clean_install_without_extras(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    bin_ = venv / "bin"
    proc = subprocess.run([bin_ / "python", "-m", "pip", "install", "-q", str(wheel)],
                          capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env |= {"TETHER_DATA_DIR": str(tmp_path / "cache"), "MINARI_DATASETS_PATH": str(tmp_path / "m")}

    def python(code: str) -> str:
        p = subprocess.run([bin_ / "python", "-c", code], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-3000:]
        return p.stdout

    def cli(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([bin_ / "tether", *args], cwd=tmp_path, env=env, capture_output=True,
                              text=True, timeout=600)

    every = sorted({m for modules in EXTRAS.values() for m in modules})
    found = json.loads(python(
        "import importlib.util, json, sys, tether\n"
        f"print(json.dumps([tether.__file__, [m for m in {every!r} "
        "if importlib.util.find_spec(m) is not None]]))"))
    assert found[0].startswith(str(venv)) and found[1] == []  # the wheel's tether, no extra

    # the no-MuJoCo continuous sets: generated (random), shipped (medium-replay), a shipped actor
    info = cli("dataset", "info", "pendulum-random-v0", "--json")
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["steps"] == 20_000
    convert = cli("dataset", "convert", "pendulum-medium-replay-v0", "small.parquet")
    assert convert.returncode == 0, convert.stderr
    steps = python("from tether.envs import suite\n"
                   "print(suite.generate('pendulum-expert-v0', steps=400).num_steps)")
    assert int(steps) >= 400

    for algo in ("bc", "iql"):
        run = cli("train", "--algo", algo, "--dataset", "small.parquet", "--steps", "20",
                  "--chunk-size", "10", "--out", f"run-{algo}")
        assert run.returncode == 0, run.stderr
        assert (tmp_path / f"run-{algo}" / "config.json").is_file()
    exported = cli("export", "run-iql", "--format", "numpy", "--out", "policy.npz")
    assert exported.returncode == 0, exported.stderr

    (tmp_path / "d4rl.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n not really")
    for args, feature, extra in [
        (("export", "run-iql", "--format", "onnx", "--out", "policy.onnx"), ONNX, "onnx"),
        (("dataset", "info", "d4rl.hdf5"), "reading D4RL .hdf5 files", "d4rl"),
        (("dataset", "import-minari", "tether/none-v0", "--out", "m.parquet"), MINARI_READ, "minari"),
        (("dataset", "export-minari", "small.parquet", "--out", "minari"), MINARI_WRITE, "minari"),
        (("dataset", "import-table", "--sql", "SELECT 1", "--db", "postgresql://nobody@127.0.0.1:1/x",
          "--episode", "e", "--step", "s", "--obs", "o", "--action", "a", "--reward", "r",
          "--out", "t.parquet"), "reading from PostgreSQL (--db postgresql://...)", "sql"),
        (("dataset", "info", "hopper-random-v0"), "the Hopper-v5 environment (MuJoCo)", "mujoco"),
    ]:
        failed = cli(*args)
        assert failed.returncode == 2, (args, failed.stderr)
        assert failed.stderr == f"tether: error: {missing(feature, extra)}\n", args
