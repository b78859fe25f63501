"""Run folders under faults: one writer at a time (a second is refused with the holder's PID, and
the lock dies with its process), damaged checkpoints skipped for the newest one that reads, what
resume says, and the temporary files killed writes leave behind."""

import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from helpers import assert_one_line_error, run_cli
from tether.atomic import atomic_write, remove_stale_temporaries
from tether.data import Dataset, Discrete
from tether.engine import Run, RunFolder, train
from tether.errors import ConfigError
from tether.report.runs import evaluate_missing, read_run_folder

SMALL = {"hidden": (8,)}
KW = dict(seeds=1, chunk_size=10, batch_size=8, checkpoint_every=10, progress=False)
# holds a run folder's lock the way training does, from a line on stdin until it is killed
HOLDER = ("import sys\nfrom tether.engine import RunFolder\nsys.stdin.readline()\n"
          "with RunFolder(sys.argv[1]).lock():\n    print('locked', flush=True)\n    sys.stdin.read()\n")


@pytest.fixture(scope="module")
def data() -> Dataset:
    """CartPole's shapes (4 observations, 2 actions), so `tether evaluate` can roll it out."""
    rng = np.random.default_rng(0)
    n = 200
    obs = rng.normal(size=(n, 4)).astype(np.float32)
    term = np.zeros(n, bool)
    term[19::20] = True
    return Dataset.from_transitions(obs, rng.integers(0, 2, n), rng.normal(size=n), np.roll(obs, -1, 0),
                                    term, np.zeros(n, bool), Discrete(2),
                                    metadata={"env_id": "CartPole-v1"}, origin="synthetic")


@pytest.fixture(scope="module")
def data_file(data, tmp_path_factory):
    return data.save(tmp_path_factory.mktemp("data") / "d.npz")


def same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a.state), jax.tree.leaves(b.state),
                                                     strict=True))


def contents(folder) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != ".lock"}


def train_cli(data_file, out, steps, *more):
    return run_cli("train", "--algo", "dqn", "--dataset", data_file, "--steps", steps, "--out", out,
                   "--chunk-size", 10, "--batch-size", 8, "--checkpoint-every", 10, "--set", "hidden=8", *more)


def test_a_second_writer_is_refused_with_the_holders_pid(data, data_file, tmp_path):
    run = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, run], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)  # importing while the first run trains
    try:
        assert train_cli(data_file, run, 20).returncode == 0
        before = contents(run)
        holder.stdin.write("go\n")
        holder.stdin.flush()
        assert holder.stdout.readline() == "locked\n"
        assert (run / ".lock").read_text() == f"{holder.pid}\n"
        assert RunFolder(run).writer() == holder.pid
        refused = train_cli(data_file, run, 40, "--resume")
        assert_one_line_error(refused, f"{run} is being written by another process (PID {holder.pid})")
        with pytest.raises(ConfigError, match=f"PID {holder.pid}"):
            train(data, "dqn", SMALL, steps=40, out=run, resume=True, **KW)
        with pytest.raises(ConfigError, match=f"PID {holder.pid}"):  # anything that writes there
            RunFolder(run).write_evaluation(b"{}")
        assert contents(run) == before  # nothing of the first writer's folder was touched
        found = read_run_folder(run)
        assert evaluate_missing([found], episodes=1) == [
            f"not evaluated {found.label}: process {holder.pid} is training it now"]
    finally:
        holder.send_signal(signal.SIGKILL)  # the OS releases the lock of a killed holder
        holder.wait()
    assert RunFolder(run).writer() is None
    resumed = train_cli(data_file, run, 40, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert f"tether: resuming {run} at step 20 of 40" in resumed.stderr
    steps = [m["step"] for m in Run.load(run).metrics]
    assert steps == [10, 20, 30, 40]


def test_resume_skips_a_damaged_latest_checkpoint(data, tmp_path):
    full = train(data, "dqn", SMALL, steps=40, out=tmp_path / "full", **KW)
    cut = tmp_path / "cut"
    train(data, "dqn", SMALL, steps=30, out=cut, **KW)
    latest = cut / "checkpoints" / "step_0000000030.msgpack"
    latest.write_bytes(latest.read_bytes()[:100])  # truncated, as a full disk or a bad copy leaves it
    (cut / "checkpoints" / ".step_0000000030.msgpack.tmp-999999999").write_bytes(b"half")  # a killed write's
    messages = []
    resumed = _stderr_of(lambda: train(data, "dqn", SMALL, steps=40, out=cut, resume=True, **KW), messages)
    assert messages[0].startswith(f"tether: warning: {latest} is damaged or belongs to another run (")
    assert messages[0].endswith(f"; using {cut / 'checkpoints' / 'step_0000000020.msgpack'} (step 20) instead")
    assert messages[1:] == [f"tether: resuming {cut} at step 20 of 40"]
    assert same(full, resumed)  # as if the damaged step had never been written
    assert [m["step"] for m in resumed.metrics] == [10, 20, 30, 40]
    assert sorted(p.name for p in (cut / "checkpoints").iterdir()) == ["step_0000000030.msgpack",
                                                                      "step_0000000040.msgpack"]


def test_loading_and_evaluating_skip_a_damaged_latest_checkpoint(data, tmp_path):
    run = tmp_path / "run"
    train(data, "dqn", SMALL, steps=30, out=run, **KW)
    (run / "params.msgpack").unlink()  # a run killed after its last checkpoint
    latest = run / "checkpoints" / "step_0000000030.msgpack"
    latest.write_bytes(latest.read_bytes()[:-50])
    messages = []
    loaded = _stderr_of(lambda: Run.load(run), messages)
    assert loaded.step == 20
    assert len(messages) == 1 and f"warning: {latest} is damaged" in messages[0]
    assert "(step 20) instead" in messages[0]
    ev = run_cli("evaluate", run, "--env", "CartPole-v1", "--episodes", 1)
    assert ev.returncode == 0, ev.stderr
    assert f"warning: {latest} is damaged" in ev.stderr and (run / "evaluation.json").is_file()
    (run / "checkpoints" / "step_0000000020.msgpack").write_bytes(b"")
    with pytest.raises(ConfigError, match=f"{latest} is damaged"):  # none reads: the newest's error
        Run.load(run)


def test_resume_says_when_there_is_nothing_to_resume(data, tmp_path):
    messages = []
    run = _stderr_of(lambda: train(data, "dqn", SMALL, steps=10, out=tmp_path / "new", resume=True, **KW),
                     messages)
    assert messages == [f"tether: nothing to resume in {tmp_path / 'new'} (no such folder), starting fresh"]
    assert run.step == 10
    for ckpt in (tmp_path / "new" / "checkpoints").iterdir():  # killed before its first checkpoint
        ckpt.unlink()
    messages.clear()
    _stderr_of(lambda: train(data, "dqn", SMALL, steps=10, out=tmp_path / "new", resume=True, **KW), messages)
    assert messages == [f"tether: nothing to resume in {tmp_path / 'new'} (no checkpoint yet), starting fresh"]


def test_stale_temporaries_go_and_live_ones_stay(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", ""])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        time.sleep(0.05)
        files = {
            "dead": tmp_path / f".out.json.tmp-{dead.pid}",
            "live": tmp_path / f".out.json.tmp-{live.pid}",
            "reused": tmp_path / f".out.json.tmp-{os.getppid()}",  # written before its PID's process began
            "folder": tmp_path / f".out.json.tmp-{dead.pid + 1_000_000}",  # a folder being built
            "other": tmp_path / f".other.json.tmp-{dead.pid}",  # another destination's
            "mine": tmp_path / f".out.json.tmp-{os.getpid()}x",  # not a temporary's name
        }
        for name, path in files.items():
            path.mkdir() if name == "folder" else path.write_bytes(b"half")
        (files["folder"] / "part").write_bytes(b"half")
        old = time.time() - 10 * 365 * 86400
        os.utime(files["reused"], (old, old))
        atomic_write(tmp_path / "out.json", b"{}")
        left = sorted(p.name for p in tmp_path.iterdir())
        assert left == sorted([files["live"].name, files["other"].name, files["mine"].name, "out.json"])
        assert remove_stale_temporaries(tmp_path) == [files["other"]]  # every destination's
        assert files["live"].exists()
    finally:
        live.kill()
        live.wait()


def _stderr_of(fn, messages: list):
    """fn(), with what it printed on stderr appended to `messages` line by line."""
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        out = fn()
    messages.extend(err.getvalue().splitlines())
    return out
