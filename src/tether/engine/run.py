"""A run: train an algorithm on a dataset for every seed at once, and the trained result — its
stacked per-seed state, its metrics, its folder — with the policies it acts by."""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tether import algos
from tether import diagnostics as diag
from tether.algos.core import Algorithm, Spec, normalizer, observation_stats, reward_scale
from tether.data.audit import release_search
from tether.data.dataset import Dataset, metadata_gamma
from tether.engine.device import (
    DeviceData,
    chunk_runner,
    init_keys,
    init_states,
    per_seed,
    release_freed_heap,
)
from tether.engine.folder import RunFolder
from tether.engine.record import DatasetRef, RunConfig, Settings
from tether.engine.window import Feed
from tether.errors import ConfigError
from tether.progress import Progress


@dataclass
class Run:
    """A trained (or partly trained) run: per-seed parameters stacked on a leading axis."""

    algo: Algorithm
    config: Any
    spec: Spec
    settings: Settings
    state: Any
    step: int
    metrics: list[dict] = field(default_factory=list)
    path: Path | None = None
    record: RunConfig | None = None  # as config.json holds it; None for a run built in memory
    diagnostics: dict | None = None  # what diagnostics.json holds: the bound, the probe, the alarm

    @property
    def seeds(self) -> list[int]:
        return self.settings.seed_values

    @property
    def folder(self) -> RunFolder | None:
        return None if self.path is None else RunFolder(self.path)

    def seed_state(self, i: int) -> Any:
        return jax.tree.map(lambda x: x[i], self.state)

    def seed_index(self, seed: int) -> int:
        """The position of `seed` on the state's leading axis; a seed the run lacks is refused."""
        if seed not in self.seeds:
            where = self.path or f"the {self.algo.name} run"
            raise ConfigError(f"{where} has no seed {seed}; its seeds are {', '.join(map(str, self.seeds))}")
        return self.seeds.index(seed)

    def policy(self, seed: int | None = None) -> Policy:
        """One seed's greedy policy (the run's first seed by default), to act with or export."""
        return Policy(self, self.seeds[0] if seed is None else int(seed))

    def _all_seeds(self, fn, obs) -> np.ndarray:
        return np.asarray(per_seed(fn, self.config, self.spec)(self.state, jnp.asarray(obs)))

    def _lacks(self, output: str) -> ConfigError:
        return ConfigError(f"{self.algo.name} ({self.algo.action_kind}) has no {output}")

    def act(self, obs) -> np.ndarray:
        """Actions of every seed's policy: obs [B, d] -> [S, B], or obs [S, B, d] -> [S, B]."""
        return self._all_seeds(self.algo.greedy, obs)

    def action_probs(self, obs) -> np.ndarray:
        if self.algo.action_probs is None:
            raise self._lacks("action probabilities")
        return self._all_seeds(self.algo.probabilities, obs)

    def q_values(self, obs) -> np.ndarray:
        if self.algo.q_values is None:
            raise self._lacks("table of Q values")
        return self._all_seeds(self.algo.q_table, obs)

    def action_dist(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """(loc, scale) [S, B, d] of every seed's stochastic actor in unit actions, before the
        algorithm's squash (Algorithm.action_dist)."""
        if self.algo.action_dist is None:
            raise self._lacks("action distribution")
        loc, scale = self._all_seeds(self.algo.distribution, obs)  # the pair, stacked: [2, S, B, d]
        return loc, scale

    @classmethod
    def load(cls, path: str | Path) -> Run:
        """Read a run folder; a run cut short loads from its latest checkpoint, and a damaged
        params.msgpack or checkpoint from the newest one that reads (saying so on stderr)."""
        folder = RunFolder(path)
        if not folder.exists():
            raise ConfigError(f"{folder.path} is not a run folder (no {folder.config_path.name})")
        record = folder.record()
        template = (init_states(record.algorithm, record.spec, record.config, record.settings),
                    init_keys(record.settings))
        found = folder.newest_state(template)  # a damaged file falls back to the one before
        if found is None:
            raise ConfigError(f"{folder.path} holds no parameters yet (no params.msgpack, no checkpoint)")
        step, (state, _), _ = found
        return cls(record.algorithm, record.config, record.spec, record.settings, state, step,
                   folder.metrics(), folder.path, record, folder.diagnostics())


def load_run(path: str | Path, seed: int | None = None) -> Run:
    """Read a run folder; with `seed`, a seed the run lacks is refused from its record alone,
    before any network is built."""
    if seed is not None:
        record = RunFolder(path).record()
        if seed not in record.seeds:
            raise ConfigError(f"{path} has no seed {seed}; its seeds are {', '.join(map(str, record.seeds))}")
    return Run.load(path)


@dataclass(frozen=True)
class Policy:
    """One seed of a run, as a policy: `act` (greedy actions), `probs` (discrete: the action
    distribution) and `export(path)` to a NumPy (.npz) or ONNX (.onnx) file."""

    run: Run
    seed: int

    def __post_init__(self):
        self.run.seed_index(self.seed)

    @property
    def name(self) -> str:
        where = self.run.path.name if self.run.path is not None else self.run.algo.name
        return f"{where}/seed{self.seed}"

    def _one(self, outputs, obs) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        single = obs.ndim == 1
        out = outputs(obs[None] if single else obs)[self.run.seed_index(self.seed)]
        return out[0] if single else out

    def act(self, obs) -> np.ndarray:
        """The greedy action for one observation [d], or actions for a batch [B, d]."""
        return self._one(self.run.act, obs)

    def probs(self, obs) -> np.ndarray:
        """Discrete runs: the policy's action probabilities, [n] or [B, n]."""
        return self._one(self.run.action_probs, obs)

    def export(self, path: str | Path, format: str | None = None):
        """Write this policy to `path`: format "numpy" (.npz, read by tether.export_loader with
        NumPy alone) or "onnx" (.onnx); by default from the file's extension."""
        from tether.export import export, format_of

        return export(self.run, path, format or format_of(path), seed=self.seed)


def train(
    dataset: Dataset,
    algo,
    config: dict | None = None,
    *,
    steps: int,
    seeds: int = 1,
    seed: int = 0,
    batch_size: int = 256,
    chunk_size: int = 1000,
    checkpoint_every: int = 10_000,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    dataset_path: str | None = None,
    diagnostics: bool = True,
    stop_on_divergence: bool = False,
    on_chunk=None,
    keep_programs: bool = True,
) -> Run:
    """Train `seeds` independent runs of `algo` on `dataset` for `steps` updates each.

    `algo` is a name ("iql", with options in `config`, a dict), an algorithm with its options
    (`tether.algos.IQL(expectile=0.8)`), or an algorithm's config (`IQLConfig(expectile=0.8)`).
    With `out`, the run folder gets config.json, metrics.jsonl, checkpoints/, diagnostics.json and
    params.msgpack, and this process holds the folder's lock until it returns (a second writer is
    refused with its PID); `resume=True` continues from the newest readable checkpoint there, with
    bit-identical results (a folder with none starts fresh; both are said on stderr). `diagnostics` measures every seed on a probe of dataset states after each chunk (see
    tether.diagnostics); `stop_on_divergence` stops at the first chunk where any seed's divergence
    alarm fires and keeps every seed's parameters from the end of the chunk before (the last
    healthy state), as params.msgpack and as the latest checkpoint. `on_chunk(step, lines,
    checkpoint)` is called after each chunk with its metric lines (one per seed) and the path of
    the checkpoint written for it (None when none was), once the folder holds them: the hook a
    scheduler (tether.trials on Ray Tune) reports progress and checkpoints through.
    `keep_programs` False drops the programs only a run's start uses (the initialiser, the
    monitor's neighbour search) from memory once they ran, instead of keeping them for a later
    run in the same process: the command line's `tether train`, one run per process, does so
    (about 25 MB less held while training IQL 256×256).
    """
    streamed = getattr(dataset, "streamed", False)  # tether.data.stream, read a block at a time
    if not isinstance(dataset, Dataset) and not streamed:
        raise ConfigError(f"train takes a tether Dataset (tether.load(PATH)) or a streamed one "
                          f"(tether.stream(PATH)), got {type(dataset).__name__}")
    algorithm, cfg, chosen = algos.configure(algo, config, dataset.action_space.kind, dataset.origin)
    if algorithm.mc_returns and streamed:
        raise ConfigError(f"{algorithm.name} reads each row's Monte-Carlo return, which needs whole episodes in "
                          f"memory; {dataset.origin} is streamed: train on tether.load(PATH) instead")
    settings = Settings(steps, seeds, seed, batch_size, chunk_size, checkpoint_every)  # each in its domain
    hint = metadata_gamma(dataset.metadata, dataset.origin)
    if "gamma" not in chosen and hint is not None and hasattr(cfg, "gamma"):
        cfg = dataclasses.replace(cfg, gamma=hint)  # the dataset's own discount
    spec = Spec(dataset.obs_dim, dataset.action_space)
    if getattr(cfg, "normalize_observations", False):  # statistics of the data, kept in the run
        moments = dataset.stats.observations if streamed else None  # gathered when it was opened
        spec = Spec(dataset.obs_dim, dataset.action_space, *(normalizer(moments.mean, moments.std) if streamed
                                                             else observation_stats(dataset.observations)))
    if getattr(cfg, "normalize_rewards", False):  # the factor is kept in the run like the statistics
        spec = dataclasses.replace(spec, reward_scale=reward_scale(dataset))
    record = RunConfig(algorithm, cfg, settings, spec, DatasetRef.of(dataset, dataset_path),
                       bool(diagnostics), bool(stop_on_divergence))

    carry = init_states(algorithm, spec, cfg, settings, keep_program=keep_programs), init_keys(settings)
    done, metrics = 0, []
    folder = RunFolder(out) if out is not None else None
    # one writer per run folder, for the run's whole life: a second is refused with our PID
    with folder.lock() if folder is not None else contextlib.nullcontext():
        if folder is not None:
            done, carry, metrics = folder.start(record, carry, resume)

        feed = Feed(dataset, settings.seed) if streamed else None
        data = feed.window_at(done // settings.chunk_size) if streamed else DeviceData.from_dataset(dataset)
        if algorithm.mc_returns:
            data = data.with_returns(dataset, cfg.gamma)
        chunk_fn = chunk_runner(algorithm, cfg, spec, settings.batch_size)
        # a streamed dataset's probe is drawn from its sample of whole episodes, under its own bound
        monitor = (diag.make_monitor(algorithm, cfg, spec, dataset.sample() if streamed else dataset,
                                     whole=dataset if streamed else None) if diagnostics else None)
        alarm = diag.Alarm(monitor.scale) if monitor else None
        if monitor is not None and not keep_programs:
            release_search()
        # the initialiser's and the monitor's compilations (and a stream's opening pass and first
        # blocks) left freed heap behind: handed back before the chunk compiles on top of it
        jax.block_until_ready((carry, data))
        release_freed_heap()
        for line in metrics if alarm else ():  # a resumed run's alarm, rebuilt from its metrics
            alarm.observe(line)
        stopped, trimmed = None, False
        every = max(1, -(-settings.checkpoint_every // settings.chunk_size)) * settings.chunk_size
        with progress_bar(progress, algorithm.name, settings, done) as advance:
            while done < settings.steps:
                # chunks end on multiples of chunk_size, also after resuming from a run's last step
                length = min(settings.chunk_size - done % settings.chunk_size, settings.steps - done)
                healthy = jax.tree.map(np.array, carry) if stop_on_divergence else None  # a host copy
                carry, chunk_metrics = chunk_fn(carry, data, length)
                if feed is not None and done + length < settings.steps:
                    # read while the chunk runs; the window's update waits for the chunk
                    data = feed.advance(data, done // settings.chunk_size)
                if not trimmed:  # the first chunk compiled its programs: the compiler's memory is free
                    jax.block_until_ready(carry)
                    release_freed_heap()
                    trimmed = True
                before, done = done, done + length
                measured = monitor.check(carry[0]) if monitor else {}
                lines = metric_lines({**chunk_metrics, **measured}, done, settings)
                metrics.extend(lines)
                fired = [line["seed"] for line in lines if alarm and alarm.observe(line)]
                if fired and stop_on_divergence:
                    carry = jax.tree.map(jnp.asarray, healthy)
                    stopped = {"step": done, "kept_step": before, "seeds": fired}
                written = None
                if folder is not None:
                    folder.append_metrics(lines)
                    if stopped:
                        folder.clear_checkpoints_after(before)
                        written = folder.write_checkpoint(before, carry)
                    elif done // every > before // every or done == settings.steps:
                        written = folder.write_checkpoint(done, carry)
                    if monitor:
                        folder.write_diagnostics(diag.summary(monitor.info, alarm, settings.seed_values, stopped))
                if on_chunk is not None:
                    on_chunk(before if stopped else done, lines, written)
                advance(length)
                if stopped:
                    done = before
                    break
        state = carry[0]
        if folder is not None:
            folder.write_params(done, carry)
    report = diag.summary(monitor.info, alarm, settings.seed_values, stopped) if monitor else None
    return Run(algorithm, cfg, spec, settings, state, done, metrics, None if folder is None else folder.path,
               record, report)


def metric_lines(chunk_metrics: dict, step: int, settings: Settings) -> list[dict]:
    host = {k: np.asarray(v) for k, v in chunk_metrics.items()}
    return [
        {"step": step, "seed": s, **{k: float(v[i]) for k, v in host.items()}}
        for i, s in enumerate(settings.seed_values)
    ]


class progress_bar(Progress):
    """train()'s progress: tether.progress.Progress (a bar on a terminal, a plain line every few
    seconds otherwise) labelled by the run's algorithm and seeds. A hook by name: benchmarks/peers.py
    puts a chunk timer in its place."""

    def __init__(self, enabled: bool, name: str, settings: Settings, done: int):
        seeds = f"{settings.seeds} seed{'s' if settings.seeds > 1 else ''}"
        super().__init__(f"train {name} ×{seeds}", settings.steps, done=done, enabled=enabled)
