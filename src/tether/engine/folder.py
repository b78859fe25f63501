"""The run folder: the one reader and writer of a run's files on disk.

    RUN/config.json        the run record (engine.record.RunConfig)
    RUN/metrics.jsonl      one line per seed per chunk
    RUN/diagnostics.json   the value bound, the probe and the divergence alarm
    RUN/checkpoints/       step_NNNNNNNNNN.msgpack, the newest KEEP_CHECKPOINTS
    RUN/params.msgpack     the final state, written when the run ends
    RUN/evaluation.json    rollout returns (`tether evaluate`), read by the report
    RUN/.lock              the writer's lock (an OS lock, gone with its process) and its PID
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from tether.atomic import atomic_write, remove_stale_temporaries
from tether.engine.record import RunConfig
from tether.errors import ConfigError, notice

try:
    import fcntl
except ImportError:  # not POSIX (Windows): run folders are not locked there
    fcntl = None

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
PARAMS_FILE = "params.msgpack"
DIAGNOSTICS_FILE = "diagnostics.json"
EVALUATION_FILE = "evaluation.json"
CHECKPOINT_DIR = "checkpoints"
LOCK_FILE = ".lock"
KEEP_CHECKPOINTS = 2
_CHECKPOINT = re.compile(r"step_\d{10,}\.msgpack")  # as write_checkpoint names them


class RunFolder:
    """A run folder at `path`, which may not exist yet (a run about to start)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock_fd: int | None = None  # while this object holds the folder's lock
        self._existed = True  # whether the folder was there before this object locked it

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    # ------------------------------------------------------------------ the writer's lock

    @contextlib.contextmanager
    def lock(self) -> Iterator[RunFolder]:
        """Hold the folder's exclusive writer lock for the block (creating the folder if need be);
        a folder another process holds is a ConfigError naming that process's PID. The lock is
        flock(2) on RUN/.lock, so the OS releases it when its holder dies, even by SIGKILL. Every
        writing method below takes it for its own call unless this object holds it already."""
        if self._lock_fd is not None or fcntl is None:
            yield self
            return
        try:
            self._existed = self.path.is_dir()
            self.path.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise ConfigError(f"cannot use {self.path} as a run folder: {e.strerror or e}") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise ConfigError(f"{self.path} is being written by another process "
                                  f"({_holder(fd, self.path / LOCK_FILE)}); wait for it to end, "
                                  f"or choose another run folder") from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            self._lock_fd = fd
            yield self
        finally:
            self._lock_fd = None
            os.close(fd)  # releases the lock; the file stays, so every writer locks one inode

    def writer(self) -> int | None:
        """The PID of the process writing this folder now (holding its lock; -1 when its PID is
        not written yet), else None."""
        if fcntl is None or self._lock_fd is not None:
            return None if self._lock_fd is None else os.getpid()
        try:
            fd = os.open(self.path / LOCK_FILE, os.O_RDONLY)
        except OSError:
            return None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = os.pread(fd, 32, 0).decode(errors="replace").strip()
                return int(pid) if pid.isdigit() else -1
            return None
        finally:
            os.close(fd)

    # ------------------------------------------------------------------ the record

    @property
    def config_path(self) -> Path:
        return self.path / CONFIG_FILE

    def exists(self) -> bool:
        return self.config_path.is_file()

    def require(self) -> RunFolder:
        """Self, or a ConfigError saying why this is not a run folder."""
        if not self.path.is_dir():
            raise ConfigError(f"{self.path} is not a run folder (no such folder)")
        if not self.exists():
            raise ConfigError(f"{self.path} is not a run folder (no {CONFIG_FILE})")
        return self

    def record_dict(self) -> dict:
        """config.json as written, checked to be a run record's table."""
        record = read_json(self.require().config_path)
        if not isinstance(record, dict) or "algo" not in record or "settings" not in record:
            raise ConfigError(f"{self.config_path} is not a tether run config (no algo or settings)")
        return record

    def record(self) -> RunConfig:
        return RunConfig.from_dict(self.record_dict(), str(self.config_path))

    def write_record(self, record: RunConfig) -> None:
        with self.lock():
            atomic_write(self.config_path, json.dumps(record.to_dict(), indent=2).encode())

    # ------------------------------------------------------------------ metrics and reports

    def metrics(self) -> list[dict]:
        """The metric lines; a torn last line (a crash mid-write) is dropped, a damaged line with
        lines after it is a ConfigError naming the file and the line."""
        f = self.path / METRICS_FILE
        if not f.is_file():
            return []
        try:
            raw = f.read_bytes().decode()
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(f"{f} is not a readable metrics file ({e})") from None
        text = raw.splitlines()
        lines = []
        for i, line in enumerate(text):
            try:
                m = json.loads(line)
            except json.JSONDecodeError:
                if i == len(text) - 1 and not raw.endswith("\n"):
                    break  # torn: the write of the last line was cut
                raise ConfigError(f"{f} is damaged: line {i + 1} is not JSON ({line[:40]!r})") from None
            if not (isinstance(m, dict) and all(isinstance(m.get(k), int) and not isinstance(m.get(k), bool)
                                                for k in ("step", "seed"))):
                raise ConfigError(f"{f} is damaged: line {i + 1} is not a metrics line (an object "
                                  f"with a step and a seed), got {line[:40]!r}")
            lines.append(m)
        return lines

    def has_metrics_file(self) -> bool:
        return (self.path / METRICS_FILE).is_file()

    def write_metrics(self, lines: list[dict]) -> None:
        with self.lock():
            atomic_write(self.path / METRICS_FILE, "".join(json.dumps(m) + "\n" for m in lines).encode())

    def append_metrics(self, lines: list[dict]) -> None:
        with self.lock(), open(self.path / METRICS_FILE, "a") as f:
            f.write("".join(json.dumps(m) + "\n" for m in lines))

    def diagnostics(self) -> dict | None:
        f = self.path / DIAGNOSTICS_FILE
        if not f.is_file():
            return None
        d = read_json(f, "diagnostics file", table=True)
        _shaped(f, "diagnostics file", isinstance(d.get("bound"), list) and len(d["bound"]) == 2
                and all(_number(x) for x in d["bound"]) and isinstance(d.get("alarm"), dict)
                and isinstance(d.get("rule"), str), "a value bound, an alarm and its rule")
        return d

    def write_diagnostics(self, report: dict) -> None:
        with self.lock():
            atomic_write(self.path / DIAGNOSTICS_FILE, json.dumps(report, indent=2).encode())

    def evaluation(self) -> dict | None:
        f = self.path / EVALUATION_FILE
        if not f.is_file():
            return None
        d = read_json(f, "evaluation file", table=True)
        seeds = d.get("seeds")
        _shaped(f, "evaluation file", isinstance(d.get("env_id"), str) and isinstance(seeds, list) and seeds
                and all(isinstance(x, dict) and _number(x.get("mean")) for x in seeds),
                "an env_id and each seed's mean return")
        return d

    def write_evaluation(self, data: bytes) -> None:
        with self.lock():
            atomic_write(self.path / EVALUATION_FILE, data)

    # ------------------------------------------------------------------ parameters

    def has_params(self) -> bool:
        return (self.path / PARAMS_FILE).is_file()

    def checkpoints(self) -> list[Path]:
        """The checkpoint files, oldest first; a file of any other name there is not one."""
        return sorted(p for p in (self.path / CHECKPOINT_DIR).glob("step_*.msgpack")
                      if _CHECKPOINT.fullmatch(p.name))

    def latest_checkpoint(self) -> Path | None:
        found = self.checkpoints()
        return found[-1] if found else None

    def latest_checkpoint_step(self) -> int | None:
        ckpt = self.latest_checkpoint()
        return None if ckpt is None else int(ckpt.stem.split("_")[1])

    def newest_state(self, template, params: bool = True):
        """(step, carry, file) of the newest state that reads: params.msgpack (with `params`,
        when the run ended), else the checkpoints, newest first. A damaged file is skipped, with
        a warning on stderr naming it and the step used instead; None when there is no state at
        all; when none reads, the newest one's ConfigError."""
        found = [self.path / PARAMS_FILE] if params and self.has_params() else []
        found += reversed(self.checkpoints())
        skipped = []
        for path in found:
            try:
                step, carry = read_state(path, template)
            except ConfigError as e:
                skipped.append(e)
                continue
            for e in skipped:
                notice(f"warning: {e}; using {path} (step {step}) instead")
            return step, carry, path
        if skipped:
            raise skipped[0]
        return None

    def write_checkpoint(self, step: int, carry) -> Path:
        """Write the checkpoint of `step` (keeping the newest KEEP_CHECKPOINTS); its path."""
        with self.lock():
            folder = self.path / CHECKPOINT_DIR
            folder.mkdir(exist_ok=True)
            path = folder / f"step_{step:010d}.msgpack"
            atomic_write(path, serialize(step, carry))
            for old in self.checkpoints()[:-KEEP_CHECKPOINTS]:
                old.unlink()
            return path

    def clear_checkpoints_after(self, step: int) -> None:
        with self.lock():
            for ckpt in self.checkpoints():
                if int(ckpt.stem.split("_")[1]) > step:
                    ckpt.unlink()

    def write_params(self, step: int, carry) -> None:
        with self.lock():
            atomic_write(self.path / PARAMS_FILE, serialize(step, carry))

    # ------------------------------------------------------------------ a run's start

    def discard(self) -> None:
        """Remove the run this folder holds (its own files only), and the folder where nothing else
        is in it: what a run stopped or refused before its end wrote, so nothing half-written stays.
        The caller no longer holds the lock."""
        for name in (CONFIG_FILE, METRICS_FILE, PARAMS_FILE, DIAGNOSTICS_FILE, EVALUATION_FILE, LOCK_FILE):
            (self.path / name).unlink(missing_ok=True)
        shutil.rmtree(self.path / CHECKPOINT_DIR, ignore_errors=True)
        with contextlib.suppress(OSError):
            self.path.rmdir()

    def start(self, record: RunConfig, carry, resume: bool):
        """Open the folder for training: (steps done, carry, metric lines so far). A fresh start
        owns the folder; a resume must match the record and continues from the newest readable
        checkpoint, and says so on stderr (or that there is nothing to resume, and starts fresh).
        The caller holds the folder's lock (`with folder.lock():`) for the whole run."""
        new = record.to_dict()
        with self.lock():
            if self.exists() and not resume:
                raise ConfigError(f"{self.path} already holds a run; pass --resume to continue it, or "
                                  "choose another --out")
            for name in (CHECKPOINT_DIR, CONFIG_FILE, METRICS_FILE):  # ours to write: of the right kind
                where = self.path / name
                if where.exists() and where.is_dir() != (name == CHECKPOINT_DIR):
                    kind = "a folder" if name == CHECKPOINT_DIR else "a file"
                    raise ConfigError(f"{where} must be {kind}; the run folder {self.path} is damaged")
            for where in (self.path, self.path / CHECKPOINT_DIR):  # what killed writes left
                remove_stale_temporaries(where)
            if resume and self.exists():
                resumed = self._resume(record, new, carry)
                if resumed is not None:
                    return resumed
                notice(f"nothing to resume in {self.path} (no checkpoint yet), starting fresh")
            elif resume:
                why = "no run there" if self._existed and self.path.is_dir() else "no such folder"
                notice(f"nothing to resume in {self.path} ({why}), starting fresh")
            self.path.mkdir(parents=True, exist_ok=True)
            (self.path / CHECKPOINT_DIR).mkdir(exist_ok=True)
            for stale in self.checkpoints():
                stale.unlink()
            for stale in (PARAMS_FILE, METRICS_FILE, DIAGNOSTICS_FILE, EVALUATION_FILE):
                (self.path / stale).unlink(missing_ok=True)
            self.write_record(record)
            self.write_metrics([])
            return 0, carry, []

    def _resume(self, record: RunConfig, new: dict, carry):
        saved = read_json(self.config_path)
        for key in ("algo", "algo_config", "spec"):
            if saved.get(key) != json.loads(json.dumps(new[key])):
                raise ConfigError(f"cannot resume {self.path}: its {key} differs from this command's")
        fixed = {k: v for k, v in new["settings"].items() if k != "steps"}
        if {k: saved.get("settings", {}).get(k) for k in fixed} != fixed:
            raise ConfigError(f"cannot resume {self.path}: its engine settings differ from this command's")
        if (saved.get("dataset") or {}).get("sha256") != new["dataset"]["sha256"]:
            raise ConfigError(f"cannot resume {self.path}: it was trained on a different dataset")
        if (saved.get("dataset") or {}).get("stream") != new["dataset"].get("stream"):
            raise ConfigError(f"cannot resume {self.path}: it streamed its dataset with another window "
                              f"or block (config.json's dataset.stream)")
        found = self.newest_state(carry, params=False)
        if found is None:
            return None
        done, carry, _ = found
        steps = record.settings.steps
        if done > steps:
            raise ConfigError(f"cannot resume {self.path}: it already ran {done} steps, more than --steps")
        self.clear_checkpoints_after(done)  # damaged ones, skipped above
        metrics = [m for m in self.metrics() if m["step"] <= done]
        self.write_metrics(metrics)
        if done < steps:  # the final state and its returns are about to change
            for stale in (PARAMS_FILE, EVALUATION_FILE):
                (self.path / stale).unlink(missing_ok=True)
        self.write_record(record)
        notice(f"resuming {self.path} at step {done} of {steps}")
        return done, carry, metrics


def serialize(step: int, carry) -> bytes:
    host = jax.tree.map(np.asarray, carry)
    return flax.serialization.msgpack_serialize({"step": step, "carry": flax.serialization.to_state_dict(host)})


def read_state(path: Path, template):
    """(step, carry) from a checkpoint; `template` is a carry of the right structure."""
    try:
        raw = flax.serialization.msgpack_restore(Path(path).read_bytes())
        restored = flax.serialization.from_state_dict(template, raw["carry"])
        shapes = [np.shape(x) for x in jax.tree.leaves(restored)]
        if shapes != [np.shape(x) for x in jax.tree.leaves(template)]:
            raise ValueError("its arrays have other shapes than this run's networks")
        return int(raw["step"]), jax.tree.map(jnp.asarray, restored)
    except Exception as e:  # msgpack, flax and numpy each raise their own kinds
        raise ConfigError(f"{path} is damaged or belongs to another run ({type(e).__name__}: {e})") from None


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _shaped(path: Path, what: str, ok: bool, needs: str) -> None:
    if not ok:
        raise ConfigError(f"{path} is not a readable {what} (it lacks {needs})")


def _holder(fd: int, lock_file: Path) -> str:
    """'PID N' of the process holding the lock whose file is open as `fd`, for the refusal."""
    pid = os.pread(fd, 32, 0).decode(errors="replace").strip()
    return f"PID {pid}" if pid.isdigit() else f"PID unknown: {lock_file} names none yet"


def read_json(path: Path, what: str = "tether run config", table: bool = False):
    """A run folder's JSON file (with `table`, it must hold an object); unreadable or damaged → a
    ConfigError naming the file."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path} is not a readable {what} ({e})") from None
    if table and not isinstance(data, dict):
        raise ConfigError(f"{path} is not a readable {what} (it holds a {type(data).__name__}, not an object)")
    return data
