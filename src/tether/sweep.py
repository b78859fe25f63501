"""`tether sweep SPEC.toml`: a grid of engine runs (datasets × algorithms × option values) from a
TOML file, run as tether.trials in this process or on Ray, and one table of their final metrics.

    datasets = ["cartpole-medium-v0"]   # files or benchmark names
    steps = 5000                        # updates per run
    seeds = 3                           # seeds per run, vmapped (seed, seed + 1, ...)
    # seed, batch_size, chunk_size, checkpoint_every, diagnostics: as tether train's

    [algos.bc]                          # an algorithm with its fixed options
    hidden = [64, 64]

    [algos.cql]
    hidden = [64, 64]
    [algos.cql.grid]                    # one run per combination of these values
    alpha = [0.3, 1.0, 3.0]

Run folders go to OUT/DATASET/NAME (NAME: the algorithm and its grid values, as tether fit names
its candidates); OUT/sweep.json holds the table.
"""

from __future__ import annotations

import itertools
import json
import tomllib
from pathlib import Path

from tether.atomic import atomic_write
from tether.domains import ARGUMENTS, FLAG
from tether.errors import ConfigError

SETTINGS = ("steps", "seeds", "seed", "batch_size", "chunk_size", "checkpoint_every")
KEYS = {"datasets", "algos", "out", "diagnostics", *SETTINGS}
DEFAULTS = {"seeds": 1, "seed": 0, "batch_size": 256, "chunk_size": 1000, "checkpoint_every": 10_000,
            "diagnostics": True}
SUMMARY_FILE = "sweep.json"


def read_spec(path: str | Path) -> dict:
    """The spec's parsed TOML, or one ConfigError naming the file and what is wrong."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read the sweep spec {path}: {getattr(e, 'strerror', None) or e}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path} is not valid TOML: {e}") from None


def safe_name(value: str) -> str:
    """A dataset's name as a folder name: its file stem, or the benchmark name itself."""
    stem = Path(value).stem if Path(value).suffix else value
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in stem) or "data"


def trials_of(spec: dict, where: str | Path, out: Path) -> list:
    """The spec's trials (tether.trials.Trial), every key checked against its domain first."""
    from tether import algos
    from tether.pipeline import candidate_name
    from tether.trials import Trial, repeated

    def bad(key: str, why: str) -> ConfigError:
        return ConfigError(f"{where}: {key}: {why}")

    unknown = sorted(set(spec) - KEYS)
    if unknown:
        raise bad(unknown[0], f"not a sweep key (the keys are {', '.join(sorted(KEYS))})")
    for key in ("datasets", "algos", "steps"):
        if key not in spec:
            raise bad(key, "missing")
    datasets = spec["datasets"]
    if isinstance(datasets, str):
        datasets = [datasets]
    if not isinstance(datasets, list) or not datasets or not all(isinstance(d, str) and d for d in datasets):
        raise bad("datasets", "must be a non-empty list of dataset files or benchmark names")
    settings = {**DEFAULTS}
    for key in SETTINGS:
        if key in spec:
            try:
                settings[key] = ARGUMENTS[key].parse(spec[key])
            except (TypeError, ValueError):
                raise bad(key, f"must be {ARGUMENTS[key].text}, got {spec[key]!r}") from None
    if "diagnostics" in spec:
        try:
            settings["diagnostics"] = FLAG.parse(spec["diagnostics"])
        except (TypeError, ValueError, KeyError):
            raise bad("diagnostics", f"must be {FLAG.text}, got {spec['diagnostics']!r}") from None
    table = spec["algos"]
    if not isinstance(table, dict) or not table:
        raise bad("algos", "must hold at least one [algos.NAME] table")
    runs = []  # (algorithm, fixed options, grid values)
    for name, body in table.items():
        if name not in algos.names(None):
            raise bad(f"algos.{name}", f"no such algorithm (one of {', '.join(algos.names(None))})")
        if not isinstance(body, dict):
            raise bad(f"algos.{name}", "must be a table of its options")
        fixed = {k: v for k, v in body.items() if k != "grid"}
        grid = body.get("grid", {})
        if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
            raise bad(f"algos.{name}.grid", "must be a table of non-empty lists of values")
        if both := sorted(set(fixed) & set(grid)):
            raise bad(f"algos.{name}.{both[0]}", "is both fixed and on the grid")
        keys = list(grid)
        for values in itertools.product(*(grid[k] for k in keys)):
            options = {**fixed, **dict(zip(keys, values, strict=True))}
            try:
                algos.check_options(name, options)
            except ConfigError as e:
                raise bad(f"algos.{name}", str(e)) from None
            runs.append((name, options, dict(zip(keys, values, strict=True))))
    trials = []
    for data in datasets:
        for algo, options, point in runs:
            label = candidate_name(algo, {k: v for k, v in point.items() if isinstance(v, (int, float))})
            trials.append(Trial(name=f"{safe_name(data)}/{label}", data=data, algo=algo, options=options,
                                folder=str((out / safe_name(data) / label).resolve()), **settings))
    if dup := repeated(trials):
        raise bad("datasets", f"two entries give the same run folder {dup[0]}; give each a distinct name")
    return trials


def summary(trials: list) -> list[dict]:
    """Each trial's row: its name, algorithm, options, steps done and last chunk's mean metrics."""
    from tether.engine.folder import RunFolder
    from tether.trials import chunk_report

    rows = []
    for t in trials:
        folder = RunFolder(t.folder)
        lines = folder.metrics() if folder.has_metrics_file() else []
        last = max((m["step"] for m in lines), default=0)
        final = [m for m in lines if m["step"] == last]
        rows.append({"name": t.name, "data": t.data, "algo": t.algo, "options": t.options,
                     "seeds": list(range(t.seed, t.seed + t.seeds)), "step": last,
                     "metrics": {k: v for k, v in chunk_report(last, final).items() if k != "step"}
                     if final else {}})
    return rows


def sweep(spec_path: str | Path, *, out: str | Path | None = None, ray: str | None = None,
          resume: bool = False, progress: bool = True, say=None) -> list[dict]:
    """Run the spec's trials (on Ray when `ray` names a cluster) and write OUT/sweep.json; its rows."""
    from tether.domains import argument
    from tether.trials import run

    ray = argument("ray", ray)  # before anything is read or written
    spec = read_spec(spec_path)
    folder = Path(out if out is not None else spec.get("out", f"sweep-{Path(spec_path).stem}"))
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"--out {folder} is a file, not a folder")
    trials = trials_of(spec, spec_path, folder)
    if folder.exists() and any(folder.iterdir()) and not resume:
        raise ConfigError(f"{folder} already holds files; pass --resume to continue that sweep, or choose "
                          "another --out")
    folder.mkdir(parents=True, exist_ok=True)
    run(trials, ray=ray, storage=folder, resume=resume, progress=progress, say=say)
    rows = summary(trials)
    atomic_write(folder / SUMMARY_FILE, (json.dumps({"spec": str(spec_path), "ray": ray, "runs": rows},
                                                    indent=1) + "\n").encode())
    return rows
