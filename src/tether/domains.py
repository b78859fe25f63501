"""Domains: the values an option or argument may take, as objects that parse a value or refuse it
(`Real(0, 1, low_open=True)` is "a number in (0, 1]"). Declared once and checked before any work:
every algorithm option (tether.algos.domains, by algorithm), the numeric arguments of the public
functions (ARGUMENTS below: tether.train, tether.evaluate, tether.recommend, tether.ope.evaluate),
the click ranges of the command's options built from the same objects, and a dataset's metadata
gamma (tether.data.dataset.metadata_gamma).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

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
    """An integer in [low, high] (high None: unbounded): ints, whole floats (3.0) and strings that
    spell one; never a bool."""

    low: int = 0
    high: int | None = None

    @property
    def text(self) -> str:
        return f"an integer >= {self.low}" if self.high is None else f"an integer in [{self.low}, {self.high}]"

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
        if n < self.low or self.high is not None and n > self.high:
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
class RayAddress(Domain):
    """Where runs go on Ray: auto (a cluster started here, else a new local one), local (a new
    local one), or a cluster's address."""

    text = "auto, local or a Ray address (HOST:PORT or ray://HOST:PORT)"

    def parse(self, value) -> str:
        if not isinstance(value, str):
            raise ValueError(value)
        text = value.strip()
        if text in ("auto", "local"):
            return text
        host, _, port = text.removeprefix("ray://").rpartition(":")
        if host and port.isdigit() and 0 < int(port) < 65536:
            return text
        raise ValueError(value)


DISCOUNT = Real(0.0, 1.0, low_open=True)  # γ = 0 learns nothing beyond one reward
RATE = Real(0.0, low_open=True)  # a step size: 0 never moves, below 0 climbs the loss
POSITIVE = Real(0.0, low_open=True)
WEIGHT = Real(0.0)  # a non-negative weight: 0 turns its term off
SHARE = Real(0.0, 1.0)  # a probability or a mixing weight
POLYAK = Real(0.0, 1.0, low_open=True)  # τ: 0 never updates the target, 1 copies it
COUNT = Int(1)
FLAG = Flag()
WIDTHS = Widths()
# numpy and gymnasium refuse negative seeds, JAX's keys take up to 63 bits: 32 leave room for seeds
SEED = Int(0, 2**32 - 1)

# A streamed dataset's defaults (tether.data.stream): steps resident on the device, and steps of
# them replaced after every chunk: 16 blocks, each from a random place in the data
STREAM_WINDOW_ROWS = 262_144
STREAM_BLOCK_ROWS = 16_384

# The numeric arguments of the public functions, by name: one name means one thing everywhere
# (tether.train's seed and tether.evaluate's seed are both SEED). The engine's Settings check
# theirs here too, so a run record read back is held to the same rule.
ROLLBACK_MARGIN_SHARE = 0.05  # rollback_margin's default: this share of the range of the log's returns

ARGUMENTS: dict[str, Domain] = {
    "steps": COUNT,
    "seeds": COUNT,
    "seed": SEED,
    "batch_size": COUNT,
    "chunk_size": COUNT,
    "checkpoint_every": COUNT,
    "episodes": COUNT,  # rollouts per policy seed
    "max_steps": COUNT,
    "env_seed": SEED,
    "bootstrap": Int(0),  # resamples; 0: no interval
    "confidence": Real(0.5, 0.999),  # of the intervals and the gate's lower bound
    "fqe_steps": COUNT,
    "fqe_bootstrap": Maybe(Int(0)),  # FQE's refits; none: 10 where fqe is asked for, else 0
    "gamma": Maybe(DISCOUNT),  # none: the dataset's metadata gamma
    "smoothing": Maybe(Real(0.0, 10.0)),  # σ in unit actions; none: the default
    "margin": Real(),
    "ray": Maybe(RayAddress()),  # none: in this process
    "budget_episodes": COUNT,  # tether finetune's online budget
    "eval_episodes": Int(0),  # greedy episodes per seed scoring a fine-tune's start and result; 0: none
    "stages": COUNT,
    "blocks": COUNT,  # checks of a stage's realised return
    "rollback_margin": Maybe(Real(0.0)),  # in units of return; none: ROLLBACK_MARGIN_SHARE of the log's range
    "n_wedge": Maybe(Real(0.0)),  # SPIBB's N∧: 0 bootstraps nothing; none: the fit's
    "gate_bootstrap": Int(20),  # resamples behind a gate's interval: fewer give no 95% tail
    "offline_share": SHARE,  # of each fine-tuning batch drawn from the logged data
    "epsilon": SHARE,  # a discrete run's share of uniformly random actions while it is fine-tuned online
    "stream_window": COUNT,  # steps of a streamed dataset resident on the device
    "stream_block": COUNT,  # steps of it replaced after each chunk
}


def argument(name: str, value):
    """`value` of the public argument `name` as its domain parses it, or one ConfigError naming
    the argument, the value and the domain (`seed must be an integer in [0, 4294967295], got -1`)."""
    domain = ARGUMENTS[name]
    try:
        return domain.parse(value)
    except (TypeError, ValueError, KeyError, OverflowError):
        raise ConfigError(f"{name} must be {domain.text}, got {value!r}") from None


def arguments(**values) -> dict:
    """Every one of `values` checked by `argument`, parsed."""
    return {name: argument(name, value) for name, value in values.items()}
