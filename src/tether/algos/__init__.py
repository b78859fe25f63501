"""The algorithms, one file each, found by name and action kind; from Python, chosen with their
options as `tether.algos.IQL(expectile=0.8)`.

A paper's name (bc, cql, iql, bcq) means the same method for discrete and continuous actions; the
registry holds one implementation per kind, and the engine picks the one the dataset's actions
need. Continuous implementations live in tether.algos.continuous.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
from dataclasses import dataclass
from typing import Any

from tether.algos.core import Algorithm, Batch, Spec
from tether.errors import ConfigError

KINDS = ("discrete", "continuous")
_MODULES = {  # discrete: the registry's original table, under its original name
    "bc": "tether.algos.bc",
    "bcq": "tether.algos.bcq",
    "cql": "tether.algos.cql",
    "dqn": "tether.algos.dqn",
    "iql": "tether.algos.iql",
    "spibb": "tether.algos.spibb_dqn",
}
_CONTINUOUS = {
    "awac": "tether.algos.continuous.awac",
    "bc": "tether.algos.continuous.bc",
    "bcq": "tether.algos.continuous.bcq",
    "calql": "tether.algos.continuous.calql",
    "cql": "tether.algos.continuous.cql",
    "edac": "tether.algos.continuous.edac",
    "iql": "tether.algos.continuous.iql",
    "rebrac": "tether.algos.continuous.rebrac",
    "sac": "tether.algos.continuous.sac",
    "sacn": "tether.algos.continuous.sacn",
    "td3": "tether.algos.continuous.td3",
    "td3bc": "tether.algos.continuous.td3bc",
}


def _table(kind: str) -> dict[str, str]:
    return _MODULES if kind == "discrete" else _CONTINUOUS


def names(kind: str | None = "discrete") -> list[str]:
    """The names with an implementation for `kind`; kind=None: every name of either kind."""
    if kind is None:
        return sorted({n for k in KINDS for n in _table(k)})
    return sorted(_table(kind))


def kinds(name: str) -> list[str]:
    """The action kinds `name` has an implementation for; an unknown name is refused."""
    found = [k for k in KINDS if name in _table(k)]
    if not found:
        known = "; ".join(f"{', '.join(names(k))} ({k})" for k in KINDS)
        raise ConfigError(f"unknown algorithm {name!r}; known: {known}")
    return found


def get(name: str, kind: str | None = None) -> Algorithm:
    """The algorithm called `name` for actions of `kind`.

    Without a kind: the name's only implementation, or the discrete one where both exist (the
    registry's original meaning, and what run folders without an action kind hold).
    """
    available = kinds(name)
    kind = kind or available[0]
    if kind not in available:
        raise ConfigError(f"algorithm {name} takes {available[0]} actions, not {kind} ones")
    return importlib.import_module(_table(kind)[name]).ALGORITHM


# ---------------------------------------------------------------------- choosing one from Python


@dataclass(frozen=True)
class Choice:
    """An algorithm by name with its options, before a dataset's action kind picks which
    implementation runs: what `tether.algos.IQL(expectile=0.8)` returns and `tether.train` takes."""

    name: str
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def overrides(self) -> dict:
        return dict(self.options)

    def config(self, kind: str):
        """The typed config of the implementation for `kind`, with these options applied."""
        return get(self.name, kind).make_config(self.overrides)


class Chooser:
    """`tether.algos.IQL(**options)`: the options are checked at once against every action kind
    the name has (an option either kind takes is accepted; the dataset's kind decides later)."""

    def __init__(self, name: str):
        self.name = name
        self.__name__ = self.__qualname__ = CLASS_NAMES[name]

    def __repr__(self) -> str:
        return f"tether.algos.{self.__name__}"

    def __call__(self, **options) -> Choice:
        check_options(self.name, options)
        return Choice(self.name, tuple(sorted(options.items())))

    @property
    def __signature__(self) -> inspect.Signature:
        params = {}
        for kind in kinds(self.name):
            for f in dataclasses.fields(get(self.name, kind).config):
                default = getattr(get(self.name, kind).config(), f.name)
                params.setdefault(f.name, inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY,
                                                            default=default, annotation=f.type))
        return inspect.Signature(list(params.values()), return_annotation=Choice)


CLASS_NAMES = {"awac": "AWAC", "bc": "BC", "bcq": "BCQ", "cql": "CQL", "dqn": "DQN", "edac": "EDAC",
               "iql": "IQL", "rebrac": "ReBRAC", "sac": "SAC", "sacn": "SACN", "spibb": "SPIBB",
               "td3": "TD3", "td3bc": "TD3BC"}
AWAC, BC, BCQ, CQL, DQN, EDAC, IQL, ReBRAC, SAC, SACN, SPIBB, TD3, TD3BC = (Chooser(n) for n in CLASS_NAMES)


def check_options(name: str, options: dict) -> None:
    """Refuse `options` unless some implementation of `name` takes them all, each in its domain:
    what can be said before a dataset's action kind picks the implementation. The error is that
    of a kind which has every option named (its domain error), else the first kind's."""
    errors = []
    for kind in kinds(name):
        algorithm = get(name, kind)
        try:
            algorithm.make_config(options)
            return
        except ConfigError as e:
            has_all = set(options) <= {f.name for f in dataclasses.fields(algorithm.config)}
            errors.append((not has_all, len(errors), e))
    raise min(errors, key=lambda t: t[:2])[2]


def configure(algo, config, kind: str, origin: str = "the dataset") -> tuple[Algorithm, Any, set[str]]:
    """(algorithm, typed config, the option names the caller set) for data of action `kind`.

    `algo` is a name with `config` a dict of options (or None), a Choice (tether.algos.IQL(...)),
    or an algorithm's config dataclass (IQLConfig(...)), with `config` None.
    """
    if isinstance(algo, Chooser):
        algo = algo()
    if isinstance(algo, Choice) or _is_config(algo):
        if config is not None:
            raise ConfigError(f"give the options inside {algo!r} or as a dict with the algorithm's name, "
                              "not both")
    if _is_config(algo):
        found = [a for a in (get(n, k) for k in KINDS for n in names(k)) if type(algo) is a.config]
        if not found:
            raise ConfigError(f"{type(algo).__name__} is not the config of any tether algorithm")
        if found[0].action_kind != kind:
            raise ConfigError(f"{type(algo).__name__} is the {found[0].name} config for "
                              f"{found[0].action_kind} actions, but {origin} has {kind} actions")
        default = found[0].config()
        chosen = {f.name for f in dataclasses.fields(algo) if getattr(algo, f.name) != getattr(default, f.name)}
        return found[0], found[0].checked(algo), chosen
    if isinstance(algo, Choice):
        name, overrides = algo.name, algo.overrides
    elif isinstance(algo, str):
        if config is not None and not isinstance(config, dict):
            raise ConfigError(f"the options of {algo} must be a dict (or pass tether.algos."
                              f"{CLASS_NAMES.get(algo, algo.upper())}(...) alone), got {type(config).__name__}")
        name, overrides = algo, dict(config or {})
    else:
        raise ConfigError("the algorithm must be a name ('iql'), tether.algos.IQL(...) or a config "
                          f"dataclass, got {type(algo).__name__}")
    available = kinds(name)
    if kind not in available:
        raise ConfigError(f"algorithm {name} takes {' or '.join(available)} actions but dataset "
                          f"{origin} has {kind} actions")
    algorithm = get(name, kind)
    return algorithm, algorithm.make_config(overrides), set(overrides)


def _is_config(obj) -> bool:
    return dataclasses.is_dataclass(obj) and not isinstance(obj, type) and not isinstance(obj, Choice)


__all__ = ["AWAC", "BC", "BCQ", "CQL", "DQN", "EDAC", "IQL", "KINDS", "SAC", "SACN", "SPIBB", "TD3", "TD3BC",
           "Algorithm", "Batch", "Choice", "ReBRAC", "Spec", "check_options", "configure", "get", "kinds",
           "names"]
