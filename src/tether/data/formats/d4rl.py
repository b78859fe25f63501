"""D4RL HDF5 files (read only): flat per-step arrays, episodes cut at terminals and timeouts.

Keys: ``observations``, ``actions``, ``rewards``, ``terminals``, ``timeouts`` (optional in the
oldest files), optional ``next_observations``, ``infos/*`` and ``metadata/*``. Without
``next_observations`` the row after a timeout is the next episode's first observation, not
the timeout step's successor, so (as D4RL's own ``qlearning_dataset`` does) a timeout row is not
a step: its observation is what the step before it bootstraps from. The same holds for the
file's last row when it ends no episode.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tether.data.formats.checks import flags, numeric
from tether.data.spaces import Box, Discrete
from tether.errors import DatasetError
from tether.extras import require

REQUIRED = ("observations", "actions", "rewards", "terminals")
KEYS = "observations, actions, rewards, terminals, timeouts, next_observations, infos/*"


def _h5py():
    return require("h5py", extra="d4rl", feature="reading D4RL .hdf5 files")


def read(path: Path) -> dict:
    """The Dataset's fields of a D4RL file."""
    h5py = _h5py()

    origin = path.name
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{origin} is not a readable HDF5 file: {' '.join(str(e).split())}") from None
    try:
        with f:
            return _read(f, origin)
    except OSError as e:  # a file cut short fails on the first read of a missing chunk
        raise DatasetError(f"{origin} is not a readable HDF5 file: {' '.join(str(e).split())}") from None


def _array(f, key: str, origin: str, n: int | None) -> np.ndarray:
    """The numeric array `key`, with `n` rows when given; its dtype is checked before anything
    reads its values."""
    h5py = _h5py()

    item = f.get(key)
    if not isinstance(item, h5py.Dataset):
        raise DatasetError(f"{origin} has no array {key!r} (D4RL keys: {KEYS})")
    a = numeric(item[()], key, origin)
    if n is not None and (a.ndim == 0 or len(a) != n):
        raise DatasetError(f"{key} has {len(a) if a.ndim else 0} rows but observations has {n} in {origin}")
    return a


def _one_per_row(a: np.ndarray, key: str, origin: str) -> np.ndarray:
    flat = a.reshape(len(a), -1)
    if flat.shape[1] != 1:
        raise DatasetError(f"{key} has shape {a.shape}, expected one value per row in {origin}")
    return flat[:, 0]


def _read(f, origin: str) -> dict:
    h5py = _h5py()

    if any(k.startswith("episode_") for k in f.keys()):
        raise DatasetError(f"{origin} holds episode_0, episode_1, ...: it is a Minari data file, "
                           f"not D4RL; read its dataset folder with `tether dataset import-minari`")
    obs = _array(f, "observations", origin, None)
    n = len(obs)
    if n == 0:
        raise DatasetError(f"the dataset is empty (0 steps) in {origin}")
    obs = obs.reshape(n, -1)
    actions = _array(f, "actions", origin, n)
    rewards = _one_per_row(_array(f, "rewards", origin, n), "rewards", origin)
    terminals = flags(_one_per_row(_array(f, "terminals", origin, n), "terminals", origin), "terminals", origin)
    notes = []
    if "timeouts" in f:
        timeouts = _one_per_row(_array(f, "timeouts", origin, n), "timeouts", origin)
        timeouts = flags(timeouts, "timeouts", origin) & ~terminals
    else:
        timeouts = np.zeros(n, dtype=bool)
        notes.append("no timeouts array (an early D4RL file): episodes end at terminals only")
    nxt = _array(f, "next_observations", origin, n).reshape(n, -1) if "next_observations" in f else None

    if actions.dtype.kind in "iu" and actions.ndim == 1:
        space = Discrete(int(actions.max()) + 1)
    else:
        actions = actions.reshape(n, -1).astype(np.float32)
        # Every D4RL task acts in [-1, 1]; a file whose actions leave it gets the data's range.
        if np.all(np.abs(actions) <= 1):
            space = Box((-1.0,) * actions.shape[1], (1.0,) * actions.shape[1])
        else:
            space = Box(tuple(actions.min(0).tolist()), tuple(actions.max(0).tolist()))
            notes.append("actions leave [-1, 1]: the action space is the data's range")

    infos, probs = {}, None
    if isinstance(f.get("infos"), h5py.Group):
        def visit(name, item):
            if isinstance(item, h5py.Dataset):
                if item.ndim == 0 or len(item) != n:
                    raise DatasetError(f"infos/{name} has {len(item) if item.ndim else 0} rows but "
                                       f"observations has {n} in {origin}")
                infos[name] = list(item.shape[1:])
        f["infos"].visititems(visit)
        logp = f["infos/action_log_probs"][()] if "action_log_probs" in infos else None
        if logp is not None and logp.dtype.kind not in "biuf":
            notes.append(f"infos/action_log_probs not used: it holds {logp.dtype} values, not numbers")
        elif logp is not None:
            p = np.exp(_one_per_row(logp, "infos/action_log_probs", origin).astype(np.float64))
            p = p.astype(np.float32)
            upper = 1.0 if isinstance(space, Discrete) else np.inf
            if np.all(np.isfinite(p) & (p > 0) & (p <= upper)):
                probs = p
                notes.append("behavior_probs = exp(infos/action_log_probs)")
            else:
                notes.append("infos/action_log_probs not used: exp() of it is not a usable probability")
    meta = {}
    if isinstance(f.get("metadata"), h5py.Group):
        for key, item in f["metadata"].items():
            if isinstance(item, h5py.Dataset) and item.ndim == 0:
                v = item[()]
                v = v.decode() if isinstance(v, bytes) else v.item() if hasattr(v, "item") else v
                meta[key] = v

    # Episodes end at terminals and timeouts; rows after the last end form an unfinished one.
    ends = np.flatnonzero(terminals | timeouts)
    if len(ends) == 0 or ends[-1] != n - 1:
        ends = np.append(ends, n - 1)
    starts = np.concatenate([[0], ends[:-1] + 1])
    keep = np.ones(n, dtype=bool)
    final_obs = obs[ends] if nxt is None else nxt[ends]
    if nxt is None:
        # without next_observations, a row that is not terminal and ends its episode (a timeout,
        # or the file's end) has no logged successor: it is the episode's final observation
        no_next = ~terminals[ends]
        keep[ends[no_next]] = False
        lengths = ends - starts + 1 - no_next
        dropped = lengths == 0
        if dropped.any():
            notes.append(f"{int(dropped.sum())} episodes of a single timeout row are left out")
        cut = no_next & timeouts[ends] & ~dropped
        timeouts = np.zeros(n, dtype=bool)
        timeouts[ends[cut] - 1] = True
        final_obs = final_obs[~dropped]
        starts_kept = np.concatenate([[0], np.cumsum(lengths[~dropped])[:-1]])
    else:
        starts_kept = starts

    return dict(
        observations=obs[keep].astype(np.float32),
        actions=actions[keep],
        rewards=rewards[keep].astype(np.float32),
        terminals=terminals[keep],
        timeouts=timeouts[keep],
        episode_starts=starts_kept.astype(np.int64),
        final_observations=np.ascontiguousarray(final_obs, dtype=np.float32),
        action_space=space,
        behavior_probs=None if probs is None else probs[keep],
        metadata={"source": "d4rl", **({"d4rl": meta} if meta else {}),
                  **({"d4rl_infos": infos} if infos else {}),
                  "next_observations": nxt is not None, "notes": notes},
        origin=origin,
    )
