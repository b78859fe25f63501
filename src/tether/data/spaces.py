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

    @property
    def dim(self) -> int:
        return len(self.low)

    def to_dict(self) -> dict:
        return {"kind": "continuous", "low": list(self.low), "high": list(self.high)}


ActionSpace = Discrete | Box


def space_from_dict(d: dict) -> ActionSpace:
    if d.get("kind") == "discrete":
        return Discrete(int(d["n"]))
    if d.get("kind") == "continuous":
        return Box(tuple(float(x) for x in d["low"]), tuple(float(x) for x in d["high"]))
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
