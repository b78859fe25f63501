"""Running the `tether` command in-process, as a person would from a shell: the same entry point
(`tether.cli.main`), its stdout, its stderr and its exit code, without starting an interpreter."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import sys
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Result:
    """What a shell sees of one command: the fields of subprocess.CompletedProcess it uses."""

    args: list[str]
    returncode: int
    stdout: str
    stderr: str


@contextlib.contextmanager
def _environment(cwd, env):
    old_cwd, old_env = os.getcwd(), dict(os.environ)
    try:
        if cwd is not None:
            os.chdir(cwd)
        if env is not None:
            os.environ.update({k: str(v) for k, v in env.items()})
        yield
    finally:
        os.chdir(old_cwd)
        os.environ.clear()
        os.environ.update(old_env)


def run_cli(*args, cwd: str | Path | None = None, env: dict | None = None) -> Result:
    """`tether ARGS...` through tether.cli.main; `env` adds variables for this call only."""
    from tether.cli import main

    argv = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with _environment(cwd, env), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main(argv)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    return Result(["tether", *argv], code, out.getvalue(), err.getvalue())


def assert_one_line_error(proc, *fragments) -> None:
    """Exit code 2, one line on stderr that starts `tether: error: ` and names each fragment."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("tether: error: "), lines[0]
    assert "Traceback" not in proc.stderr
    for f in fragments:
        assert f in lines[0], lines[0]


def one_state(actions, rewards, origin: str):
    """One-step episodes from one state, the behaviour's probabilities (0.5 each) logged."""
    import numpy as np

    from tether.data import Dataset, Discrete

    n = len(actions)
    obs = np.tile(np.asarray([[1.0, 0.0]], np.float32), (n, 1))
    return Dataset.from_transitions(obs, np.asarray(actions, np.int64), np.asarray(rewards, np.float32),
                                    np.zeros_like(obs), np.ones(n, bool), np.zeros(n, bool), Discrete(2),
                                    behavior_probs=np.full(n, 0.5, np.float32), metadata={"gamma": 0.9},
                                    origin=origin)


def every_algorithm() -> list:
    """Every Algorithm whose config goes through make_config: the registry's, both action kinds,
    and the models off-policy evaluation trains on the engine."""
    from tether import algos
    from tether.ope import continuous, fqe, fqe_continuous, shift

    found = [algos.get(n, k) for k in algos.KINDS for n in algos.names(k)]
    return found + [fqe.ALGORITHM, fqe_continuous.ALGORITHM, shift.DYNAMICS, continuous.GAUSSIAN_BC]


def load_script(path: str | Path):
    """A script of tools/ or benchmarks/ (folders that are not packages) as a module, loaded once."""
    path = Path(path)
    name = f"{path.parent.name}_{path.stem}"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]
