"""Trials: engine runs named by what they train (data, algorithm, options, settings, run folder),
run one after another in this process, or as Ray Tune trials on a Ray cluster (the ray extra).
Both paths call the same `run_trial`, so a trial's parameters are the same wherever it ran.

On Ray, each trial is a function trainable: it reports every chunk's metrics (the mean over its
seeds) and, whenever the engine writes a checkpoint, the run folder's files as the trial's
checkpoint. A trial whose worker dies is retried (FailureConfig.max_failures) and resumes from
its run folder, or from the checkpoint Ray kept where the folder is not there (a node without
the shared storage); the engine's resume is bit-identical, so the retried trial ends with the
parameters an uninterrupted one has. A driver that dies is resumed with `resume=True`
(Tuner.restore with resume_errored): finished trials are not trained again.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import sys
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tether.errors import ConfigError

RAY_FOLDER = "ray"  # under the output folder: Ray Tune's experiment state and trial checkpoints
EXPERIMENT = "trials"
MAX_FAILURES = 3  # retries of a trial whose worker died, each from its last checkpoint
RECORD_FILES = ("config.json", "metrics.jsonl", "diagnostics.json")  # a checkpoint's files besides the state


@dataclass(frozen=True)
class Trial:
    """One engine run: `data` is what tether.load reads (a file on storage every worker sees, or a
    benchmark name; in this process also a Dataset), `folder` its run folder (an absolute path on
    that storage)."""

    name: str
    data: object  # str, or a tether Dataset (local runs only)
    algo: str
    options: dict = field(default_factory=dict)
    folder: str = ""
    steps: int = 10_000
    seeds: int = 1
    seed: int = 0
    batch_size: int = 256
    chunk_size: int = 1000
    checkpoint_every: int = 10_000
    diagnostics: bool = True

    def to_config(self) -> dict:
        if not isinstance(self.data, str):
            raise ConfigError(f"trial {self.name}: a trial on Ray reads its data from a file or a name, "
                              "not a Dataset in this process")
        return asdict(self)

    @classmethod
    def from_config(cls, config: dict) -> Trial:
        return cls(**config)


def finished(trial: Trial):
    """The trial's Run when its folder holds it trained to its steps (same algorithm and seeds),
    else None."""
    from tether.engine import Run
    from tether.engine.folder import RunFolder

    folder = RunFolder(trial.folder)
    if not (folder.exists() and folder.has_params()):
        return None
    run = Run.load(trial.folder)
    seeds = list(range(trial.seed, trial.seed + trial.seeds))
    return run if run.step >= trial.steps and run.algo.name == trial.algo and run.seeds == seeds else None


def run_trial(trial: Trial, *, resume: bool = True, on_chunk=None, progress: bool = False):
    """Train `trial` into its folder (continuing what the folder holds when `resume`: a run that
    finished is loaded, its folder left untouched); the Run."""
    from tether.data.dataset import Dataset
    from tether.data.registry import load_any
    from tether.engine import train

    done = finished(trial) if resume else None
    if done is not None:
        return done
    in_memory = isinstance(trial.data, Dataset)
    ds = trial.data if in_memory else load_any(trial.data)
    return train(ds, trial.algo, dict(trial.options), steps=trial.steps, seeds=trial.seeds, seed=trial.seed,
                 batch_size=trial.batch_size, chunk_size=trial.chunk_size,
                 checkpoint_every=trial.checkpoint_every, out=trial.folder,
                 resume=resume and Path(trial.folder).exists(), progress=progress,
                 dataset_path=None if in_memory else trial.data, diagnostics=trial.diagnostics,
                 on_chunk=on_chunk)


def run_local(trials: list[Trial], *, resume: bool = False, progress: bool = True, say=None) -> list:
    """Every trial in this process, in order; their Runs."""
    out = []
    for i, trial in enumerate(trials, 1):
        if say is not None:
            say(f"trial {i}/{len(trials)} {trial.name}: {trial.steps:,} updates × {trial.seeds} seeds")
        out.append(run_trial(trial, resume=resume, progress=progress))
    return out


# ---------------------------------------------------------------------- Ray Tune


def chunk_report(step: int, lines: list[dict]) -> dict:
    """A chunk's metrics as a trial reports them: the step and each metric's mean over the seeds."""
    keys = [k for k in lines[0] if k not in ("step", "seed")]
    out = {"step": step}
    for k in keys:
        values = [line[k] for line in lines if isinstance(line.get(k), (int, float))]
        if values:
            out[k] = float(sum(values) / len(values)) if all(math.isfinite(v) for v in values) else math.nan
    return out


def restore_folder(checkpoint: Path, folder: Path) -> None:
    """Where the run folder lacks the state a trial's checkpoint holds (a node without the shared
    storage, or a folder lost), put the checkpoint's files there; otherwise leave it alone (it is
    at least as new: the engine resumes from its newest checkpoint)."""
    from tether.engine.folder import RunFolder

    held = RunFolder(folder).latest_checkpoint_step() if folder.is_dir() else None
    theirs = RunFolder(checkpoint).latest_checkpoint_step()
    if theirs is None or held is not None and held >= theirs:
        return
    copy_state(checkpoint, folder, RunFolder(checkpoint).checkpoints())


def copy_state(source: Path, target: Path, checkpoints: list[Path]) -> None:
    """A run folder's record (RECORD_FILES) and the given checkpoint files, from `source` into
    `target`: what a trial's checkpoint holds, either way."""
    from tether.engine.folder import CHECKPOINT_DIR

    (target / CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)
    for name in RECORD_FILES:
        if (source / name).is_file():
            shutil.copy2(source / name, target / name)
    for ckpt in checkpoints:
        shutil.copy2(ckpt, target / CHECKPOINT_DIR / ckpt.name)


def trainable(config: dict) -> None:
    """The Ray Tune function trainable of one trial (config["trial"]: Trial.to_config())."""
    import tempfile

    from tether.xla import use_compilation_cache

    use_compilation_cache()  # a worker loads what another compiled for the same algorithm and shapes
    tune = _tune()
    trial = Trial.from_config(config["trial"])
    checkpoint = tune.get_checkpoint()
    if checkpoint is not None:
        with checkpoint.as_directory() as d:
            restore_folder(Path(d), Path(trial.folder))

    def report(step: int, lines: list[dict], written: Path | None) -> None:
        metrics = chunk_report(step, lines)
        if written is None:
            tune.report(metrics)
            return
        with tempfile.TemporaryDirectory() as d:  # the record and the newest state, not the whole folder
            copy_state(Path(trial.folder), Path(d), [written])
            tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(d))

    done = finished(trial)
    if done is not None:  # finished before this start (a restored experiment): its last chunk, once
        last = [m for m in done.metrics if m["step"] == done.step]
        tune.report(chunk_report(done.step, last) if last else {"step": done.step})
        return
    run_trial(trial, resume=True, on_chunk=report)


def _tune():
    from tether.extras import require

    return require("ray.tune", extra="ray", feature="running trials on Ray (--ray)")


@contextlib.contextmanager
def connected(address: str, runtime_env: dict | None = None):
    """ray.init for the block: "auto" a cluster running on this machine (`ray start --head`), else
    a new local one for this command; "local" always a new local one; else the cluster at ADDRESS
    (host:port or ray://host:port). A cluster that cannot be reached is one line."""
    from tether.extras import require

    ray = require("ray", extra="ray", feature="running trials on Ray (--ray)")
    started = False
    if not ray.is_initialized():
        if address not in ("auto", "local"):
            reachable(address)
        kwargs = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if runtime_env:
            kwargs["runtime_env"] = runtime_env
        try:
            with warnings.catch_warnings():
                # ray.init starts its processes with fork + exec; JAX warns of any fork
                warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
                _init(ray, address, kwargs)
        except (ConnectionError, ValueError, RuntimeError) as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ConfigError(f"--ray {address}: cannot connect to a Ray cluster ({first})") from None
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _init(ray, address: str, kwargs: dict) -> None:
    if address == "auto":
        try:
            ray.init(address="auto", **kwargs)
        except ConnectionError:
            ray.init(**kwargs)
    else:  # "local": no address, a new cluster
        ray.init(address=None if address == "local" else address, **kwargs)


def reachable(address: str, timeout: float = 5.0) -> None:
    """Refuse an address where nothing listens, at once: ray.init retries a dead address for a
    minute or more before it gives up."""
    import socket

    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            return
    except (OSError, ValueError) as e:
        why = getattr(e, "strerror", None) or str(e) or type(e).__name__
        raise ConfigError(f"--ray {address}: cannot connect to a Ray cluster there ({why})") from None


def run_on_ray(trials: list[Trial], storage: Path, *, resume: bool = False, cpus_per_trial: float = 1.0,
               max_failures: int = MAX_FAILURES, say=None) -> dict[str, str]:
    """Every trial as a Ray Tune trial on the connected cluster (see `connected`), Ray's state in
    storage/ray; {trial name: its status}. With `resume`, an experiment there that stopped
    (its driver killed) is restored: finished trials are kept, the others resume from their
    checkpoints. A trial that fails after its retries is a ConfigError naming it and its error."""
    tune = _tune()

    path = (Path(storage) / RAY_FOLDER).resolve()
    run = tune.with_resources(trainable, {"cpu": cpus_per_trial})
    experiment = path / EXPERIMENT
    if resume and tune.Tuner.can_restore(str(experiment)):
        if say is not None:
            say(f"resuming the Ray Tune experiment in {experiment}")
        tuner = tune.Tuner.restore(str(experiment), trainable=run, resume_errored=True)
    else:
        if experiment.exists():
            shutil.rmtree(experiment)  # the run folders are the record; Ray's state of a finished run is not needed
        tuner = tune.Tuner(
            run,
            param_space={"trial": tune.grid_search([t.to_config() for t in trials])},
            tune_config=tune.TuneConfig(num_samples=1, trial_dirname_creator=_dirname),
            run_config=tune.RunConfig(name=EXPERIMENT, storage_path=str(path), verbose=0,
                                      failure_config=tune.FailureConfig(max_failures=max_failures),
                                      checkpoint_config=tune.CheckpointConfig(num_to_keep=1)),
        )
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    with contextlib.redirect_stdout(sys.stderr):  # Tune's own lines are progress, not a command's output
        results = tuner.fit()
    status, failed = {}, []
    for result in results:
        name = result.config["trial"]["name"]
        status[name] = "error" if result.error else "done"
        if result.error:
            failed.append(f"{name} ({' '.join(str(result.error).split())[:300]})")
    if failed:
        raise ConfigError(f"{len(failed)} of {len(status)} trials failed on Ray after {max_failures} "
                          f"retries: {'; '.join(failed)}")
    return status


def _dirname(trial) -> str:
    return f"{trial.config['trial']['name'].replace('/', '--')}-{trial.trial_id}"


def repeated(trials: list[Trial]) -> list[str]:
    """The names more than one of `trials` has (each names its run folder), sorted."""
    names = [t.name for t in trials]
    return sorted({n for n in names if names.count(n) > 1})


def run(trials: list[Trial], *, ray: str | None = None, storage: Path | None = None, resume: bool = False,
        progress: bool = True, say=None) -> None:
    """Every trial: in this process (`ray` None), or as Ray Tune trials on the cluster `ray`
    names ("auto", "local" or an address), Ray's state under `storage`."""
    from tether.domains import argument

    ray = argument("ray", ray)
    if dup := repeated(trials):
        raise ConfigError(f"trial names must be unique; repeated: {', '.join(dup)}")
    if ray is None:
        run_local(trials, resume=resume, progress=progress, say=say)
        return
    if storage is None:
        raise ConfigError("running trials on Ray needs a storage folder for its state")
    with connected(ray, _worker_env()):
        run_on_ray(trials, storage, resume=resume, say=say)


def _worker_env() -> dict:
    """What the workers need of this process's environment: JAX's flags (a test turns XLA's
    optimisations off, and a trial's results must be those this process would compute) and the
    dataset cache (benchmark names resolve to the same files)."""
    keep = {k: v for k, v in os.environ.items() if k.startswith(("JAX_", "XLA_", "TETHER_"))}
    import jax

    if jax.config.read("jax_disable_most_optimizations"):
        keep["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "true"
    return {"env_vars": keep} if keep else {}

