"""The Dataset: logged steps stored column by column and grouped into contiguous episodes.

A step is (observation, action, reward, terminal, timeout). The observation that follows a step
is the next row of its episode; only the observation after each episode's last step is stored
apart (``final_observations``), so observations live once in memory.
"""

from __future__ import annotations

import hashlib
import numbers
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from tether.data import formats
from tether.data.formats.checks import flags
from tether.data.spaces import ActionSpace, Box, Discrete
from tether.domains import DISCOUNT
from tether.errors import DatasetError


@dataclass(eq=False)
class Dataset:
    """Logged interaction, one row per step; episodes are contiguous runs of rows.

    ``terminals[i]``: the episode really ended after step i (no bootstrap from what follows).
    ``timeouts[i]``: the episode was cut after step i by a time limit or the end of a log window
    (the return would have continued: bootstrap from the next observation). Never merged.
    """

    observations: np.ndarray  # float32 [N, obs_dim]
    actions: np.ndarray  # int64 [N] (Discrete) or float32 [N, act_dim] (Box)
    rewards: np.ndarray  # float32 [N]
    terminals: np.ndarray  # bool [N]
    timeouts: np.ndarray  # bool [N]
    episode_starts: np.ndarray  # int64 [E], first row of each episode, episode_starts[0] == 0
    final_observations: np.ndarray  # float32 [E, obs_dim], what followed each episode's last step
    action_space: ActionSpace
    behavior_probs: np.ndarray | None = None  # float32 [N], probability of the logged action
    metadata: dict = field(default_factory=dict)  # source, env_id, gamma, description, ...
    origin: str = "dataset"  # where it came from, for error messages; not stored

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_transitions(
        cls,
        observations,
        actions,
        rewards,
        next_observations,
        terminals,
        timeouts,
        action_space: ActionSpace,
        behavior_probs=None,
        metadata: dict | None = None,
        origin: str = "dataset",
    ) -> Dataset:
        """Build from per-step arrays as an environment loop records them.

        An episode ends at every step flagged terminal or timeout; the rows after the last such
        flag form a final episode that the log cut short. Inside an episode, next_observations[i]
        must equal observations[i + 1].
        """
        obs = np.asarray(observations)
        nxt = np.asarray(next_observations)
        # 0/1 or true/false; a cast would read 0.5 as an episode's end
        term = flags(np.asarray(terminals).reshape(-1), "terminals", origin)
        tout = flags(np.asarray(timeouts).reshape(-1), "timeouts", origin)
        n = len(obs)
        if len(nxt) != n or len(term) != n or len(tout) != n:
            raise DatasetError(
                f"observations has {n} rows but next_observations has {len(nxt)}, terminals "
                f"{len(term)}, timeouts {len(tout)} in {origin}"
            )
        if nxt.shape != obs.shape:
            raise DatasetError(
                f"next_observations has shape {nxt.shape} but observations has {obs.shape} "
                f"in {origin}"
            )
        ends = np.flatnonzero(term | tout)
        if n and (len(ends) == 0 or ends[-1] != n - 1):
            ends = np.append(ends, n - 1)
        starts = np.concatenate([[0], ends[:-1] + 1]).astype(np.int64) if n else np.zeros(0, np.int64)
        inner = np.ones(n, dtype=bool)
        inner[ends] = False
        if n > 1:
            inside = np.flatnonzero(inner[:-1])
            a, b = nxt[inside], obs[inside + 1]
            # NaN == NaN here, so a NaN observation is reported by validate() as a NaN.
            same = (a == b) | ((a != a) & (b != b))
            differ = inside[~np.all(same, axis=tuple(range(1, obs.ndim)))]
            if len(differ):
                r = int(differ[0])
                raise DatasetError(
                    f"next_observations[{r}] differs from observations[{r + 1}] although row {r} "
                    f"ends no episode ({len(differ)} such rows) in {origin}"
                )
        ds = cls(
            observations=_as_float32(obs),
            actions=_actions_as(np.asarray(actions), action_space),
            rewards=_as_float32(np.asarray(rewards)),
            terminals=term,
            timeouts=tout,
            episode_starts=starts,
            final_observations=_as_float32(nxt[ends]) if n else _as_float32(nxt[:0]),
            action_space=action_space,
            behavior_probs=None if behavior_probs is None else _as_float32(np.asarray(behavior_probs)),
            metadata=dict(metadata or {}),
            origin=origin,
        )
        ds.validate()
        return ds

    @classmethod
    def concatenate(cls, parts: Sequence[Dataset], metadata: dict | None = None,
                    origin: str = "dataset") -> Dataset:
        """The episodes of `parts` in order, as one dataset (only the last may be unfinished).

        behavior_probs are kept when every part has them, each row with its own part's value.
        """
        if not parts:
            raise DatasetError(f"no datasets to concatenate into {origin}")
        first = parts[0]
        for p in parts[1:]:
            if p.action_space != first.action_space or p.obs_dim != first.obs_dim:
                raise DatasetError(
                    f"cannot concatenate {p.origin} (action space {p.action_space.to_dict()}, "
                    f"{p.obs_dim} observation values) with {first.origin} (action space "
                    f"{first.action_space.to_dict()}, {first.obs_dim} observation values)"
                )
        offsets = np.cumsum([0] + [p.num_steps for p in parts[:-1]])
        probs = [p.behavior_probs for p in parts]
        ds = cls(
            observations=np.concatenate([p.observations for p in parts]),
            actions=np.concatenate([p.actions for p in parts]),
            rewards=np.concatenate([p.rewards for p in parts]),
            terminals=np.concatenate([p.terminals for p in parts]),
            timeouts=np.concatenate([p.timeouts for p in parts]),
            episode_starts=np.concatenate(
                [p.episode_starts + o for p, o in zip(parts, offsets, strict=True)]
            ).astype(np.int64),
            final_observations=np.concatenate([p.final_observations for p in parts]),
            action_space=first.action_space,
            behavior_probs=None if any(b is None for b in probs) else np.concatenate(probs),
            metadata=dict(metadata or {}),
            origin=origin,
        )
        return ds.validate()

    # ------------------------------------------------------------------ shape

    @property
    def num_steps(self) -> int:
        return int(len(self.observations))

    @property
    def num_episodes(self) -> int:
        return int(len(self.episode_starts))

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def discrete(self) -> bool:
        return isinstance(self.action_space, Discrete)

    @property
    def episode_ends(self) -> np.ndarray:
        """One past the last row of each episode."""
        return np.append(self.episode_starts[1:], self.num_steps).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        return self.episode_ends - self.episode_starts

    @property
    def episode_index(self) -> np.ndarray:
        """The episode each row belongs to."""
        return np.repeat(np.arange(self.num_episodes), self.episode_lengths)

    @property
    def next_index(self) -> np.ndarray:
        """Row of each step's next observation in concat(observations, final_observations)."""
        nxt = np.arange(1, self.num_steps + 1, dtype=np.int64)
        nxt[self.episode_ends - 1] = self.num_steps + np.arange(self.num_episodes)
        return nxt

    @property
    def next_observations(self) -> np.ndarray:
        """A materialised copy of each step's next observation (for users; training indexes)."""
        return np.concatenate([self.observations, self.final_observations])[self.next_index]

    @property
    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of each episode."""
        sums = np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts)
        return sums if self.num_steps else np.zeros(0)

    def discounted_returns(self, gamma: float) -> np.ndarray:
        """Discounted return from the first step of each episode (no bootstrap at the cut)."""
        out = np.zeros(self.num_episodes)
        for e, (s, t) in enumerate(zip(self.episode_starts, self.episode_ends, strict=True)):
            r = self.rewards[s:t].astype(np.float64)
            out[e] = float(np.sum(r * gamma ** np.arange(len(r))))
        return out

    def returns_to_go(self, gamma: float) -> np.ndarray:
        """Per step, the discounted return from that step to its episode's end (float64), with no
        bootstrap where the episode was cut: the Monte-Carlo return of the logging policy."""
        return returns_to_go(self.rewards, self.episode_starts, gamma)

    def first_episodes(self, n: int) -> Dataset:
        """The dataset's first n episodes (all of them if it has fewer)."""
        n = min(int(n), self.num_episodes)
        end = int(self.episode_ends[n - 1])
        return replace(
            self,
            observations=self.observations[:end],
            actions=self.actions[:end],
            rewards=self.rewards[:end],
            terminals=self.terminals[:end],
            timeouts=self.timeouts[:end],
            episode_starts=self.episode_starts[:n],
            final_observations=self.final_observations[:n],
            behavior_probs=None if self.behavior_probs is None else self.behavior_probs[:end],
            origin=f"{self.origin} (first {n} episodes)",
        )

    def select_episodes(self, indices, origin: str | None = None) -> Dataset:
        """The episodes at `indices` (in that order) as a dataset of their own."""
        idx = np.asarray(indices, np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_episodes):
            raise DatasetError(f"{self.origin} has {self.num_episodes} episodes; no episode {int(idx.max())}")
        starts, lengths = self.episode_starts[idx], self.episode_lengths[idx]
        new_starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if idx.size else idx
        rows = np.repeat(starts - new_starts, lengths) + np.arange(int(lengths.sum()))
        return replace(
            self,
            observations=self.observations[rows],
            actions=self.actions[rows],
            rewards=self.rewards[rows],
            terminals=self.terminals[rows],
            timeouts=self.timeouts[rows],
            episode_starts=new_starts,
            final_observations=self.final_observations[idx],
            behavior_probs=None if self.behavior_probs is None else self.behavior_probs[rows],
            origin=origin or f"{self.origin} ({idx.size} episodes)",
        )

    def with_metadata(self, **updates) -> Dataset:
        return replace(self, metadata={**self.metadata, **updates})

    def save(self, path: str | os.PathLike) -> Path:
        """Write to path atomically, in the format its extension names (.parquet, .npz)."""
        return formats.save(self, path)

    # ------------------------------------------------------------------ validation

    def validate(self, first_row: int = 0, first_episode: int = 0) -> Dataset:
        """Raise DatasetError naming the field and first bad row; return self when sound.

        `first_row`, `first_episode`: where these rows start in a larger log, for the numbers an
        error gives (a streamed dataset validates block by block, tether.data.stream)."""
        where = self.origin
        row0, ep0 = int(first_row), int(first_episode)
        n = len(self.observations) if hasattr(self.observations, "__len__") else 0

        def fail(msg: str):
            raise DatasetError(f"{msg} in {where}")

        if n == 0:
            fail("the dataset is empty (0 steps)")
        for name in ("actions", "rewards", "terminals", "timeouts", "behavior_probs"):
            arr = getattr(self, name)
            if arr is not None and len(arr) != n:
                fail(f"{name} has {len(arr)} rows but observations has {n}")

        _check_dtype(self.observations, np.float32, 2, "observations", fail)
        _check_dtype(self.rewards, np.float32, 1, "rewards", fail)
        _check_dtype(self.terminals, np.bool_, 1, "terminals", fail)
        _check_dtype(self.timeouts, np.bool_, 1, "timeouts", fail)
        _check_dtype(self.episode_starts, np.int64, 1, "episode_starts", fail)
        space = self.action_space
        if isinstance(space, Discrete):
            _check_dtype(self.actions, np.int64, 1, "actions", fail, "for a discrete action space")
        elif isinstance(space, Box):
            _check_dtype(self.actions, np.float32, 2, "actions", fail, "for a continuous action space")
            if self.actions.shape[1] != space.dim:
                fail(f"actions have {self.actions.shape[1]} columns but the action space has {space.dim}")
        else:
            fail(f"action_space must be Discrete or Box, not {type(space).__name__}")

        _check_finite(self.observations, "observations", fail, row0)
        _check_finite(self.rewards, "rewards", fail, row0)
        if isinstance(space, Box):
            _check_finite(self.actions, "actions", fail, row0)
            low = np.asarray(space.low, dtype=np.float32)
            high = np.asarray(space.high, dtype=np.float32)
            bad = np.flatnonzero(np.any((self.actions < low) | (self.actions > high), axis=1))
            if len(bad):
                r = int(bad[0])
                fail(
                    f"actions has {len(bad)} rows outside the action space bounds "
                    f"(first at row {r + row0}: {self.actions[r].tolist()}, low {list(space.low)}, "
                    f"high {list(space.high)})"
                )
        else:
            bad = np.flatnonzero((self.actions < 0) | (self.actions >= space.n))
            if len(bad):
                r = int(bad[0])
                fail(
                    f"actions has {len(bad)} values outside 0..{space.n - 1} "
                    f"(first at row {r + row0}: {int(self.actions[r])})"
                )

        if self.behavior_probs is not None:
            bp = self.behavior_probs
            _check_dtype(bp, np.float32, 1, "behavior_probs", fail)
            _check_finite(bp, "behavior_probs", fail, row0)
            bad = np.flatnonzero((bp <= 0) | (bp > 1)) if isinstance(space, Discrete) else np.flatnonzero(bp <= 0)
            if len(bad):
                r = int(bad[0])
                bound = "in (0, 1]" if isinstance(space, Discrete) else "positive"
                fail(
                    f"behavior_probs has {len(bad)} values not {bound} "
                    f"(first at row {r + row0}: {float(bp[r])}); a logged action cannot have probability 0"
                )

        starts = self.episode_starts
        if len(starts) == 0 or starts[0] != 0:
            fail("episode_starts must begin with row 0")
        lengths = np.diff(np.append(starts, n))
        empty = np.flatnonzero(lengths == 0)
        if len(empty):
            e = int(empty[0])
            fail(f"episode {e} has zero steps (it starts at row {int(starts[e])})")
        backwards = np.flatnonzero(lengths < 0)
        if len(backwards):
            e = int(backwards[0])
            fail(f"episode_starts[{e + 1 if e + 1 < len(starts) else e}] is out of order or past the "
                 f"last row {n - 1}")
        e_count = len(starts)
        if self.final_observations.shape != (e_count, self.observations.shape[1]):
            fail(
                f"final_observations has shape {tuple(self.final_observations.shape)}, expected "
                f"({e_count}, {self.observations.shape[1]}): one row per episode"
            )
        _check_dtype(self.final_observations, np.float32, 2, "final_observations", fail)
        _check_finite(self.final_observations, "final_observations", fail, ep0)

        ends = starts + lengths - 1
        is_end = np.zeros(n, dtype=bool)
        is_end[ends] = True
        for name in ("terminals", "timeouts"):
            mid = np.flatnonzero(getattr(self, name) & ~is_end)
            if len(mid):
                r = int(mid[0])
                e = int(np.searchsorted(starts, r, side="right") - 1)
                fail(f"{name}[{r + row0}] is set but episode {e + ep0} continues to row {int(ends[e]) + row0}")
        open_ = np.flatnonzero(~(self.terminals[ends[:-1]] | self.timeouts[ends[:-1]]))
        if len(open_):
            e = int(open_[0])
            fail(
                f"episode {e + ep0} ends at row {int(ends[e]) + row0} with neither terminal nor timeout set, "
                f"and it is not the last episode of the log"
            )
        if not isinstance(self.metadata, dict):
            fail(f"metadata must be a table of keys and values, got {type(self.metadata).__name__}")
        metadata_gamma(self.metadata, where)  # the one field of it that training and OPE read
        return self


def returns_to_go(rewards, episode_starts, gamma: float) -> np.ndarray:
    """Per step of the rows `rewards` (episodes starting at `episode_starts`), the discounted sum
    of the rewards from that step to its episode's end (float64), with no bootstrap at the end."""
    rewards = np.asarray(rewards, np.float64)
    g = np.zeros(len(rewards))
    if not len(rewards):
        return g
    starts = np.asarray(episode_starts, np.int64)
    ends = np.append(starts[1:], len(rewards))
    lengths = ends - starts
    # backwards through the steps, all episodes at once: row k from each episode's end
    for k in range(int(lengths.max())):
        rows = ends[lengths > k] - 1 - k
        g[rows] = rewards[rows] + (gamma * g[rows + 1] if k else 0.0)
    return g


def metadata_gamma(metadata: dict, origin: str) -> float | None:
    """The discount a dataset's metadata declares (its `gamma`), None where it declares none. Every
    reader of it goes through here: anything but a number in (0, 1] is a DatasetError naming the
    file and the field, never a silent default."""
    g = metadata.get("gamma")
    if g is None:
        return None
    if isinstance(g, bool) or not isinstance(g, numbers.Real) or not DISCOUNT.contains(float(g)):
        raise DatasetError(f"metadata gamma of {origin} must be {DISCOUNT.text}, got {g!r}")
    return float(g)


def load_file(path: str | os.PathLike) -> Dataset:
    """Read a dataset file (.parquet, .npz, D4RL .hdf5) and validate it; errors name the file."""
    return Dataset(**formats.read(path)).validate()


def fingerprint(ds: Dataset) -> str:
    """SHA-256 of the arrays that training reads (not behavior_probs, metadata or origin): the
    run record keeps it so a resume cannot silently switch data, the benchmark suite checks its
    sets against it."""
    if getattr(ds, "streamed", False):  # tether.data.stream: the digest of its files, taken on opening
        return ds.sha256
    h = hashlib.sha256()
    for arr in (ds.observations, ds.actions, ds.rewards, ds.terminals, ds.timeouts,
                ds.episode_starts, ds.final_observations):
        h.update(np.ascontiguousarray(arr).data)  # the buffer itself: tobytes() copied every array
    return h.hexdigest()


def _as_float32(a: np.ndarray) -> np.ndarray:
    if a.dtype.kind in "fiub":
        return np.ascontiguousarray(a, dtype=np.float32)
    return a


def _actions_as(a: np.ndarray, space: ActionSpace) -> np.ndarray:
    """Cast actions losslessly to the space's dtype; leave anything else for validate()."""
    if isinstance(space, Discrete):
        if a.dtype.kind in "iu" or a.dtype == bool:
            return a.astype(np.int64)
        return a
    a = _as_float32(a)
    return a.reshape(len(a), -1) if a.ndim == 1 else a


def _check_dtype(arr, dtype, ndim, name, fail, why=""):
    if not isinstance(arr, np.ndarray):
        fail(f"{name} must be a NumPy array, got {type(arr).__name__}")
    if arr.dtype != dtype:
        fail(f"{name} must be {np.dtype(dtype).name}{' ' + why if why else ''}, got {arr.dtype}")
    if arr.ndim != ndim:
        fail(f"{name} must have {ndim} dimension(s), got shape {tuple(arr.shape)}")


def _check_finite(arr: np.ndarray, name: str, fail, first: int = 0) -> None:
    flat = arr.reshape(len(arr), -1)
    for kind, bad in (("NaN", np.isnan(flat).any(axis=1)), ("infinite", np.isinf(flat).any(axis=1))):
        rows = np.flatnonzero(bad)
        if len(rows):
            fail(f"{name} has {len(rows)} rows with {kind} values (first at row {int(rows[0]) + first})")
