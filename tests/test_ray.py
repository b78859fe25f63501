"""Trials on a real local Ray cluster (ray.init on this machine, two CPUs): a trial whose worker
is killed with SIGKILL is retried from its checkpoint and ends bit-identical (parameters and
metrics) to the same run trained uninterrupted in this process; a driver killed midway is resumed
without training its finished trials again; tether fit --ray decides as tether fit does."""

import os
import signal
import subprocess
import sys
import threading
import time

import jax
import numpy as np
import pytest
import ray  # noqa: E402  (the ray extra: make test installs it)

from tether import trials
from tether.engine import Run, train
from tether.engine.folder import RunFolder

# ray.init starts its processes with fork + exec from this multithreaded process; JAX warns of any fork
pytestmark = pytest.mark.filterwarnings(r"ignore:os\.fork\(\) was called:RuntimeWarning")


def leaves(run) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(run.state)]


def same_parameters(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(leaves(a), leaves(b), strict=True))


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A local Ray cluster for the module; the workers get this process's JAX flags (XLA's
    optimisations off, as conftest sets them) through trials' runtime environment, and the test
    tier's compilation cache."""
    env = trials._worker_env()
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        env.setdefault("env_vars", {}).update(JAX_COMPILATION_CACHE_DIR=cache,
                                              JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.05")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False,
             runtime_env=env)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    from tether.envs import two_state as ts

    path = tmp_path_factory.mktemp("ray-data") / "two.parquet"
    ts.dataset(60, 0).save(path)
    return path


def trial(data_file, folder, name="cql", steps=400, **kw):
    return trials.Trial(name, str(data_file), "cql", {"hidden": [16, 16], "alpha": 1.0}, str(folder),
                        steps=steps, seeds=2, seed=3, batch_size=32, chunk_size=kw.pop("chunk_size", 100),
                        checkpoint_every=kw.pop("checkpoint_every", 200), diagnostics=False, **kw)


def test_a_killed_worker_is_retried_from_its_checkpoint(cluster, data_file, tmp_path):
    steps = 1200  # about 4 s of updates after the first checkpoint: the window to kill in
    t = trial(data_file, tmp_path / "runs" / "cql", steps=steps, chunk_size=100, checkpoint_every=300)
    killed = {}

    def kill_after_the_first_checkpoint():
        folder = RunFolder(t.folder)
        deadline = time.time() + 120
        while time.time() < deadline:
            pid = folder.writer() if folder.path.is_dir() else None
            step = folder.latest_checkpoint_step() if folder.path.is_dir() else None
            if pid and pid > 0 and step is not None and step < steps:
                os.kill(pid, signal.SIGKILL)  # the trial's worker process, as the OOM killer would
                killed.update(pid=pid, step=step)
                return
            time.sleep(0.01)

    killer = threading.Thread(target=kill_after_the_first_checkpoint)
    killer.start()
    trials.run([t], ray="auto", storage=tmp_path / "runs")
    killer.join()
    assert killed, "the worker finished before it could be killed"
    run = Run.load(t.folder)
    assert run.step == steps
    whole = train(_load(data_file), "cql", {"hidden": (16, 16), "alpha": 1.0}, steps=steps, seeds=2, seed=3,
                  batch_size=32, chunk_size=100, diagnostics=False, progress=False)
    assert same_parameters(run, whole)
    steps_logged = [m["step"] for m in run.metrics if m["seed"] == 3]
    assert steps_logged == list(range(100, steps + 1, 100))  # no chunk lost or repeated
    assert run.metrics == whole.metrics  # chunk by chunk, seed by seed, as the same run here


def _load(path):
    from tether.data.registry import load_any

    return load_any(str(path))


SPEC = """
datasets = ["{data}"]
steps = {steps}
seeds = 1
chunk_size = 200
checkpoint_every = 1000
diagnostics = false

[algos.bc]
hidden = [16, 16]

[algos.cql]
hidden = [16, 16]
alpha = 1.0
"""


@pytest.mark.slow  # 30 s: a second driver process and 30 000-update runs, for the window to kill in
def test_a_killed_driver_resumes_without_retraining_finished_trials(cluster, data_file, tmp_path):
    """A sweep's driver, its own process on the module's cluster, killed once the bc run has
    finished and the cql run is under way; --resume restores the Tune experiment."""
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.format(data=data_file, steps=30_000))
    out = tmp_path / "out"
    env = {**os.environ, **trials._worker_env()["env_vars"]}
    driver = subprocess.Popen([sys.executable, "-m", "tether", "sweep", str(spec), "--out", str(out),
                               "--ray", cluster], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    bc, cql = RunFolder(out / "two" / "bc"), RunFolder(out / "two" / "cql")
    try:
        deadline = time.time() + 240
        while time.time() < deadline and driver.poll() is None:
            # wait for one finished and one under way
            if bc.has_params() and (cql.latest_checkpoint_step() or 0) >= 1000 and not cql.has_params():
                break
            time.sleep(0.05)
        assert driver.poll() is None, driver.stderr.read().decode()[-2000:]
        assert bc.has_params() and not cql.has_params(), "the timing of the kill missed its window"
        driver.send_signal(signal.SIGKILL)
        driver.wait()
    finally:
        if driver.poll() is None:
            driver.kill()
    finished = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in (bc.path / "params.msgpack",
                                                                     bc.path / "metrics.jsonl")}
    from tether.sweep import sweep

    rows = sweep(spec, out=out, ray=cluster, resume=True, progress=False)
    assert {r["name"]: r["step"] for r in rows} == {"two/bc": 30_000, "two/cql": 30_000}
    for path, (mtime, content) in finished.items():  # the finished run was not trained again
        assert path.stat().st_mtime_ns == mtime and path.read_bytes() == content, path
    whole = train(_load(data_file), "cql", {"hidden": (16, 16), "alpha": 1.0}, steps=30_000, seeds=1,
                  chunk_size=200, diagnostics=False, progress=False)
    assert same_parameters(Run.load(cql.path), whole)


def test_fit_on_ray_trains_the_candidates_it_trains_here(cluster, tmp_path):
    from test_fit import TINY, bandit, known_coverage  # noqa: F401  (the fit tests' tiny setting)
    from tether import pipeline

    here = pipeline.fit(bandit(), budget=TINY, out=tmp_path / "here", progress=False, quiet=True)
    there = pipeline.fit(bandit(), budget=TINY, out=tmp_path / "there", progress=False, quiet=True,
                         ray=cluster)
    assert (tmp_path / "there" / pipeline.TRAIN_FILE).is_file()
    for name in ("bc", "cql-alpha0.1"):
        assert same_parameters(Run.load(tmp_path / "here" / "candidates" / name),
                               Run.load(tmp_path / "there" / "candidates" / name)), name
    assert there.decision == here.decision and there.reason == here.reason
    assert there.candidates == here.candidates
