"""The few paths that must hold in a real process: the installed `tether` script and
`python -m tether` start, print, and turn an error into one line and exit code 2 with nothing
written (everything else about the command is tested in-process, tests/test_cli.py)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from tether.envs.collect import rollouts

SCRIPT = Path(sys.executable).with_name("tether")


def run(*args, cwd):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, cwd=cwd, timeout=300,
                          env={**os.environ, "TETHER_DATA_DIR": str(Path(cwd) / "cache")})


def test_python_m_tether_reads_a_file_and_prints_json(tmp_path):
    rollouts("CartPole-v1", episodes=3, seed=0).save(tmp_path / "cartpole.parquet")
    proc = run(sys.executable, "-m", "tether", "dataset", "info", "cartpole.parquet", "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["episodes"] == 3


def test_the_installed_script_fails_in_one_line_and_writes_nothing(tmp_path):
    tether = str(SCRIPT) if SCRIPT.exists() else shutil.which("tether")
    proc = run(tether, "train", "--algo", "iql", "--dataset", "missing.parquet", "--steps", "10",
               "--out", "runs/x", cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tether: error: ") and "missing.parquet" in lines[0]
    assert "Traceback" not in proc.stderr and not (tmp_path / "runs").exists()


def test_the_command_keeps_its_compiled_programs_for_the_next_one(tmp_path):
    """tether.xla.use_compilation_cache: the command turns JAX's persistent cache on (through
    JAX's environment variables, before JAX is imported) in $TETHER_XLA_CACHE; a second
    identical command compiles nothing new there; TETHER_XLA_CACHE=off leaves it off."""
    rollouts("CartPole-v1", episodes=3, seed=0).save(tmp_path / "cartpole.parquet")
    # every program cached (no compile-time threshold), so that "nothing new" cannot depend on timing
    env = {**{k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"},
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}

    def train(out, cache):
        return subprocess.run([sys.executable, "-m", "tether", "train", "--algo", "bc", "--dataset",
                               "cartpole.parquet", "--steps", "20", "--chunk-size", "10", "--set", "hidden=8",
                               "--no-diagnostics", "--out", out], capture_output=True, text=True, cwd=tmp_path,
                              timeout=300, env={**env, "TETHER_XLA_CACHE": cache})

    assert train("runs/a", str(tmp_path / "xla")).returncode == 0
    first = sorted(p.name for p in (tmp_path / "xla").iterdir())
    assert first  # the programs of a training run
    assert train("runs/b", str(tmp_path / "xla")).returncode == 0
    assert sorted(p.name for p in (tmp_path / "xla").iterdir()) == first  # loaded, none compiled anew
    # "off": the command's call leaves JAX's cache unset (a fresh interpreter, JAX not yet imported;
    # a training run to show it would compile everything again for nothing)
    off = subprocess.run([sys.executable, "-c", "import os, sys; from tether.xla import use_compilation_cache as use; "
                          "print(use(), os.environ.get('JAX_COMPILATION_CACHE_DIR'), 'jax' in sys.modules)"],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300, env={**env, "TETHER_XLA_CACHE": "off"})
    assert off.returncode == 0 and off.stdout.split() == ["None", "None", "False"], off.stderr
