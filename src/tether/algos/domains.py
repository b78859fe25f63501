"""The domain of every algorithm option: the values each config field may take, declared once here
and checked by `Algorithm.make_config` before any work, so `--set`, a TOML `[set]` table,
`tether.algos.IQL(...)`, a dict and a config dataclass all get one error naming the option, the
value and the domain (`iql option expectile must be a number in (0, 1), got 2.0`).

An option name means one thing in every algorithm that has it (SHARED: `gamma`, `tau`, `hidden`,
the learning rates, ...); a name of one paper's own (`expectile`, `alpha`) is declared under the
algorithm's name in OWN, which is looked at first. tests/test_option_domains.py fails for a field
of any config, the off-policy evaluation models' included, that has no domain here.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tether.algos.nets import INITS, LOG_STD_MAX, LOG_STD_MIN
from tether.errors import ConfigError


class Domain:
    """A set of values: `parse(value)` is the value as the config holds it, or ValueError."""

    text = ""  # what a value must be, as the error says it: "a number in (0, 1]"

    def parse(self, value):
        raise NotImplementedError

    def __str__(self) -> str:
        return self.text


def _number(value) -> float:
    """A real number as float: numbers and strings that spell one; never a bool."""
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, str)):
        raise ValueError(value)
    return float(value)


@dataclass(frozen=True)
class Real(Domain):
    """A finite float in [low, high] (either end open, either end unbounded); never NaN or inf."""

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False

    @property
    def text(self) -> str:
        if math.isfinite(self.low) and math.isfinite(self.high):
            return (f"a number in {'(' if self.low_open else '['}{self.low:g}, "
                    f"{self.high:g}{')' if self.high_open else ']'}")
        if math.isfinite(self.low):
            return f"a finite number {'>' if self.low_open else '>='} {self.low:g}"
        if math.isfinite(self.high):
            return f"a finite number {'<' if self.high_open else '<='} {self.high:g}"
        return "a finite number"

    def contains(self, x: float) -> bool:
        return (math.isfinite(x)
                and (x > self.low if self.low_open else x >= self.low)
                and (x < self.high if self.high_open else x <= self.high))

    def parse(self, value) -> float:
        x = _number(value)
        if not self.contains(x):
            raise ValueError(value)
        return x


@dataclass(frozen=True)
class Int(Domain):
    """An integer ≥ low: ints, whole floats (3.0) and strings that spell one; never a bool."""

    low: int = 0

    @property
    def text(self) -> str:
        return f"an integer >= {self.low}"

    def parse(self, value) -> int:
        if isinstance(value, bool):
            raise ValueError(value)
        if isinstance(value, numbers.Integral):
            n = int(value)
        elif isinstance(value, numbers.Real):
            if not math.isfinite(value) or not float(value).is_integer():
                raise ValueError(value)
            n = int(value)
        elif isinstance(value, str):
            n = int(value.strip())
        else:
            raise ValueError(value)
        if n < self.low:
            raise ValueError(value)
        return n


@dataclass(frozen=True)
class Flag(Domain):
    """true or false: a bool, 0 or 1, or the words true and false."""

    text = "true or false"

    def parse(self, value) -> bool:
        if isinstance(value, str):
            return {"true": True, "false": False}[value.strip().lower()]
        if isinstance(value, (numbers.Integral, np.bool_)) and int(value) in (0, 1):
            return bool(value)
        raise ValueError(value)


@dataclass(frozen=True)
class Choice(Domain):
    """One of a few names."""

    values: tuple[str, ...]

    @property
    def text(self) -> str:
        return f"one of {', '.join(self.values)}"

    def parse(self, value) -> str:
        if not isinstance(value, str) or value not in self.values:
            raise ValueError(value)
        return value


@dataclass(frozen=True)
class Widths(Domain):
    """Hidden layer widths: a non-empty list of integers ≥ 1 (one number is one layer)."""

    text = "a non-empty list of layer widths, each an integer >= 1"

    def parse(self, value) -> tuple[int, ...]:
        items = list(value) if isinstance(value, (list, tuple)) else [value]
        if not items:
            raise ValueError(value)
        return tuple(Int(1).parse(x) for x in items)


@dataclass(frozen=True)
class Maybe(Domain):
    """None (also the words none and null: the option's own default rule) or a value of `inner`."""

    inner: Domain

    @property
    def text(self) -> str:
        return f"{self.inner.text}, or none"

    def parse(self, value):
        if value is None or isinstance(value, str) and value.strip().lower() in ("none", "null"):
            return None
        return self.inner.parse(value)


@dataclass(frozen=True)
class Rule:
    """A condition on several options together; `text` says it, the options' values follow."""

    options: tuple[str, ...]
    holds: Callable[[object], bool]
    text: str


DISCOUNT = Real(0.0, 1.0, low_open=True)  # γ = 0 learns nothing beyond one reward
RATE = Real(0.0, low_open=True)  # a step size: 0 never moves, below 0 climbs the loss
POSITIVE = Real(0.0, low_open=True)
WEIGHT = Real(0.0)  # a non-negative weight: 0 turns its term off
SHARE = Real(0.0, 1.0)  # a probability or a mixing weight
POLYAK = Real(0.0, 1.0, low_open=True)  # τ: 0 never updates the target, 1 copies it
COUNT = Int(1)
FLAG = Flag()
WIDTHS = Widths()

SHARED: dict[str, Domain] = {
    "gamma": DISCOUNT,
    "tau": POLYAK,
    "learning_rate": RATE,
    "actor_learning_rate": RATE,
    "critic_learning_rate": RATE,
    "alpha_learning_rate": RATE,
    "log_alpha_prime_learning_rate": RATE,
    "hidden": WIDTHS,
    "vae_hidden": WIDTHS,
    "normalize_observations": FLAG,
    "normalize_rewards": FLAG,
    "critic_layer_norm": FLAG,
    "target_update_period": COUNT,  # updates between target copies
    "huber_delta": POSITIVE,  # 0 would make the TD loss flat
    "expectile": Real(0.0, 1.0, low_open=True, high_open=True),  # 0 and 1 are min and max, not expectiles
    "beta": WEIGHT,  # inverse temperature: 0 is plain cloning
    "max_weight": POSITIVE,  # the clip on exp(βA)
    "num_critics": COUNT,
    "num_samples": COUNT,
    "init_alpha": POSITIVE,  # its log is learned
    "target_entropy": Maybe(Real()),
    "policy_noise": WEIGHT,  # σ of the target smoothing, unit actions
    "noise_clip": WEIGHT,
    "policy_freq": COUNT,
}

OWN: dict[str, dict[str, Domain]] = {
    "awac": {"awac_lambda": POSITIVE},  # divides the advantage
    "bc": {"policy": Choice(("deterministic", "gaussian"))},  # continuous bc's POLICIES
    "bcq": {
        "threshold": Real(0.0, 1.0, high_open=True),  # the ratio to the likeliest action is ≤ 1: 1 allows none
        "logit_penalty": WEIGHT,
        "phi": WEIGHT,  # 0: the VAE's candidates unperturbed
        "lmbda": SHARE,
        "latent_clip": POSITIVE,
    },
    "cql": {
        "alpha": WEIGHT,
        "cql_alpha": WEIGHT,
        "temperature": POSITIVE,  # divides Q in the logsumexp
        "importance_sample": FLAG,
        "lagrange": FLAG,
        "target_action_gap": Real(),
        "bc_steps": Int(0),
    },
    "edac": {"eta": WEIGHT},
    "iql": {
        "actor_log_std_init": Real(LOG_STD_MIN, LOG_STD_MAX),  # the actor clips its log std there
        "weight_init": Choice(tuple(INITS)),
    },
    "rebrac": {"actor_bc_coef": WEIGHT, "critic_bc_coef": WEIGHT, "normalize_q": FLAG},
    "sacn": {"eta": WEIGHT},
    "td3bc": {"alpha": WEIGHT},  # 0: the actor clones the data
}

_PAIRS = Rule(("num_critics", "eta"), lambda c: c.eta == 0 or c.num_critics >= 2,
              "num_critics must be at least 2 when eta > 0 (the diversity term compares pairs of critics)")
RULES: dict[str, tuple[Rule, ...]] = {"sacn": (_PAIRS,), "edac": (_PAIRS,)}


def of(algo: str, option: str) -> Domain:
    """The declared domain of `algo`'s option; a field without one is a bug of its declaration."""
    found = OWN.get(algo, {}).get(option) or SHARED.get(option)
    if found is None:
        raise LookupError(f"{algo} option {option} has no declared domain (declare it in tether.algos.domains)")
    return found


def parse(algo: str, option: str, value):
    """`value` as `algo`'s config holds it, or a ConfigError naming the option, value and domain."""
    domain = of(algo, option)
    try:
        return domain.parse(value)
    except (TypeError, ValueError, KeyError, OverflowError):
        raise ConfigError(f"{algo} option {option} must be {domain.text}, got {value!r}") from None


def check_rules(algo: str, cfg) -> None:
    """The conditions on several of `algo`'s options together."""
    for rule in RULES.get(algo, ()):
        if not rule.holds(cfg):
            values = ", ".join(f"{o}={getattr(cfg, o)!r}" for o in rule.options)
            raise ConfigError(f"{algo} option {rule.text}, got {values}")
