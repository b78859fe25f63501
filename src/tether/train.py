"""The training engine: one dataset on the device, batches sampled inside jit, lax.scan over chunks
of updates, vmap over seeds, atomic checkpoints and bit-identical resume. Knows no algorithm."""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path
from typing import Any, NamedTuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from tether import algos
from tether import diagnostics as diag
from tether._version import __version__
from tether.algos.core import Algorithm, Batch, Spec, observation_stats, reward_scale
from tether.atomic import atomic_write
from tether.data.dataset import Dataset, fingerprint
from tether.errors import ConfigError, DatasetError

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
PARAMS_FILE = "params.msgpack"
DIAGNOSTICS_FILE = "diagnostics.json"
CHECKPOINT_DIR = "checkpoints"
KEEP_CHECKPOINTS = 2


class DeviceData(NamedTuple):
    """The dataset as the device holds it: observations once, next observations by index."""

    observations: jax.Array  # [N + E, obs_dim]: every step's observation, then each final one
    actions: jax.Array
    rewards: jax.Array
    terminals: jax.Array  # float32
    next_index: jax.Array  # int32 [N] into observations

    @classmethod
    def from_dataset(cls, ds: Dataset) -> DeviceData:
        actions = ds.actions.astype(np.int32) if ds.discrete else ds.actions
        return cls(
            jnp.asarray(np.concatenate([ds.observations, ds.final_observations])),
            jnp.asarray(actions),
            jnp.asarray(ds.rewards),
            jnp.asarray(ds.terminals.astype(np.float32)),
            jnp.asarray(ds.next_index.astype(np.int32)),
        )

    def sample(self, key: jax.Array, batch_size: int) -> Batch:
        n = self.next_index.shape[0]
        idx = jax.random.randint(key, (batch_size,), 0, n)
        nxt = self.next_index[idx]
        # The next action is the next row's, by the same index as the next observation: within an
        # episode next_index is i + 1 < N; after an episode's last step it points past the steps
        # (into the final observations), and no action was logged there. That row's next action
        # is the row's own (any valid index would do) with has_next_action 0: after a terminal
        # the backup is masked by (1 − d) anyway, and after a timeout or an unfinished log the
        # target must not be pulled towards an action nobody took, so a penalty on it is off.
        has_next = nxt < n
        return Batch(
            observations=self.observations[idx],
            actions=self.actions[idx],
            rewards=self.rewards[idx],
            next_observations=self.observations[nxt],
            terminals=self.terminals[idx],
            next_actions=self.actions[jnp.where(has_next, nxt, idx)],
            has_next_action=has_next.astype(jnp.float32),
        )


@dataclass(frozen=True)
class Settings:
    """Engine settings; together with the algorithm config they fix a run's result exactly."""

    steps: int
    seeds: int = 1
    seed: int = 0  # the run's seeds are seed, seed + 1, ..., seed + seeds - 1
    batch_size: int = 256
    chunk_size: int = 1000  # updates per lax.scan call; metrics are averaged per chunk
    checkpoint_every: int = 10_000  # steps, rounded up to whole chunks; the end is always saved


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
    info: dict = field(default_factory=dict)
    diagnostics: dict | None = None  # what diagnostics.json holds: the bound, the probe, the alarm

    @property
    def seeds(self) -> list[int]:
        return [self.settings.seed + i for i in range(self.settings.seeds)]

    def seed_state(self, i: int) -> Any:
        return jax.tree.map(lambda x: x[i], self.state)

    def _all_seeds(self, fn_name: str, obs) -> np.ndarray:
        fn = getattr(self.algo, fn_name)
        if fn is None:
            raise ConfigError(f"{self.algo.name} has no {fn_name}")
        return np.asarray(per_seed(fn, self.config, self.spec)(self.state, jnp.asarray(obs)))

    def act(self, obs) -> np.ndarray:
        """Actions of every seed's policy: obs [B, d] -> [S, B], or obs [S, B, d] -> [S, B]."""
        return self._all_seeds("act", obs)

    def action_probs(self, obs) -> np.ndarray:
        return self._all_seeds("action_probs", obs)

    def q_values(self, obs) -> np.ndarray:
        return self._all_seeds("q_values", obs)

    def action_dist(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """(loc, scale) [S, B, d] of every seed's stochastic actor in unit actions, before the
        algorithm's squash (Algorithm.action_dist)."""
        loc, scale = self._all_seeds("action_dist", obs)  # the pair, stacked: [2, S, B, d]
        return loc, scale

    @classmethod
    def load(cls, path: str | Path) -> Run:
        """Read a run folder; a run cut short loads from its latest checkpoint."""
        path = Path(path)
        cfg_path = path / CONFIG_FILE
        if not cfg_path.is_file():
            raise ConfigError(f"{path} is not a run folder (no {CONFIG_FILE})")
        saved = read_json(cfg_path)
        try:
            spec = Spec.from_dict(saved["spec"])
            algo = algos.get(saved["algo"], saved.get("action_kind", spec.action_space.kind))
            config = algo.make_config(saved["algo_config"])
            settings = Settings(**saved["settings"])
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"{cfg_path} is not a tether run config ({e})") from None
        template = init_states(algo, spec, config, settings), init_keys(settings)
        params_file = path / PARAMS_FILE
        source = params_file if params_file.is_file() else _latest_checkpoint(path)
        if source is None:
            raise ConfigError(f"{path} holds no parameters yet (no {PARAMS_FILE}, no checkpoint)")
        step, (state, _) = _read_state(source, template)
        diag_file = path / DIAGNOSTICS_FILE
        diagnostics = read_json(diag_file, "diagnostics file") if diag_file.is_file() else None
        return cls(algo, config, spec, settings, state, step, read_metrics(path), path, saved, diagnostics)


@partial(jax.jit, static_argnums=(0, 1, 2))
def _per_seed_apply(fn, config, spec, state, obs):
    axis = 0 if obs.ndim == 3 else None
    return jax.vmap(lambda s, o: fn(s, o, config, spec), in_axes=(0, axis))(state, obs)


def per_seed(fn, config, spec):
    return partial(_per_seed_apply, fn, config, spec)


def train(
    dataset: Dataset,
    algo: str,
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
) -> Run:
    """Train `seeds` independent runs of `algo` on `dataset` for `steps` updates each.

    With `out`, the run folder gets config.json, metrics.jsonl, checkpoints/, diagnostics.json and
    params.msgpack; `resume=True` continues from the latest checkpoint there, with bit-identical
    results. `diagnostics` measures every seed on a probe of dataset states after each chunk (see
    tether.diagnostics); `stop_on_divergence` stops at the first chunk where any seed's divergence
    alarm fires and keeps every seed's parameters from the end of the chunk before (the last
    healthy state), as params.msgpack and as the latest checkpoint.
    """
    kind = dataset.action_space.kind
    if kind not in algos.kinds(algo):
        raise ConfigError(
            f"algorithm {algo} takes {' or '.join(algos.kinds(algo))} actions but dataset "
            f"{dataset.origin} has {kind} actions"
        )
    algorithm = algos.get(algo, kind)
    for name, value in (("steps", steps), ("seeds", seeds), ("batch_size", batch_size),
                        ("chunk_size", chunk_size), ("checkpoint_every", checkpoint_every)):
        if int(value) < 1:
            raise ConfigError(f"{name} must be at least 1, got {value}")
    overrides = dict(config or {})
    cfg = algorithm.make_config(overrides)
    hint = dataset.metadata.get("gamma")
    if "gamma" not in overrides and hint is not None and hasattr(cfg, "gamma"):
        if not isinstance(hint, (int, float)) or not 0.0 < float(hint) <= 1.0:
            raise DatasetError(f"metadata gamma of {dataset.origin} must be a number in (0, 1], got {hint!r}")
        cfg = dataclasses.replace(cfg, gamma=float(hint))  # the dataset's own discount
    spec = Spec(dataset.obs_dim, dataset.action_space)
    if getattr(cfg, "normalize_observations", False):  # statistics of the data, kept in the run
        spec = Spec(dataset.obs_dim, dataset.action_space, *observation_stats(dataset.observations))
    if getattr(cfg, "normalize_rewards", False):  # the factor is kept in the run like the statistics
        spec = dataclasses.replace(spec, reward_scale=reward_scale(dataset))
    settings = Settings(int(steps), int(seeds), int(seed), int(batch_size), int(chunk_size),
                        int(checkpoint_every))
    record = {
        "algo": algorithm.name,
        "action_kind": algorithm.action_kind,
        "algo_config": dataclasses.asdict(cfg),
        "settings": dataclasses.asdict(settings),
        "spec": spec.to_dict(),
        "dataset": {
            "path": dataset_path,
            "origin": dataset.origin,
            "steps": dataset.num_steps,
            "episodes": dataset.num_episodes,
            "sha256": fingerprint(dataset),
            "metadata": dataset.metadata,
            "reward_min": float(dataset.rewards.min()),
            "reward_max": float(dataset.rewards.max()),
            "behavior_return": float(dataset.episode_returns.mean()),
            "behavior_return_std": float(dataset.episode_returns.std()),
        },
        "diagnostics": {"enabled": bool(diagnostics), "stop_on_divergence": bool(stop_on_divergence)},
        "tether_version": __version__,
    }

    carry = init_states(algorithm, spec, cfg, settings), init_keys(settings)
    done, metrics = 0, []
    out_dir = Path(out) if out is not None else None
    if out_dir is not None:
        done, carry, metrics = _open_run_folder(out_dir, record, carry, resume)

    data = DeviceData.from_dataset(dataset)
    chunk_fn = chunk_runner(algorithm, cfg, spec, settings.batch_size)
    monitor = diag.make_monitor(algorithm, cfg, spec, dataset) if diagnostics else None
    alarm = diag.Alarm(monitor.scale) if monitor else None
    for line in metrics if alarm else ():  # a resumed run's alarm, rebuilt from its metrics
        alarm.observe(line)
    stopped = None
    every = max(1, -(-settings.checkpoint_every // settings.chunk_size)) * settings.chunk_size
    with progress_bar(progress, algorithm.name, settings, done) as advance:
        while done < settings.steps:
            # chunks end on multiples of chunk_size, also after resuming from a run's last step
            length = min(settings.chunk_size - done % settings.chunk_size, settings.steps - done)
            healthy = jax.tree.map(np.array, carry) if stop_on_divergence else None  # a host copy
            carry, chunk_metrics = chunk_fn(carry, data, length)
            before, done = done, done + length
            measured = monitor.check(carry[0]) if monitor else {}
            lines = metric_lines({**chunk_metrics, **measured}, done, settings)
            metrics.extend(lines)
            fired = [line["seed"] for line in lines if alarm and alarm.observe(line)]
            if fired and stop_on_divergence:
                carry = jax.tree.map(jnp.asarray, healthy)
                stopped = {"step": done, "kept_step": before, "seeds": fired}
            if out_dir is not None:
                _append_lines(out_dir / METRICS_FILE, lines)
                if stopped:
                    _clear_checkpoints_after(out_dir, before)
                    _write_checkpoint(out_dir, before, carry)
                elif done // every > before // every or done == settings.steps:
                    _write_checkpoint(out_dir, done, carry)
                if monitor:
                    report = diag.summary(monitor.info, alarm, _seed_values(settings), stopped)
                    atomic_write(out_dir / DIAGNOSTICS_FILE, json.dumps(report, indent=2).encode())
            advance(length)
            if stopped:
                done = before
                break
    state = carry[0]
    if out_dir is not None:
        atomic_write(out_dir / PARAMS_FILE, _serialize(done, carry))
    report = diag.summary(monitor.info, alarm, _seed_values(settings), stopped) if monitor else None
    return Run(algorithm, cfg, spec, settings, state, done, metrics, out_dir, record, report)


@lru_cache(maxsize=64)
def chunk_runner(algorithm: Algorithm, cfg, spec: Spec, batch_size: int, data_axis: int | None = None):
    """A jitted function running `length` updates for every seed at once.

    `data` is anything with `sample(key, batch_size) -> Batch`: one dataset shared by the seeds
    (data_axis None), or one per seed stacked on axis 0 (the online replay buffers). One function
    per (algorithm, config, spec, batch size), so that runs alike (seeds, resumes, candidates)
    compile once per data shape: a fresh jax.jit compiles again at every call.
    """

    def one_seed(carry, data, length: int):
        def body(c, _):
            state, key = c
            key, sub = jax.random.split(key)
            state, m = algorithm.update(state, data.sample(sub, batch_size), cfg, spec)
            return (state, key), m

        carry, ms = jax.lax.scan(body, carry, None, length=length)
        return carry, jax.tree.map(jnp.mean, ms)

    def all_seeds(carry, data, length: int):
        # One seed runs unbatched: vmap over an axis of 1 made IQL's update 15–25 % dearer in CPU
        # time here (a batch dimension on every matmul), and a lax.cond whose predicate vmap
        # batches becomes a select that runs both branches. The same math either way.
        if jax.tree.leaves(carry)[0].shape[0] == 1 and data_axis in (None, 0):
            one = jax.tree.map(lambda x: x[0], carry)
            data = data if data_axis is None else jax.tree.map(lambda x: x[0], data)
            return jax.tree.map(lambda x: x[None], one_seed(one, data, length))
        return jax.vmap(one_seed, in_axes=(0, data_axis, None))(carry, data, length)

    run = jax.jit(all_seeds, static_argnums=2, donate_argnums=0)
    return lambda carry, data, length: run(carry, data, length)


def init_states(algorithm: Algorithm, spec: Spec, cfg, settings: Settings):
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), 0) for s in _seed_values(settings)])
    return _initializer(algorithm, spec, cfg)(keys)


@lru_cache(maxsize=64)
def _initializer(algorithm: Algorithm, spec: Spec, cfg):
    return jax.jit(jax.vmap(lambda k: algorithm.init(k, spec, cfg)))


def init_keys(settings: Settings) -> jax.Array:
    return jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), 1) for s in _seed_values(settings)])


def _seed_values(settings: Settings) -> list[int]:
    return [settings.seed + i for i in range(settings.seeds)]


def metric_lines(chunk_metrics: dict, step: int, settings: Settings) -> list[dict]:
    host = {k: np.asarray(v) for k, v in chunk_metrics.items()}
    return [
        {"step": step, "seed": s, **{k: float(v[i]) for k, v in host.items()}}
        for i, s in enumerate(_seed_values(settings))
    ]


# ---------------------------------------------------------------------- run folder


def _open_run_folder(out: Path, record: dict, carry, resume: bool):
    cfg_path = out / CONFIG_FILE
    if cfg_path.exists() and not resume:
        raise ConfigError(f"{out} already holds a run; pass --resume to continue it, or choose another --out")
    if resume and cfg_path.exists():
        saved = read_json(cfg_path)
        for key in ("algo", "algo_config", "spec"):
            if saved.get(key) != json.loads(json.dumps(record[key])):
                raise ConfigError(f"cannot resume {out}: its {key} differs from this command's")
        fixed = {k: v for k, v in record["settings"].items() if k != "steps"}
        if {k: saved.get("settings", {}).get(k) for k in fixed} != fixed:
            raise ConfigError(f"cannot resume {out}: its engine settings differ from this command's")
        if saved.get("dataset", {}).get("sha256") != record["dataset"]["sha256"]:
            raise ConfigError(f"cannot resume {out}: it was trained on a different dataset")
        ckpt = _latest_checkpoint(out)
        if ckpt is not None:
            done, carry = _read_state(ckpt, carry)
            if done > record["settings"]["steps"]:
                raise ConfigError(f"cannot resume {out}: it already ran {done} steps, more than --steps")
            metrics = [m for m in read_metrics(out) if m["step"] <= done]
            atomic_write(out / METRICS_FILE, "".join(json.dumps(m) + "\n" for m in metrics).encode())
            (out / PARAMS_FILE).unlink(missing_ok=True)
            atomic_write(cfg_path, json.dumps(record, indent=2).encode())
            return done, carry, metrics
    out.mkdir(parents=True, exist_ok=True)
    (out / CHECKPOINT_DIR).mkdir(exist_ok=True)
    for stale in (out / CHECKPOINT_DIR).glob("step_*.msgpack"):  # a fresh start owns the folder
        stale.unlink()
    for stale in (PARAMS_FILE, METRICS_FILE, DIAGNOSTICS_FILE):
        (out / stale).unlink(missing_ok=True)
    atomic_write(cfg_path, json.dumps(record, indent=2).encode())
    atomic_write(out / METRICS_FILE, b"")
    return 0, carry, []


def read_metrics(path: Path) -> list[dict]:
    """The metric lines of a run folder; a torn last line (a crash mid-write) is dropped."""
    f = Path(path) / METRICS_FILE
    if not f.is_file():
        return []
    lines = []
    for raw in f.read_text().splitlines():
        try:
            lines.append(json.loads(raw))
        except json.JSONDecodeError:
            break
    return lines


def _serialize(step: int, carry) -> bytes:
    host = jax.tree.map(np.asarray, carry)
    return flax.serialization.msgpack_serialize(
        {"step": step, "carry": flax.serialization.to_state_dict(host)}
    )


def _read_state(path: Path, template):
    """(step, carry) from a checkpoint; `template` is a carry of the right structure."""
    try:
        raw = flax.serialization.msgpack_restore(Path(path).read_bytes())
        restored = flax.serialization.from_state_dict(template, raw["carry"])
        shapes = [np.shape(x) for x in jax.tree.leaves(restored)]
        if shapes != [np.shape(x) for x in jax.tree.leaves(template)]:
            raise ValueError("its arrays have other shapes than this run's networks")
        return int(raw["step"]), jax.tree.map(jnp.asarray, restored)
    except Exception as e:  # msgpack, flax and numpy each raise their own kinds
        raise ConfigError(f"{path} is damaged or belongs to another run ({type(e).__name__}: {e})") from None


def read_json(path: Path, what: str = "tether run config"):
    """A run folder's JSON file; unreadable or damaged → a ConfigError naming the file."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path} is not a readable {what} ({e})") from None


def _write_checkpoint(out: Path, step: int, carry) -> None:
    folder = out / CHECKPOINT_DIR
    folder.mkdir(exist_ok=True)
    atomic_write(folder / f"step_{step:010d}.msgpack", _serialize(step, carry))
    for old in sorted(folder.glob("step_*.msgpack"))[:-KEEP_CHECKPOINTS]:
        old.unlink()


def _clear_checkpoints_after(out: Path, step: int) -> None:
    for ckpt in (out / CHECKPOINT_DIR).glob("step_*.msgpack"):
        if int(ckpt.stem.split("_")[1]) > step:
            ckpt.unlink()


def _latest_checkpoint(out: Path) -> Path | None:
    found = sorted((Path(out) / CHECKPOINT_DIR).glob("step_*.msgpack"))
    return found[-1] if found else None


def _append_lines(path: Path, lines: list[dict]) -> None:
    with open(path, "a") as f:
        f.write("".join(json.dumps(m) + "\n" for m in lines))


class progress_bar:
    """A rich progress bar with steps/s and ETA; silent when disabled."""

    def __init__(self, enabled: bool, name: str, settings: Settings, done: int):
        self.enabled, self.name, self.settings, self.done = enabled, name, settings, done

    def __enter__(self):
        if not self.enabled:
            return lambda n: None
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.bar = Progress(
            TextColumn(f"[bold]{self.name}[/] ×{self.settings.seeds} seeds"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]} steps/s"),
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            transient=False,
        )
        self.bar.start()
        self.task = self.bar.add_task("train", total=self.settings.steps, completed=self.done, rate="…")
        self.t0, self.n0 = time.perf_counter(), 0

        def advance(n: int):
            self.n0 += n
            rate = self.n0 / max(time.perf_counter() - self.t0, 1e-9)
            self.bar.update(self.task, advance=n, rate=f"{rate:,.0f}")

        return advance

    def __exit__(self, *exc):
        if self.enabled:
            self.bar.stop()
        return False
