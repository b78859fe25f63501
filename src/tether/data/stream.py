"""Datasets larger than memory: a folder of tether Parquet files, or one large file, read one row
group at a time through pyarrow's dataset API. Opening one validates and summarises it in one
bounded pass; training reads it as a shuffled stream of equal blocks of steps
(StreamedDataset.block), of which the engine keeps a window on the device (tether.engine.window).

The stream, exactly: every row group is cut into pieces of at most `block` rows; pass p of the data
visits every piece once, in the order of a permutation drawn from (seed, p); the passes follow one
another, and block j is the stream's rows [j·block, (j+1)·block), so blocks are equal, come from
one or two random places, and may join the end of one pass to the next. A row is
in exactly one block per pass, every block stays in the window for the same number of chunks, and
the window always holds the same number of rows: every row is sampled at the same rate, except
those in the first window of a run (they are resident for fewer chunks).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads

from tether.atomic import atomic_open
from tether.data.dataset import Dataset, metadata_gamma
from tether.data.formats.header import parse_header
from tether.data.formats.parquet import BATCH_ROWS, VECTOR, _numpy, check_type, unreadable
from tether.data.formats.parquet import write as write_parquet
from tether.data.spaces import Discrete
from tether.data.summary import Stats
from tether.domains import STREAM_BLOCK_ROWS, STREAM_WINDOW_ROWS, argument
from tether.errors import DatasetError

SAMPLE_STEPS = 200_000  # at most this many steps of whole episodes held for the monitors and the audit
# page checksums verified, as the in-memory reader does: a flipped byte is an error, not a number
CHECKED = pads.ParquetFileFormat(
    default_fragment_scan_options=pads.ParquetFragmentScanOptions(page_checksum_verification=True))


@dataclass(frozen=True)
class Group:
    """One row group of one file: the stream's unit of shuffling and reading."""

    file: int
    index: int  # the row group's number in its file
    first: int  # its first row among all the dataset's rows
    rows: int


def open_stream(path: str | os.PathLike, window: int = STREAM_WINDOW_ROWS,
                block: int = STREAM_BLOCK_ROWS) -> StreamedDataset:
    """A folder of tether Parquet files (each a log of whole episodes, read in name order), or one
    Parquet file, as a StreamedDataset: validated and summarised in one pass that holds one row
    group at a time. `window` (steps on the device, rounded up to whole blocks) and `block` (steps
    replaced after each chunk) are what training on it uses."""
    window, block = argument("stream_window", window), argument("stream_block", block)
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() == ".parquet" and p.is_file())
        if not files:
            raise DatasetError(f"{path} holds no .parquet files to stream")
    elif path.is_file():
        if path.suffix.lower() != ".parquet":
            raise DatasetError(f"{path.name} cannot be streamed: only Parquet (.parquet) files can")
        files = [path]
    else:
        raise DatasetError(f"no such file or folder: {path}")
    return StreamedDataset(path, files, window, block)


def write_parts(parts, folder: str | os.PathLike, row_group_rows: int = BATCH_ROWS) -> Path:
    """Write Datasets (any iterable, one at a time) as part-00000.parquet, part-00001.parquet, ... in
    `folder`, each atomically: the way to build a streamed dataset that never exists whole."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for i, ds in enumerate(parts):
        ds.validate()
        with atomic_open(folder / f"part-{i:05d}.parquet") as f:
            write_parquet(ds, f, row_group_rows)
    return folder


class StreamedDataset:
    """A dataset that is read, never held: its shape, statistics (Stats), episode lengths and
    returns, digest and action space are known from the pass that opened it; its rows are read a
    row group at a time (`block`, `sample`)."""

    streamed = True

    def __init__(self, path: Path, files: list[Path], window: int, block: int):
        self.path, self.files = path, files
        self.block_rows = block
        self.slots = -(-window // block)  # blocks in the window
        self.origin = path.name
        self._fragments = []
        for f in files:  # one dataset per file: an unreadable one is named
            try:
                fragment = next(iter(pads.dataset(str(f), format=CHECKED).get_fragments()))
                fragment.physical_schema  # noqa: B018 (reads the footer)
            except (pa.ArrowException, OSError, StopIteration) as e:
                raise unreadable(f.name, e) from None
            self._fragments.append(fragment)
        self._pieces: list[list] = []  # each file's row groups, as fragments
        self._names = [f.name for f in files]
        self._scan()
        self._cache: dict[int, dict] = {}
        self._orders: dict = {}
        self._sample: Dataset | None = None

    # ------------------------------------------------------------------ shape

    @property
    def num_steps(self) -> int:
        return self.stats.steps

    @property
    def num_episodes(self) -> int:
        return int(len(self.episode_lengths))

    @property
    def discrete(self) -> bool:
        return isinstance(self.action_space, Discrete)

    @property
    def episode_lengths(self) -> np.ndarray:
        return self.stats.episode_lengths

    @property
    def episode_returns(self) -> np.ndarray:
        return self.stats.episode_returns

    @property
    def window_rows(self) -> int:
        return self.slots * self.block_rows

    def describe_stream(self) -> dict:
        """How it is read, for the run record and `dataset info`."""
        return {"files": len(self.files), "row_groups": len(self.groups), "window": self.window_rows,
                "block": self.block_rows}

    # ------------------------------------------------------------------ the opening pass

    def _scan(self) -> None:
        self.groups: list[Group] = []
        successors: dict[int, tuple] = {}  # group → the next row's observation and action, where
        # its last row's episode goes on in the next row group
        ends: list[bool] = []  # each group's last row ends an episode
        digest = hashlib.sha256()
        row = episodes = 0
        for f, (file, fragment) in enumerate(zip(self.files, self._fragments, strict=True)):
            origin = self._names[f]
            space, metadata, has_probs = self._header(fragment, origin)
            if f == 0:
                self.action_space, self.metadata, self.has_behavior_probs = space, metadata, has_probs
                self.obs_dim = fragment.physical_schema.field("observation").type.list_size
                self.stats = Stats(space, self.obs_dim, observations=True)
                self._columns = ["episode", "step", "observation", "action", "reward", "terminal", "timeout",
                                 "final_observation"] + (["behavior_prob"] if has_probs else [])
            elif (space != self.action_space or has_probs != self.has_behavior_probs
                  or fragment.physical_schema.field("observation").type.list_size != self.obs_dim):
                raise DatasetError(f"{origin} does not match {self._names[0]} (action space, observation "
                                   f"size or behavior_prob column) in {self.origin}")
            elif metadata_gamma(metadata, origin) != metadata_gamma(self.metadata, self._names[0]):
                raise DatasetError(f"{origin} declares gamma {metadata.get('gamma')!r} but {self._names[0]} "
                                   f"declares {self.metadata.get('gamma')!r} in {self.origin}")
            with open(file, "rb") as fh:
                digest.update(origin.encode() + b"\0")
                digest.update(hashlib.file_digest(fh, "sha256").digest())
            pieces = fragment.split_by_row_group()
            self._pieces.append(pieces)
            prev = None  # (episode id, step, flagged, terminal) of the file's previous row
            file_row, file_episodes = 0, episodes
            filled = [g for g, piece in enumerate(pieces) if piece.row_groups[0].num_rows > 0]
            for g, piece in enumerate(pieces):
                cols = self._read(piece, origin, file_row)
                n = len(cols["reward"])
                if n == 0:
                    continue
                if prev is not None and not ends[-1]:
                    # copies: a view would keep the row group's Arrow buffers alive
                    successors[len(self.groups) - 1] = (cols["observation"][0].copy(), np.copy(cols["action"][0]))
                last_group = g == filled[-1]
                new, local_starts = self._check_order(cols, prev, origin, file_row, last_group)
                is_last = cols["terminal"] | cols["timeout"]
                if last_group:
                    is_last[-1] = True
                self._check_finals(cols, is_last, origin, file_row)
                first_ep = episodes - (0 if new[0] else 1) - file_episodes  # the file's number of row 0's
                self._check_values(cols, local_starts, is_last, space, origin, file_row, first_ep)
                ids = np.cumsum(new) + (episodes - 1)  # the dataset's episode number of each row
                self.stats.add(ids, cols["action"], cols["reward"], cols["terminal"], cols["timeout"],
                               cols.get("behavior_prob"), cols["observation"])
                episodes = int(ids[-1]) + 1
                self.groups.append(Group(f, g, row, n))
                ends.append(bool(is_last[-1]))
                prev = (int(cols["episode"][-1]), int(cols["step"][-1]), bool(is_last[-1]),
                        bool(cols["terminal"][-1]))
                row += n
                file_row += n
            if prev is None:
                raise DatasetError(f"{origin} has no rows in {self.origin}")
            pa.default_memory_pool().release_unused()
        self.stats.close()
        self.sha256 = digest.hexdigest()
        self.group_ends_episode = np.array(ends)
        self._successor_obs = np.zeros((len(self.groups), self.obs_dim), np.float32)
        shape = () if self.discrete else (self.action_space.dim,)
        self._successor_act = np.zeros((len(self.groups), *shape), np.int64 if self.discrete else np.float32)
        for g, (obs, act) in successors.items():
            self._successor_obs[g], self._successor_act[g] = obs, act
        self.group_starts = np.array([g.first for g in self.groups], np.int64)
        self.group_rows = np.array([g.rows for g in self.groups], np.int64)
        # the stream's unit of shuffling: a row group's rows cut into pieces of at most block_rows,
        # so that each block comes from one or two random places in the data, not one row group
        cuts = [(g, o, min(self.block_rows, rows - o)) for g, rows in enumerate(self.group_rows.tolist())
                for o in range(0, rows, self.block_rows)]
        self._piece_group, self._piece_start, self._piece_rows = (np.array(c, np.int64) for c in zip(*cuts, strict=True))

    def _header(self, fragment, origin: str):
        schema = fragment.physical_schema
        meta = schema.metadata or {}
        if b"tether" not in meta:
            raise DatasetError(f"{origin} is a Parquet file without tether metadata (schema key 'tether'); "
                               f"tether reads only Parquet files it wrote")
        space, metadata = parse_header(meta[b"tether"], origin)
        discrete = isinstance(space, Discrete)
        expected = {"episode": pa.int64(), "step": pa.int64(), "observation": VECTOR,
                    "action": pa.int64() if discrete else VECTOR, "reward": pa.float32(),
                    "terminal": pa.bool_(), "timeout": pa.bool_(), "final_observation": VECTOR}
        has_probs = "behavior_prob" in schema.names
        if has_probs:
            expected["behavior_prob"] = pa.float32()
        for name, kind in expected.items():
            if name not in schema.names:
                raise DatasetError(f"{origin} has no column {name!r}")
            check_type(name, schema.field(name).type, kind, origin)
        sizes = schema.field("observation").type.list_size, schema.field("final_observation").type.list_size
        if sizes[0] != sizes[1]:
            raise DatasetError(f"column final_observation has {sizes[1]} values per row but observation has "
                               f"{sizes[0]} in {origin}")
        return space, metadata, has_probs

    def _read(self, piece, origin: str, first_row: int) -> dict:
        """One row group's columns as NumPy arrays; final_observation: its set rows only, with
        `final_set` the mask of them. A null anywhere else is an error naming the row."""
        try:
            table = piece.to_table(columns=self._columns, use_threads=False)
        except (pa.ArrowException, OSError) as e:
            raise unreadable(origin, e) from None
        out = {}
        for name in self._columns:
            arr = table.column(name).combine_chunks()
            valid = _numpy(arr.is_valid())
            if name == "final_observation":
                out["final_set"] = valid
            elif not valid.all():
                r = int(np.flatnonzero(~valid)[0])
                raise DatasetError(f"column {name} is null at row {first_row + r}, where it must be set, in {origin}")
            vector = pa.types.is_fixed_size_list(arr.type)
            values = _numpy(arr.flatten() if vector else arr)
            out[name] = values.reshape(-1, arr.type.list_size) if vector else values.copy()
        return out

    @staticmethod
    def _check_order(cols, prev, origin: str, row0: int, last_group: bool):
        """Rows stored episode by episode and step by step; an episode ends exactly where its
        last row is flagged terminal or timeout (the file's last episode may be unfinished).
        Returns which rows start an episode, and those rows' positions."""
        ep, step = cols["episode"], cols["step"]
        flagged = cols["terminal"] | cols["timeout"]
        prev_ep = np.concatenate([[prev[0]], ep[:-1]]) if prev else np.concatenate([[ep[0] - 1], ep[:-1]])
        prev_flag = np.concatenate([[prev[2]], flagged[:-1]]) if prev else np.concatenate([[True], flagged[:-1]])
        prev_step = np.concatenate([[prev[1]], step[:-1]]) if prev else np.concatenate([[-1], step[:-1]])
        down = np.flatnonzero(ep < prev_ep)
        if len(down):
            r = int(down[0])
            raise DatasetError(f"column episode decreases at row {row0 + r} ({int(prev_ep[r])} then "
                               f"{int(ep[r])}); rows must be stored episode by episode in {origin}")
        new = ep != prev_ep
        for r in np.flatnonzero(new != prev_flag)[:1]:
            r = int(r)
            if new[r]:
                raise DatasetError(f"episode {int(prev_ep[r])} ends at row {row0 + r - 1} with neither terminal "
                                   f"nor timeout set, and it is not the last episode of the log in {origin}")
            name = "terminals" if (cols["terminal"][r - 1] if r else prev[3]) else "timeouts"
            raise DatasetError(f"{name}[{row0 + r - 1}] is set but episode {int(ep[r])} continues to row "
                               f"{row0 + r} in {origin}")
        expected = np.where(new, 0, prev_step + 1)
        wrong = np.flatnonzero(step != expected)
        if len(wrong):
            r = int(wrong[0])
            raise DatasetError(f"column step is {int(step[r])} at row {row0 + r}, expected {int(expected[r])}; "
                               f"rows must be stored in step order in {origin}")
        return new, np.flatnonzero(new | (np.arange(len(ep)) == 0))

    @staticmethod
    def _check_finals(cols, is_last, origin: str, row0: int) -> None:
        wrong = np.flatnonzero(cols["final_set"] != is_last)
        if len(wrong):
            r = int(wrong[0])
            state, must = ("set", "null") if cols["final_set"][r] else ("null", "set")
            raise DatasetError(f"column final_observation is {state} at row {row0 + r}, where it must be "
                               f"{must}, in {origin}")

    @staticmethod
    def _check_values(cols, starts, is_last, space, origin: str, row0: int, ep0: int) -> None:
        """Dataset.validate on the row group, numbered as in its file: finite values, actions in
        the space, probabilities in range."""
        finals = cols["final_observation"]
        if not is_last[-1]:  # an episode the next row group goes on with: any finite row stands in
            finals = np.concatenate([finals, cols["observation"][-1:]])
        Dataset(cols["observation"], cols["action"], cols["reward"], cols["terminal"], cols["timeout"],
                (starts - starts[0]).astype(np.int64), finals, space, cols.get("behavior_prob"),
                origin=origin).validate(first_row=row0, first_episode=ep0)

    # ------------------------------------------------------------------ reading rows

    def _group(self, g: int) -> dict:
        """Row group g with each row's next observation and next action written out: the
        window holds both (it is a small part of the data; the in-memory path indexes instead)."""
        if g in self._cache:
            return self._cache[g]
        group = self.groups[g]
        cols = self._read(self._pieces[group.file][group.index], self._names[group.file], 0)
        n = group.rows
        last = cols["terminal"] | cols["timeout"]
        last[-1] |= bool(self.group_ends_episode[g])
        obs, act = cols["observation"], cols["action"]
        nxt = np.empty_like(obs)
        nxt[:-1] = obs[1:]
        nxt[last] = cols["final_observation"]
        nxt_act = np.empty_like(act)
        nxt_act[:-1] = act[1:]
        nxt_act[last] = act[last]  # no action follows an episode's end: has_next_action 0 there
        if not last[-1]:
            nxt[-1], nxt_act[-1] = self._successor_obs[g], self._successor_act[g]
        out = {"observations": obs, "next_observations": nxt,
               "actions": act.astype(np.int32) if self.discrete else act, "next_actions":
               nxt_act.astype(np.int32) if self.discrete else nxt_act, "rewards": cols["reward"],
               "terminals": cols["terminal"].astype(np.float32), "has_next_action": (~last).astype(np.float32),
               "rows": np.arange(group.first, group.first + n, dtype=np.int64)}
        # one at a time: a block reads one piece, then the next, and the block after it goes on in
        # the last one (a piece is visited once per pass)
        self._cache.clear()
        self._cache[g] = out
        pa.default_memory_pool().release_unused()
        return out

    def _order(self, seed: int, p: int) -> tuple[np.ndarray, np.ndarray]:
        """Pass p's pieces in order, and where each starts in the pass."""
        key = (seed, p)
        if key not in self._orders:
            order = np.random.default_rng([seed, p, 0x57AE]).permutation(len(self._piece_rows))
            self._orders = {k: v for k, v in self._orders.items() if k[1] >= p - 1}
            self._orders[key] = order, np.concatenate([[0], np.cumsum(self._piece_rows[order])[:-1]])
        return self._orders[key]

    def block(self, j: int, seed: int) -> dict:
        """Block j of the stream drawn from `seed`: block_rows steps, each with its observation,
        next observation, action, next action, reward, terminal and has_next_action as the
        engine's batches hold them, and `rows`, its row among all the dataset's rows."""
        n, size = self.num_steps, self.block_rows
        parts, s, end = [], j * size, (j + 1) * size
        while s < end:
            p, offset = divmod(s, n)
            order, starts = self._order(seed, p)
            k = int(np.searchsorted(starts, offset, side="right")) - 1
            piece = int(order[k])
            within = offset - int(starts[k])
            take = min(end - s, int(self._piece_rows[piece]) - within)
            first = int(self._piece_start[piece]) + within
            group = self._group(int(self._piece_group[piece]))
            parts.append({key: v[first:first + take] for key, v in group.items()})
            s += take
        return {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}

    def sample(self, max_steps: int = SAMPLE_STEPS) -> Dataset:
        """Whole episodes spread evenly over the log, at most max_steps of them (at least one), as a
        Dataset in memory: where the diagnostics' probe and the audit's neighbours are measured."""
        if self._sample is not None:
            return self._sample
        lengths = self.episode_lengths
        count = int(np.clip(max_steps // max(1, int(np.ceil(lengths.mean()))), 1, len(lengths)))
        chosen = np.unique(np.linspace(0, len(lengths) - 1, count).round().astype(np.int64))
        while len(chosen) > 1 and lengths[chosen].sum() > max_steps:
            chosen = chosen[::2]
        firsts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        kept = np.minimum(lengths[chosen], max_steps)  # one episode longer than that is cut
        cut = bool(kept.sum() < lengths[chosen].sum())
        wanted = np.concatenate([np.arange(firsts[e], firsts[e] + k) for e, k in zip(chosen, kept, strict=True)])
        if cut:  # the row after the cut is the cut episode's final observation
            wanted = np.append(wanted, wanted[-1] + 1)
        pieces: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "term", "tout", "prob", "final")}
        for g in np.unique(np.searchsorted(self.group_starts, wanted, side="right") - 1):
            group = self.groups[int(g)]
            inside = wanted[(wanted >= group.first) & (wanted < group.first + group.rows)] - group.first
            cols = self._read(self._pieces[group.file][group.index], self._names[group.file], 0)
            pieces["obs"].append(cols["observation"][inside])
            pieces["act"].append(cols["action"][inside])
            pieces["rew"].append(cols["reward"][inside])
            pieces["term"].append(cols["terminal"][inside])
            pieces["tout"].append(cols["timeout"][inside])
            if "behavior_prob" in cols:
                pieces["prob"].append(cols["behavior_prob"][inside])
            set_rows = np.flatnonzero(cols["final_set"])
            pieces["final"].append(cols["final_observation"][np.isin(set_rows, inside)])
        starts = np.concatenate([[0], np.cumsum(kept)[:-1]]).astype(np.int64)
        cols = {k: np.concatenate(v) for k, v in pieces.items() if v}
        finals = cols["final"]
        if cut:
            finals = cols["obs"][-1:]
            cols = {k: v[:-1] if k != "final" else v for k, v in cols.items()}
            cols["term"][-1] = False
        term, tout = cols["term"], cols["tout"]
        ends = starts + kept - 1
        tout[ends] |= ~(term[ends] | tout[ends])  # a file's unfinished last episode, or the cut
        self._sample = Dataset(
            cols["obs"], cols["act"], cols["rew"], term, tout, starts, finals, self.action_space,
            cols.get("prob"), dict(self.metadata),
            origin=f"{self.origin} (a sample of {len(chosen)} episodes)").validate()
        return self._sample
