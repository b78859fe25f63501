"""The run record: everything that fixes a run's result — the algorithm and its typed config, the
engine settings, the spec, the dataset it read — as one value that round-trips through the run
folder's config.json. `tether train --config`, the Python API and the report all read it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from tether import algos
from tether._version import __version__
from tether.algos.core import Algorithm, Spec
from tether.data.dataset import Dataset, fingerprint
from tether.domains import argument
from tether.errors import ConfigError


@dataclass(frozen=True)
class Settings:
    """Engine settings; together with the algorithm config they fix a run's result exactly."""

    steps: int
    seeds: int = 1
    seed: int = 0  # the run's seeds are seed, seed + 1, ..., seed + seeds - 1
    batch_size: int = 256
    chunk_size: int = 1000  # updates per lax.scan call; metrics are averaged per chunk
    checkpoint_every: int = 10_000  # steps, rounded up to whole chunks; the end is always saved

    def __post_init__(self):
        # the domains of tether.train's arguments (tether.domains.ARGUMENTS); 3.0 is kept as 3
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, argument(f.name, getattr(self, f.name)))

    @property
    def seed_values(self) -> list[int]:
        """The run's seeds, in the order of the stacked states' leading axis."""
        return [self.seed + i for i in range(self.seeds)]


@dataclass(frozen=True)
class DatasetRef:
    """What a run knows of the data it was trained on: where it came from and its digest."""

    origin: str
    steps: int
    episodes: int
    sha256: str
    path: str | None = None
    metadata: dict = field(default_factory=dict)
    reward_min: float | None = None
    reward_max: float | None = None
    behavior_return: float | None = None
    behavior_return_std: float | None = None
    stream: dict | None = None  # how a streamed dataset was read: files, row groups, window, block

    @classmethod
    def of(cls, ds: Dataset, path: str | None = None) -> DatasetRef:
        returns = ds.episode_returns
        if getattr(ds, "streamed", False):  # tether.data.stream: its digest is its files'
            return cls(ds.origin, ds.num_steps, ds.num_episodes, ds.sha256, path, ds.metadata,
                       float(ds.stats.rewards.min), float(ds.stats.rewards.max), float(returns.mean()),
                       float(returns.std()), ds.describe_stream())
        return cls(ds.origin, ds.num_steps, ds.num_episodes, fingerprint(ds), path, ds.metadata,
                   float(ds.rewards.min()), float(ds.rewards.max()), float(returns.mean()),
                   float(returns.std()))

    def to_dict(self) -> dict:
        return {"path": self.path, "origin": self.origin, "steps": self.steps, "episodes": self.episodes,
                "sha256": self.sha256, "metadata": self.metadata, "reward_min": self.reward_min,
                "reward_max": self.reward_max, "behavior_return": self.behavior_return,
                "behavior_return_std": self.behavior_return_std,
                **({"stream": self.stream} if self.stream else {})}

    @classmethod
    def from_dict(cls, d: dict) -> DatasetRef:
        return cls(d.get("origin", "?"), int(d.get("steps", 0)), int(d.get("episodes", 0)),
                   d.get("sha256", ""), d.get("path"), d.get("metadata") or {}, d.get("reward_min"),
                   d.get("reward_max"), d.get("behavior_return"), d.get("behavior_return_std"),
                   d.get("stream"))


@dataclass(frozen=True)
class RunConfig:
    """One run, fully specified. `to_dict()` is the run folder's config.json."""

    algorithm: Algorithm
    config: Any  # the algorithm's own frozen config dataclass
    settings: Settings
    spec: Spec
    dataset: DatasetRef | None = None
    diagnostics: bool = True
    stop_on_divergence: bool = False
    version: str = __version__

    @property
    def algo(self) -> str:
        return self.algorithm.name

    @property
    def seeds(self) -> list[int]:
        return self.settings.seed_values

    def to_dict(self) -> dict:
        return {
            "algo": self.algorithm.name,
            "action_kind": self.algorithm.action_kind,
            "algo_config": dataclasses.asdict(self.config),
            "settings": dataclasses.asdict(self.settings),
            "spec": self.spec.to_dict(),
            "dataset": None if self.dataset is None else self.dataset.to_dict(),
            "diagnostics": {"enabled": self.diagnostics, "stop_on_divergence": self.stop_on_divergence},
            "tether_version": self.version,
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "run config") -> RunConfig:
        """The record of a config.json. Anything that is not one is a ConfigError that names
        `source` and the key at fault."""
        if not isinstance(d, dict):
            raise ConfigError(f"{source} is not a tether run config (not a table of keys)")
        missing = [k for k in ("algo", "algo_config", "settings", "spec") if k not in d]
        if missing:
            raise ConfigError(f"{source} is not a tether run config (no {', '.join(repr(k) for k in missing)})")
        for key in ("algo_config", "settings", "spec"):
            if not isinstance(d[key], dict):
                raise ConfigError(f"{source}: key {key} must be a table, got {d[key]!r}")
        known = [f.name for f in dataclasses.fields(Settings)]
        unknown = sorted(set(d["settings"]) - set(known))
        if unknown:
            raise ConfigError(f"{source}: key settings: unknown key {unknown[0]!r}; the keys are {', '.join(known)}")
        try:
            spec = Spec.from_dict(d["spec"])
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ConfigError(f"{source}: key spec is not a data spec ({type(e).__name__}: {e})") from None
        try:
            algorithm = algos.get(d["algo"], d.get("action_kind", spec.action_space.kind))
            config = algorithm.make_config(d["algo_config"])
            settings = Settings(**d["settings"])
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}") from None
        try:
            dataset = None if d.get("dataset") is None else DatasetRef.from_dict(d["dataset"])
        except (TypeError, ValueError, AttributeError) as e:
            raise ConfigError(f"{source}: key dataset is not a dataset reference ({e})") from None
        diag = d.get("diagnostics") or {}
        if not isinstance(diag, dict):
            raise ConfigError(f"{source}: key diagnostics must be a table, got {diag!r}")
        return cls(algorithm, config, settings, spec, dataset, bool(diag.get("enabled", True)),
                   bool(diag.get("stop_on_divergence", False)), d.get("tether_version", "?"))
