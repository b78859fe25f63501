"""Minari datasets: read one (by id under MINARI_DATASETS_PATH, or by folder) into a Dataset,
and write a Dataset as one, through Minari's own storage classes.

Minari keeps each episode's observations with one row more than its steps (the last is what
followed the last step): that row is tether's final observation. terminations are terminals,
truncations timeouts; an episode that ends with neither was cut when recording stopped, and is
read as a timeout unless it is the last one (then it stays unfinished, as tether writes it).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np

from tether.atomic import remove_stale_temporaries, temporary_of
from tether.data.dataset import Dataset
from tether.data.formats.checks import flags, numeric
from tether.data.formats.header import header_json
from tether.data.spaces import Box, Discrete, space_from_gymnasium
from tether.errors import DatasetError
from tether.extras import require
from tether.progress import Progress

_ID = re.compile(r"^[\w.-]+(/[\w.-]+){0,2}$")
_VERSIONED_ID = re.compile(r"^[\w.-]+(/[\w.-]+){0,2}-v\d+$")


def _minari(feature: str):
    """minari, and h5py for the HDF5 storage Minari datasets use by default (both in the extra)."""
    require("h5py", extra="minari", feature=feature)
    return require("minari", extra="minari", feature=feature)


def datasets_root() -> Path:
    """Where Minari keeps local datasets: $MINARI_DATASETS_PATH, else ~/.minari/datasets."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root) if root else Path.home() / ".minari" / "datasets"


def data_folder(ref: str | os.PathLike) -> Path:
    """The folder holding metadata.json of a Minari dataset given by folder or by id."""
    p = Path(ref)
    if p.is_dir():
        for candidate in (p, p / "data"):
            if (candidate / "metadata.json").is_file():
                return candidate
        raise DatasetError(f"{p} is a folder but not a Minari dataset: no metadata.json in it "
                           f"or in {p / 'data'}")
    if not _ID.match(str(ref)):
        raise DatasetError(f"no such Minari dataset folder: {ref}")
    folder = datasets_root() / str(ref) / "data"
    if not (folder / "metadata.json").is_file():
        raise DatasetError(f"no Minari dataset {str(ref)!r} in {datasets_root()} (set "
                           f"MINARI_DATASETS_PATH, or give the dataset's folder)")
    return folder


# ---------------------------------------------------------------------- reading


def read_minari(ref: str | os.PathLike) -> Dataset:
    """A local Minari dataset, by id or folder, as a validated Dataset."""
    import gymnasium as gym

    minari = _minari("reading Minari datasets (tether dataset import-minari)")

    folder = data_folder(ref)
    origin = f"Minari dataset {ref}"
    try:
        md = minari.MinariDataset(folder)
        with Progress(f"import-minari {ref}", md.total_episodes, unit="episodes") as advance:
            episodes = []
            for ep in md.iterate_episodes():
                episodes.append(ep)
                advance(1)
    except (ValueError, KeyError, OSError, AssertionError) as e:
        raise DatasetError(f"{origin} cannot be read by Minari: {' '.join(str(e).split()) or type(e).__name__}") from None
    if not episodes:
        raise DatasetError(f"the dataset is empty (0 episodes) in {origin}")
    obs_space, act_space = md.observation_space, md.action_space
    try:
        space = space_from_gymnasium(act_space)
    except ValueError as e:
        raise DatasetError(f"{origin}: {e}") from None
    if not isinstance(obs_space, gym.spaces.Box | gym.spaces.Discrete):
        raise DatasetError(f"{origin} has a {type(obs_space).__name__} observation space; tether "
                           f"reads Box and Discrete observations only")
    start = int(getattr(act_space, "start", 0))

    def flat(o, field):
        o = numeric(o, field, origin)
        if isinstance(obs_space, gym.spaces.Discrete):
            o = _integers(o.reshape(-1), int(obs_space.start), int(obs_space.n), field, origin)
            return np.eye(int(obs_space.n), dtype=np.float32)[o]
        return o.reshape(len(o), -1)

    obs, final, acts, rews, terms, touts, probs, starts = [], [], [], [], [], [], [], []
    row, notes, cut = 0, [], 0
    for k, ep in enumerate(episodes):
        o = flat(ep.observations, f"observations of episode {ep.id}")
        t = len(numeric(ep.rewards, f"rewards of episode {ep.id}", origin))
        if len(o) != t + 1:
            raise DatasetError(f"episode {ep.id} has {len(o)} observations for {t} steps (Minari "
                               f"stores one more) in {origin}")

        def per_step(a, name, one=True, ep=ep, t=t):
            return _per_step(a, f"{name} of episode {ep.id}", t, origin, one)

        starts.append(row)
        row += t
        obs.append(o[:-1])
        final.append(o[-1:])
        if isinstance(space, Discrete):
            acts.append(_integers(per_step(ep.actions, "actions"), start, space.n,
                                  f"actions of episode {ep.id}", origin))
        else:
            acts.append(per_step(ep.actions, "actions", one=False))
        rews.append(per_step(ep.rewards, "rewards"))
        term = flags(per_step(ep.terminations, "terminations"), f"terminations of episode {ep.id}", origin)
        trunc = flags(per_step(ep.truncations, "truncations"), f"truncations of episode {ep.id}", origin)
        trunc = trunc.copy()
        if not (term[-1] or trunc[-1]) and k < len(episodes) - 1:
            trunc[-1] = True
            cut += 1
        terms.append(term)
        touts.append(trunc)
        info = ep.infos or {}
        probs.append(per_step(info["behavior_prob"], "infos/behavior_prob") if "behavior_prob" in info else None)
    if cut:
        notes.append(f"{cut} episodes end with neither termination nor truncation: read as "
                     f"timeouts (recording stopped)")

    raw = md.storage.metadata
    meta = {"source": "minari", "minari": _minari_meta(raw)}
    if md.env_spec is not None:
        meta["env_id"] = md.env_spec.id
    if "tether" in raw and isinstance(raw["tether"], dict):  # written by write_minari below
        meta = {**raw["tether"]}
    if notes:
        meta["notes"] = notes
    ds = Dataset(
        observations=np.concatenate(obs).astype(np.float32),
        actions=np.concatenate(acts).astype(np.int64 if isinstance(space, Discrete) else np.float32),
        rewards=np.concatenate(rews).astype(np.float32),
        terminals=np.concatenate(terms),
        timeouts=np.concatenate(touts),
        episode_starts=np.asarray(starts, dtype=np.int64),
        final_observations=np.concatenate(final).astype(np.float32),
        action_space=space,
        behavior_probs=None if any(p is None for p in probs) else np.concatenate(probs).astype(np.float32),
        metadata=meta,
        origin=origin,
    )
    return ds.validate()


def _per_step(a, field: str, t: int, origin: str, one: bool) -> np.ndarray:
    """An episode's array, checked to hold numbers: one row (with `one`, one value) per step."""
    a = numeric(a, field, origin)
    if len(a) != t or one and a.size != t:
        raise DatasetError(f"{field} has shape {a.shape} for {t} steps in {origin}")
    return a.reshape(t) if one else a.reshape(t, -1)


def _integers(a: np.ndarray, start: int, n: int, field: str, origin: str) -> np.ndarray:
    """Values start..start+n-1 of a discrete space as indices 0..n-1 (a float 2.0 is 2; 2.5,
    or 7 of 3 values, is refused by row)."""
    a = a.astype(np.int64) if a.dtype.kind == "b" else a
    bad = (a < start) | (a >= start + n)
    if a.dtype.kind == "f":
        bad |= a != np.round(a)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise DatasetError(f"{field} is {a[r].item()!r} at row {r}, not one of the space's values "
                           f"{start}..{start + n - 1}, in {origin}")
    return (a - start).astype(np.int64)


def _minari_meta(raw: dict) -> dict:
    keep = ("dataset_id", "algorithm_name", "author", "author_email", "code_permalink",
            "description", "minari_version", "total_episodes", "total_steps")
    out = {}
    for k in keep:
        if k in raw:
            v = raw[k]
            out[k] = sorted(v) if isinstance(v, set) else v
    return json.loads(json.dumps(out, default=str))


# ---------------------------------------------------------------------- writing


def write_minari(ds: Dataset, out: str | os.PathLike | None = None, dataset_id: str | None = None,
                 data_format: str = "hdf5") -> Path:
    """Write ds as a Minari dataset folder (OUT/data/...); by id under MINARI_DATASETS_PATH when
    out is None. Atomic: built beside the destination and renamed into place."""
    import gymnasium as gym

    feature = "writing Minari datasets (tether dataset export-minari)"
    minari = _minari(feature)
    EpisodeBuffer = require("minari.data_collector.episode_buffer", extra="minari",
                            feature=feature).EpisodeBuffer
    MinariStorage = require("minari.dataset.minari_storage", extra="minari",
                            feature=feature).MinariStorage

    ds.validate()
    if out is None and dataset_id is None:
        raise DatasetError("give the Minari dataset's folder or its id")
    if dataset_id is not None and not _VERSIONED_ID.match(dataset_id):
        raise DatasetError(f"{dataset_id!r} is not a Minari dataset id: "
                           f"[namespace/]name-vN, e.g. tether/cartpole-v0")
    # absolute: Minari joins a relative data path onto itself
    dest = (Path(out) if out is not None else datasets_root() / dataset_id).absolute()
    dataset_id = dataset_id or (dest.name if re.search(r"-v\d+$", dest.name) else f"{dest.name}-v0")
    if dest.exists():
        raise DatasetError(f"{dest} already exists; Minari datasets are never overwritten")
    dest.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(dest.parent, dest.name)  # what killed writes of dest left
    tmp = temporary_of(dest)
    shutil.rmtree(tmp, ignore_errors=True)

    obs_space = gym.spaces.Box(-np.inf, np.inf, shape=(ds.obs_dim,), dtype=np.float32)
    if isinstance(ds.action_space, Discrete):
        act_space = gym.spaces.Discrete(ds.action_space.n)
    else:
        assert isinstance(ds.action_space, Box)
        act_space = gym.spaces.Box(np.array(ds.action_space.low, np.float32),
                                   np.array(ds.action_space.high, np.float32), dtype=np.float32)
    env_spec = None
    if ds.metadata.get("env_id"):
        try:
            env_spec = gym.spec(ds.metadata["env_id"])
        except gym.error.Error:
            env_spec = None  # an id this gymnasium does not know is kept in the metadata only
    try:
        tmp.mkdir()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            storage = MinariStorage.new(tmp / "data", observation_space=obs_space,
                                        action_space=act_space, env_spec=env_spec,
                                        data_format=data_format, jpeg_encoding=False)
        storage.update_metadata({
            "dataset_id": dataset_id,
            "minari_version": minari.__version__,
            "algorithm_name": str(ds.metadata.get("algorithm", ds.metadata.get("source", "tether"))),
            "description": str(ds.metadata.get("description", f"written by tether from {ds.origin}")),
            "tether": json.loads(header_json(ds))["metadata"],
        })
        with Progress(f"export-minari {dest.name}", ds.num_steps) as advance:
            storage.update_episodes(_buffers(ds, EpisodeBuffer, advance))
        if out is None:  # Minari lists a namespaced id only under a namespace it knows
            parse_dataset_id = require("minari.dataset.minari_dataset", extra="minari",
                                       feature=feature).parse_dataset_id
            ns = require("minari.namespace", extra="minari", feature=feature)

            namespace = parse_dataset_id(dataset_id)[0]
            if namespace is not None and namespace not in ns.list_local_namespaces():
                ns.create_namespace(namespace)
        os.rename(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def _buffers(ds: Dataset, EpisodeBuffer, advance):
    for k, (s, e) in enumerate(zip(ds.episode_starts, ds.episode_ends, strict=True)):
        infos = {} if ds.behavior_probs is None else {"behavior_prob": ds.behavior_probs[s:e]}
        advance(int(e - s))  # Minari writes each episode as it is drawn from here
        yield EpisodeBuffer(
            id=k,
            observations=np.concatenate([ds.observations[s:e], ds.final_observations[k:k + 1]]),
            actions=ds.actions[s:e],
            rewards=ds.rewards[s:e],
            terminations=ds.terminals[s:e],
            truncations=ds.timeouts[s:e],
            infos=infos,
        )
