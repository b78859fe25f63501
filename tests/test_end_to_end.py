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
