"""Action spaces of a dataset: a finite set of actions, or a box of real vectors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Discrete:
    """Actions are the integers 0 .. n-1."""

    n: int

    kind = "discrete"

    def to_dict(self) -> dict:
        return {"kind": "discrete", "n": int(self.n)}


@dataclass(frozen=True)
class Box:
    """Actions are float vectors with low <= a <= high, element-wise."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    kind = "continuous"

    def __post_init__(self):
        # lists and arrays are taken as given; stored as tuples of floats, the space is hashable
        # (the engine keys its compiled programs on it) and compares equal however it was built
        for name in ("low", "high"):
            value = getattr(self, name)
            items = np.asarray(value, dtype=np.float64).reshape(-1) if not isinstance(value, tuple) else value
            object.__setattr__(self, name, tuple(float(x) for x in items))

    @property
    def dim(self) -> int:
        return len(self.low)

    def to_dict(self) -> dict:
        return {"kind": "continuous", "low": list(self.low), "high": list(self.high)}


ActionSpace = Discrete | Box


def space_from_dict(d: dict) -> ActionSpace:
    """The space a header or run record stores; ValueError for one that cannot be a space."""
    if d.get("kind") == "discrete":
        n = d["n"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"a discrete action space needs n, a whole number >= 1, got {n!r}")
        return Discrete(n)
    if d.get("kind") == "continuous":
        low, high = (np.asarray(d[k], dtype=np.float64).reshape(-1) for k in ("low", "high"))
        if not len(low) or low.shape != high.shape or np.isnan(low).any() or np.isnan(high).any() \
                or (low > high).any():
            raise ValueError(f"a continuous action space needs low <= high, as many of each, got {d!r}")
        return Box(tuple(low.tolist()), tuple(high.tolist()))
    raise ValueError(f"unknown action space {d!r}")


def space_from_gymnasium(space) -> ActionSpace:
    """The tether space of a gymnasium action space (Discrete or Box)."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Discrete):
        return Discrete(int(space.n))
    if isinstance(space, gym.spaces.Box):
        low = np.asarray(space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(space.high, dtype=np.float64).reshape(-1)
        return Box(tuple(low.tolist()), tuple(high.tolist()))
    raise ValueError(f"tether supports Discrete and Box action spaces, not {type(space).__name__}")
