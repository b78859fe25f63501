"""The run folder: the one reader and writer of a run's files on disk.

    RUN/config.json        the run record (engine.record.RunConfig)
    RUN/metrics.jsonl      one line per seed per chunk
    RUN/diagnostics.json   the value bound, the probe and the divergence alarm
    RUN/checkpoints/       step_NNNNNNNNNN.msgpack, the newest KEEP_CHECKPOINTS
    RUN/params.msgpack     the final state, written when the run ends
    RUN/evaluation.json    rollout returns (`tether evaluate`), read by the report
"""

from __future__ import annotations

import json
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from tether.atomic import atomic_write
from tether.engine.record import RunConfig
from tether.errors import ConfigError

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
PARAMS_FILE = "params.msgpack"
DIAGNOSTICS_FILE = "diagnostics.json"
EVALUATION_FILE = "evaluation.json"
CHECKPOINT_DIR = "checkpoints"
KEEP_CHECKPOINTS = 2


class RunFolder:
    """A run folder at `path`, which may not exist yet (a run about to start)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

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
        atomic_write(self.config_path, json.dumps(record.to_dict(), indent=2).encode())

    # ------------------------------------------------------------------ metrics and reports

    def metrics(self) -> list[dict]:
        """The metric lines; a torn last line (a crash mid-write) is dropped."""
        f = self.path / METRICS_FILE
        if not f.is_file():
            return []
        lines = []
        for raw in f.read_text().splitlines():
            try:
                lines.append(json.loads(raw))
            except json.JSONDecodeError:
                break
        return lines

    def has_metrics_file(self) -> bool:
        return (self.path / METRICS_FILE).is_file()

    def write_metrics(self, lines: list[dict]) -> None:
        atomic_write(self.path / METRICS_FILE, "".join(json.dumps(m) + "\n" for m in lines).encode())

    def append_metrics(self, lines: list[dict]) -> None:
        with open(self.path / METRICS_FILE, "a") as f:
            f.write("".join(json.dumps(m) + "\n" for m in lines))

    def diagnostics(self) -> dict | None:
        f = self.path / DIAGNOSTICS_FILE
        return read_json(f, "diagnostics file") if f.is_file() else None

    def write_diagnostics(self, report: dict) -> None:
        atomic_write(self.path / DIAGNOSTICS_FILE, json.dumps(report, indent=2).encode())

    def evaluation(self) -> dict | None:
        f = self.path / EVALUATION_FILE
        return read_json(f, "evaluation file") if f.is_file() else None

    def write_evaluation(self, data: bytes) -> None:
        atomic_write(self.path / EVALUATION_FILE, data)

    # ------------------------------------------------------------------ parameters

    def has_params(self) -> bool:
        return (self.path / PARAMS_FILE).is_file()

    def checkpoints(self) -> list[Path]:
        return sorted((self.path / CHECKPOINT_DIR).glob("step_*.msgpack"))

    def latest_checkpoint(self) -> Path | None:
        found = self.checkpoints()
        return found[-1] if found else None

    def latest_checkpoint_step(self) -> int | None:
        ckpt = self.latest_checkpoint()
        return None if ckpt is None else int(ckpt.stem.split("_")[1])

    def params_source(self) -> Path | None:
        """params.msgpack when the run ended, else its latest checkpoint, else None."""
        return self.path / PARAMS_FILE if self.has_params() else self.latest_checkpoint()

    def write_checkpoint(self, step: int, carry) -> None:
        folder = self.path / CHECKPOINT_DIR
        folder.mkdir(exist_ok=True)
        atomic_write(folder / f"step_{step:010d}.msgpack", serialize(step, carry))
        for old in self.checkpoints()[:-KEEP_CHECKPOINTS]:
            old.unlink()

    def clear_checkpoints_after(self, step: int) -> None:
        for ckpt in self.checkpoints():
            if int(ckpt.stem.split("_")[1]) > step:
                ckpt.unlink()

    def write_params(self, step: int, carry) -> None:
        atomic_write(self.path / PARAMS_FILE, serialize(step, carry))

    # ------------------------------------------------------------------ a run's start

    def start(self, record: RunConfig, carry, resume: bool):
        """Open the folder for training: (steps done, carry, metric lines so far). A fresh start
        owns the folder; a resume must match the record and continues from the latest checkpoint."""
        new = record.to_dict()
        if self.exists() and not resume:
            raise ConfigError(f"{self.path} already holds a run; pass --resume to continue it, or choose "
                              "another --out")
        if resume and self.exists():
            saved = read_json(self.config_path)
            for key in ("algo", "algo_config", "spec"):
                if saved.get(key) != json.loads(json.dumps(new[key])):
                    raise ConfigError(f"cannot resume {self.path}: its {key} differs from this command's")
            fixed = {k: v for k, v in new["settings"].items() if k != "steps"}
            if {k: saved.get("settings", {}).get(k) for k in fixed} != fixed:
                raise ConfigError(f"cannot resume {self.path}: its engine settings differ from this command's")
            if (saved.get("dataset") or {}).get("sha256") != new["dataset"]["sha256"]:
                raise ConfigError(f"cannot resume {self.path}: it was trained on a different dataset")
            ckpt = self.latest_checkpoint()
            if ckpt is not None:
                done, carry = read_state(ckpt, carry)
                if done > record.settings.steps:
                    raise ConfigError(f"cannot resume {self.path}: it already ran {done} steps, more than --steps")
                metrics = [m for m in self.metrics() if m["step"] <= done]
                self.write_metrics(metrics)
                (self.path / PARAMS_FILE).unlink(missing_ok=True)
                self.write_record(record)
                return done, carry, metrics
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / CHECKPOINT_DIR).mkdir(exist_ok=True)
        for stale in self.checkpoints():
            stale.unlink()
        for stale in (PARAMS_FILE, METRICS_FILE, DIAGNOSTICS_FILE):
            (self.path / stale).unlink(missing_ok=True)
        self.write_record(record)
        self.write_metrics([])
        return 0, carry, []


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


def read_json(path: Path, what: str = "tether run config"):
    """A run folder's JSON file; unreadable or damaged → a ConfigError naming the file."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path} is not a readable {what} ({e})") from None
