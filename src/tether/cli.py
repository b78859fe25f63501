"""The `tether` command: parse, call the library, print. Errors become one line and exit code 2."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import click
from rich.console import Console

from tether import runconfig
from tether.errors import TetherError

console = Console()
err = Console(stderr=True)


class Finite(click.FloatRange):
    """click's FloatRange that also refuses NaN and inf (which compare false with any bound, so
    FloatRange lets them through)."""

    def convert(self, value, param, ctx):
        x = super().convert(value, param, ctx)
        if not math.isfinite(x):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return x

    def _describe_range(self) -> str:
        return "finite" if self.min is None and self.max is None else super()._describe_range()


def _range(name: str) -> click.ParamType:
    """The click type of a numeric option, from the domain of the library argument it becomes
    (tether.domains.ARGUMENTS): the command and the Python functions hold one rule."""
    from tether.domains import ARGUMENTS, Int, Maybe

    d = ARGUMENTS[name]
    d = d.inner if isinstance(d, Maybe) else d
    if isinstance(d, Int):
        return click.IntRange(d.low, d.high)
    return Finite(d.low if math.isfinite(d.low) else None, d.high if math.isfinite(d.high) else None,
                  min_open=d.low_open, max_open=d.high_open)


SEED = _range("seed")


class RayCluster(click.ParamType):
    """--ray's value, as tether.domains.ARGUMENTS["ray"] parses it."""

    name = "auto|local|ADDRESS"

    def convert(self, value, param, ctx):
        from tether.domains import ARGUMENTS

        domain = ARGUMENTS["ray"].inner
        try:
            return domain.parse(value)
        except ValueError:
            self.fail(f"{value!r} is not {domain.text}", param, ctx)


def ray_option(command):
    return click.option(
        "--ray", type=RayCluster(), default=None, is_flag=False, flag_value="auto",
        help="Train on a Ray cluster, as Ray Tune trials (the ray extra): auto (the default value: "
             "a cluster started here with `ray start --head`, else a new local one), local, or "
             "HOST:PORT. Every node must see the output folder.")(command)


def _output(path: str | None, name: str) -> None:
    """Refuse, before any work, an output file that cannot be written ('-' is stdout): its folder
    must exist, as for every file the command writes (tether.atomic.check_writable)."""
    if path is not None and path != "-":
        from tether.atomic import check_writable

        check_writable(path, name)


def stream_flag(command):
    """--stream: a dataset read a row group at a time (tether.data.stream)."""
    return click.option("--stream", is_flag=True, help="Read the dataset a row group at a time, never "
                        "whole (a folder of Parquet files always is).")(command)


def stream_options(command):
    """--stream, --window and --block: a streamed dataset, and how training keeps it."""
    from tether.domains import STREAM_BLOCK_ROWS, STREAM_WINDOW_ROWS

    command = click.option("--block", default=STREAM_BLOCK_ROWS, show_default=True, type=_range("stream_block"),
                           help="Streamed: steps of the window replaced after each chunk.")(command)
    command = click.option("--window", default=STREAM_WINDOW_ROWS, show_default=True, type=_range("stream_window"),
                           help="Streamed: steps resident in memory, in whole blocks.")(command)
    return stream_flag(command)


def _open(path: str, stream: bool = False, window: int | None = None, block: int | None = None):
    """The dataset at PATH: streamed where asked or where PATH is a folder of Parquet files, else
    tether.load (a file or a benchmark name)."""
    from tether import load
    from tether.data.registry import parquet_folder
    from tether.domains import STREAM_BLOCK_ROWS, STREAM_WINDOW_ROWS

    if stream or parquet_folder(Path(path)):
        from tether.data.stream import open_stream

        return open_stream(path, window or STREAM_WINDOW_ROWS, block or STREAM_BLOCK_ROWS)
    return load(path)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="tether")
def cli() -> None:
    """tether: offline reinforcement learning from a fixed dataset, with the evidence."""


# ---------------------------------------------------------------------- lesson


@cli.command()
@click.option("--out", default="runs/lesson", show_default=True, type=click.Path(file_okay=False),
              help="Folder for lesson.json, lesson.md, the figures and the lesson's runs.")
@click.option("--quick", is_flag=True, help="Fewer steps and seeds: under two minutes (for tests).")
@click.option("--full", is_flag=True, help="The complete demonstration: longer, more sizes and seeds.")
@click.option("--seeds", default=None, type=click.IntRange(1),
              help="Seeds per learned method [default: 5; 3 with --quick].")
@click.option("--episodes", default=100, show_default=True, type=click.IntRange(1),
              help="Behaviour episodes in the two-state dataset.")
@click.option("--seed", default=0, show_default=True, type=SEED, help="Seed of the dataset and the first run.")
def lesson(out: str, quick: bool, full: bool, seeds: int | None, episodes: int, seed: int) -> None:
    """Reproduce the lesson's claims: the two-state MDP exactly, then CartPole."""
    from tether import lesson as lesson_mod

    if quick and full:
        raise click.UsageError("--quick and --full exclude each other")
    result = lesson_mod.run(out, quick=quick, full=full, seeds=seeds, episodes=episodes, seed=seed)
    for item in lesson_mod.render(result):
        console.print(item)
    console.print(f"wrote {Path(out) / 'lesson.json'}, {Path(out) / 'lesson.md'} and the figures beside them")


# ---------------------------------------------------------------------- datasets


@cli.group()
def dataset() -> None:
    """Inspect, validate, convert and import datasets: files (.parquet, .npz; D4RL .hdf5 read
    only) or benchmark names; event-log tables, SQL queries and Minari datasets."""


@dataset.command("list")
def list_() -> None:
    """The benchmark datasets by name, with sizes and behaviour returns (generates nothing)."""
    from rich import box
    from rich.table import Table

    from tether.envs import suite

    table = Table(title="benchmark datasets: tether.load(NAME), or NAME wherever a dataset PATH goes",
                  box=box.SIMPLE_HEAD, title_justify="left", pad_edge=False)
    for column in ("name", "env", "level", "behaviour", "steps", "episodes", "behaviour return",
                   "cached"):
        table.add_column(column, justify="right" if column in ("steps", "episodes") else "left",
                         no_wrap=column != "behaviour")
    for name in suite.names():
        e = suite.get(name)
        table.add_row(name, e.env.env_id, e.level, e.env.behaviour_label(e.level), f"{e.steps:,}",
                      f"{e.episodes:,}",
                      f"{e.return_mean:.1f} ± {e.return_std:.1f}",
                      "yes" if suite.is_cached(name) else "no")
    # a pipe or file gets whole lines; a terminal gets its own width
    out = console if console.is_terminal else Console(width=160)
    out.print(table)
    out.print(f"cache: {suite.cache_dir()} (set TETHER_DATA_DIR to move it)", highlight=False)


@dataset.command()
@click.argument("path", metavar="PATH|NAME", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
@stream_flag
def info(path: str, as_json: bool, stream: bool) -> None:
    """Steps, episodes, returns, episode lengths and actions of a dataset."""
    from tether.data.summary import describe, render

    ds = _open(path, stream)
    summary = describe(ds)
    if getattr(ds, "streamed", False):
        summary["stream"] = ds.describe_stream()
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        console.print(render(summary, title=Path(path).name))


@dataset.command()
@click.argument("path", metavar="PATH|NAME", type=click.Path())
@stream_flag
def validate(path: str, stream: bool) -> None:
    """Check a dataset file (or a folder of Parquet files); exit 2 with the first problem found.
    Logged behaviour probabilities on tabular data in memory are checked against the action
    counts: impossible ones are the problem, a clear disagreement a warning."""
    from tether.data.audit import require_behavior_probs

    ds = _open(path, stream)
    if not getattr(ds, "streamed", False):
        _warn(require_behavior_probs(ds))
    console.print(f"{Path(path).name}: valid ({ds.num_steps} steps, {ds.num_episodes} episodes)")


def _warn(lines: list[str]) -> None:
    for line in lines:
        console.print(f"warning: {line}", style="yellow", markup=False, highlight=False, soft_wrap=True)


@dataset.command()
@click.argument("src", metavar="SRC|NAME", type=click.Path())
@click.argument("dst", type=click.Path())
def convert(src: str, dst: str) -> None:
    """Convert between formats; the format comes from each file's extension."""
    from tether import load
    from tether.data.formats import save

    _output(dst, "DST")
    ds = load(src)
    save(ds, dst)
    console.print(f"wrote {dst} ({ds.num_steps} steps, {ds.num_episodes} episodes)")


@dataset.command("import-table")
@click.argument("file", required=False, type=click.Path())
@click.option("--mapping", type=click.Path(dir_okay=False), help="TOML file naming the columns.")
@click.option("--sql", help="Read the table from this SELECT instead of FILE (with --db).")
@click.option("--db", help="sqlite:///PATH or postgresql://USER@HOST:PORT/NAME for --sql.")
@click.option("--episode", help="Column of episode ids.")
@click.option("--step", help="Column of step numbers within an episode (consecutive integers).")
@click.option("--obs", help="Observation columns, comma-separated.")
@click.option("--categorical", help="Observation columns of categories to one-hot encode.")
@click.option("--action", help="Action column: integers 0..n-1 or labels.")
@click.option("--reward", help="Reward column.")
@click.option("--reward-at-end", is_flag=True, default=None,
              help="Rewards arrive only on each episode's last row (blank elsewhere).")
@click.option("--terminal", help="Flag column, true on the last row of an episode that really ended.")
@click.option("--timeout", help="Episodes cut by the log's window: all, a flag column, or COL>=VALUE.")
@click.option("--behavior-prob", help="Column of the logged action's probability.")
@click.option("--num-actions", type=click.IntRange(1), help="Size of the action set if some never appear.")
@click.option("--meta", multiple=True, metavar="KEY=VALUE", help="Metadata, e.g. --meta gamma=0.99.")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Dataset file (.parquet, .npz).")
def import_table(file, mapping, sql, db, out, meta, **columns) -> None:
    """An event-log table (CSV, Parquet or a SQL query; one row per step, any order) as a dataset."""
    from tether.data.formats import save
    from tether.data.formats.sql import import_sql
    from tether.data.formats.table import import_table as from_table

    if (file is None) == (sql is None) or (sql is None) != (db is None):
        raise click.UsageError("give either FILE or both --sql and --db")
    if meta:
        columns["metadata"] = _parse_meta(meta)
    _output(out, "--out")
    ds = from_table(file, mapping, **columns) if sql is None else import_sql(sql, db, mapping, **columns)
    save(ds, out)
    for note in ds.metadata["import"]["notes"]:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
    _warn(ds.metadata["import"]["warnings"])
    console.print(f"wrote {out} ({ds.num_steps} steps, {ds.num_episodes} episodes)")



@dataset.command("import-minari")
@click.argument("ref", metavar="ID|FOLDER")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Dataset file (.parquet, .npz).")
def import_minari(ref: str, out: str) -> None:
    """A local Minari dataset (an id under MINARI_DATASETS_PATH, or its folder) as a dataset file."""
    from tether.data.formats import save
    from tether.data.formats.minari import read_minari

    _output(out, "--out")
    ds = read_minari(ref)
    save(ds, out)
    for note in ds.metadata.get("notes", []):
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
    console.print(f"wrote {out} ({ds.num_steps} steps, {ds.num_episodes} episodes)")


@dataset.command("export-minari")
@click.argument("src", metavar="SRC|NAME", type=click.Path())
@click.option("--out", type=click.Path(file_okay=False), help="Folder of the new Minari dataset.")
@click.option("--id", "dataset_id", help="Minari dataset id, e.g. tether/cartpole-v0; without --out "
              "it is written under MINARI_DATASETS_PATH.")
def export_minari(src: str, out: str | None, dataset_id: str | None) -> None:
    """Write a dataset as a Minari dataset (HDF5), readable by minari.load_dataset."""
    from tether import load
    from tether.data.formats.minari import write_minari

    if out is None and dataset_id is None:
        raise click.UsageError("give --out FOLDER, --id ID, or both")
    ds = load(src)
    dest = write_minari(ds, out, dataset_id=dataset_id)
    console.print(f"wrote Minari dataset {dest} ({ds.num_steps} steps, {ds.num_episodes} episodes)")


@cli.command()
@click.argument("path", metavar="PATH|NAME", type=click.Path())
@click.option("--json", "json_path", type=click.Path(dir_okay=False),
              help="Also write the audit as JSON here ('-' prints JSON instead of the table).")
@click.option("--neighbours", default=50, show_default=True, type=click.IntRange(2),
              help="k of the k-nearest-neighbour coverage estimates.")
@stream_flag
def audit(path: str, json_path: str | None, neighbours: int, stream: bool) -> None:
    """Coverage of a dataset before training: returns, lengths, rewards, ends, actions overall and
    near similar states, behaviour entropy, and warnings in plain words. A streamed dataset is
    counted whole; its coverage near similar states is measured on a sample of whole episodes."""
    from tether.atomic import atomic_write
    from tether.data.audit import audit as run_audit
    from tether.data.audit import render

    _output(json_path, "--json")
    report = run_audit(_open(path, stream), k=neighbours)
    if json_path == "-":
        click.echo(json.dumps(report, indent=2))
        return
    console.print(render(report, title=f"audit of {Path(path).name}"))
    if json_path:
        atomic_write(Path(json_path), json.dumps(report, indent=2).encode())


# ---------------------------------------------------------------------- training


@cli.command()
def algos() -> None:
    """List the algorithms."""
    from tether import algos as registry

    for kind in registry.KINDS:
        for name in registry.names(kind):
            a = registry.get(name, kind)
            console.print(f"[bold]{name:8s}[/] {a.action_kind:10s} {a.summary}")


def _parse_set(values: tuple[str, ...], option: str = "--set") -> dict:
    """`--set key=value` pairs; values are JSON where they parse, comma lists become lists."""
    parsed = {}
    for item in values:
        if "=" not in item:
            raise click.BadParameter(f"expected KEY=VALUE, got {item!r}", param_hint=option)
        key, raw = item.split("=", 1)
        if not key.strip():
            raise click.BadParameter(f"expected KEY=VALUE, got {item!r} (no key)", param_hint=option)
        parsed[key.strip()] = _value(raw) if "," not in raw else [_value(v) for v in raw.split(",")]
    return parsed


def _parse_meta(values: tuple[str, ...]) -> dict:
    """`--meta key=value` pairs as _parse_set reads them, with the keys tether reads checked:
    gamma a number in (0, 1] (the discount training and evaluation take from it), env_id a name."""
    from tether.algos.domains import DISCOUNT

    meta = _parse_set(values, "--meta")
    if "gamma" in meta:
        try:
            meta["gamma"] = DISCOUNT.parse(meta["gamma"])
        except ValueError:
            raise click.BadParameter(f"gamma must be {DISCOUNT}, got {meta['gamma']!r}",
                                     param_hint="--meta") from None
    if "env_id" in meta and not (isinstance(meta["env_id"], str) and meta["env_id"].strip()):
        raise click.BadParameter(f"env_id must be an environment id, got {meta['env_id']!r}",
                                 param_hint="--meta")
    return meta


def _value(raw: str):
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


@cli.command()
@click.option("--algo", required=True, help="Algorithm name (see `tether algos`).")
@click.option("--dataset", "dataset_path", required=True, type=click.Path(),
              help="Dataset file, a folder of Parquet files (streamed), or a benchmark name (see "
                   "`tether dataset list`).")
@click.option("--steps", required=True, type=_range("steps"), help="Updates per seed.")
@click.option("--seeds", default=1, show_default=True, type=_range("seeds"), help="Independent seeds (vmapped).")
@click.option("--seed", default=0, show_default=True, type=SEED, help="First seed.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Run folder.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its latest checkpoint.")
@click.option("--batch-size", default=256, show_default=True, type=_range("batch_size"))
@click.option("--chunk-size", default=1000, show_default=True, type=_range("chunk_size"),
              help="Updates per compiled scan; metrics are logged per chunk.")
@click.option("--checkpoint-every", default=10_000, show_default=True, type=_range("checkpoint_every"),
              help="Steps between checkpoints (rounded up to whole chunks).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Algorithm option, e.g. --set learning_rate=1e-3 --set hidden=128,128.")
@click.option("--stop-on-divergence", is_flag=True,
              help="Stop when a seed's divergence alarm fires; keep the last healthy parameters.")
@click.option("--no-diagnostics", is_flag=True, help="Skip the extrapolation monitors (and the alarm).")
@stream_options
@runconfig.option
def train(algo, dataset_path, steps, seeds, seed, out, resume, batch_size, chunk_size,
          checkpoint_every, overrides, stop_on_divergence, no_diagnostics, stream, window, block) -> None:
    """Train an algorithm on a dataset into a run folder.

    After every chunk each seed is measured on a fixed probe of dataset states: Q-values outside
    the value bound, the OOD gap, overestimation against observed returns and how often the policy
    picks actions the data rarely takes there. The divergence alarm's rule is in diagnostics.json.

    Every option can come from --config FILE instead (TOML, or a run's config.json to repeat that
    run); options given on the command line override the file's.
    """
    if stop_on_divergence and no_diagnostics:
        raise click.UsageError("--stop-on-divergence needs the diagnostics; drop --no-diagnostics")
    from tether import algos as registry
    from tether.engine import train as run_training

    registry.get(algo)  # an unknown name fails before the dataset is read
    options = {**runconfig.algo_options(algo), **_parse_set(overrides)}
    registry.check_options(algo, options)  # so do an unknown option and a value out of its domain
    ds = _open(dataset_path, stream, window, block)
    runconfig.check_dataset(ds)
    run = run_training(ds, algo, options, steps=steps, seeds=seeds, seed=seed,
                       batch_size=batch_size, chunk_size=chunk_size,
                       checkpoint_every=checkpoint_every, out=out, resume=resume,
                       dataset_path=str(Path(dataset_path).resolve())
                       if Path(dataset_path).exists() else dataset_path,
                       diagnostics=not no_diagnostics, stop_on_divergence=stop_on_divergence,
                       keep_programs=False)  # one run in this process
    last = {m["seed"]: m for m in run.metrics}
    keys = [k for k in ("loss", "q_data", "q_ood", "td_error", "accuracy", "ood_gap", "q_above_bound",
                        "policy_unsupported") if k in next(iter(last.values()))]
    _print_table(f"{algo}: {run.step} steps × {len(run.seeds)} seeds → {out}", ["seed", *keys],
                 [[s, *(f"{m[k]:.4g}" for k in keys)] for s, m in last.items()])
    if run.diagnostics is not None:
        lo, hi = run.diagnostics["bound"]
        for s, fired in run.diagnostics["alarm"].items():
            if fired:
                console.print(f"[bold red]divergence alarm[/], seed {s}, step {fired['step']}: "
                              f"{fired['reason']} (value bound [{lo:.4g}, {hi:.4g}])", highlight=False)
        if run.diagnostics["stopped"]:
            st = run.diagnostics["stopped"]
            console.print(f"stopped at step {st['step']}; kept the parameters of step {st['kept_step']}",
                          highlight=False)
        elif not run.diagnostics["fired"]:
            console.print(f"no divergence alarm (value bound [{lo:.4g}, {hi:.4g}])", highlight=False)
    else:
        from tether.diagnostics import non_finite

        for s, m in last.items():  # no alarm without the diagnostics, but NaN is said all the same
            if bad := non_finite(m):
                console.print(f"[bold red]{bad}[/], seed {s}, step {m['step']} (diagnostics off: no alarm)",
                              highlight=False)


@cli.command()
@click.argument("run_dir", metavar="RUN", type=click.Path())
@click.option("--env", "env_id", default=None,
              help="Gymnasium environment id, e.g. CartPole-v1 [default: the one the run's dataset names].")
@click.option("--episodes", default=10, show_default=True, type=_range("episodes"))
@click.option("--seed", default=0, show_default=True, type=SEED, help="First environment seed.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the results here.")
def evaluate(run_dir, env_id, episodes, seed, json_path) -> None:
    """Roll every seed's policy out and print mean ± std return per seed; the results are saved
    as RUN/evaluation.json, where `tether report` finds them."""
    from tether.engine import Run
    from tether.rollouts import env_of
    from tether.rollouts import evaluate as run_eval

    _output(json_path, "--json")
    run = Run.load(run_dir)
    if env_id is None:
        env_id = env_of(run)
        console.print(f"environment {env_id}: the one the run's dataset names (--env to choose another)",
                      highlight=False)
    result = run_eval(run, env_id, episodes=episodes, seed=seed)
    scores = result.normalized
    columns = ["seed", "return mean", "± std"] + ([] if scores is None else ["normalized score"])
    rows = [[s, f"{m:.2f}", f"{d:.2f}"] for s, m, d in zip(result.seeds, result.mean, result.std, strict=True)]
    if scores is not None:
        rows = [row + [f"{x:.1f}"] for row, x in zip(rows, scores, strict=True)]
    _print_table(f"{env_id}: {episodes} episodes per seed", columns, rows)
    line = f"over seeds: {result.mean.mean():.2f} ± {result.mean.std():.2f}"
    if scores is not None:
        from tether.envs.suite import reference

        low, high = reference(env_id)
        line += (f"; normalized score {scores.mean():.1f} ± {scores.std():.1f} "
                 f"(0: uniform random actions, {low:.1f}; 100: the suite's expert, {high:.1f})")
    console.print(line, highlight=False)
    result.save(Path(run_dir))
    if json_path:
        result.save(Path(json_path))


@cli.command()
@click.argument("run_dirs", metavar="RUN [RUN ...]", nargs=-1, required=True, type=click.Path())
@click.option("--out", default="report.html", show_default=True, type=click.Path(dir_okay=False),
              help="The HTML file; its markdown twin and figures go beside it.")
@click.option("--episodes", default=10, show_default=True, type=click.IntRange(0),
              help="Evaluation episodes per seed for runs with no evaluation.json (0: do not evaluate).")
@click.option("--env", "env_id", default=None,
              help="Environment for those evaluations [default: the one the dataset names].")
def report(run_dirs, out, episodes, env_id) -> None:
    """One self-contained HTML report (and a markdown twin) comparing runs: training curves, Q
    against the value bound, divergence alarms, returns, and whether each run beats BC."""
    from tether.report.runs import report as write_report

    _output(out, "--out")
    written, runs, notes = write_report(list(run_dirs), out, evaluate_episodes=episodes, env_id=env_id)
    for note in notes:
        console.print(note, highlight=False)
    for r in runs:
        for m in r.missing:
            console.print(f"{r.label}: missing {m}", highlight=False)
    console.print(f"wrote {written[-1]} and {written[-2]}", highlight=False)


@cli.command("export")
@click.argument("run_dir", metavar="RUN", type=click.Path())
@click.option("--seed", type=SEED, default=None, help="Which of the run's seeds [default: its first].")
@click.option("--format", "fmt", required=True, type=click.Choice(["numpy", "onnx"]),
              help="numpy: one .npz of weights for tether/export_loader.py (NumPy only); "
                   "onnx: an ONNX graph, checked with onnxruntime.")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="File to write.")
def export_(run_dir, seed, fmt, out) -> None:
    """Write one seed's greedy policy for use without JAX: action and the logits or Q-values
    it takes the argmax of (observation normalisation included). Checked against the JAX policy
    on random observations before it is written."""
    from tether.engine import load_run
    from tether.export import check_destination, export

    check_destination(out, fmt)  # a missing extra or folder is said before the run is loaded
    r = export(load_run(run_dir, seed=seed), out, fmt, seed=seed)
    click.echo(f"wrote {out}: {r.algo} seed {r.seed} at step {r.step}, outputs {', '.join(r.outputs)}; "
               f"matches the JAX policy (largest difference {r.max_abs_diff:.1e})")


# ---------------------------------------------------------------------- off-policy evaluation


def _ope_options(f):
    """Options shared by `ope` and `recommend`."""
    for opt in reversed([
        click.option("--dataset", "dataset_path", required=True, type=click.Path(),
                     help="Dataset file, or a benchmark name (see `tether dataset list`)."),
        click.option("--behavior", default="auto", show_default=True,
                     type=click.Choice(["auto", "logged", "counts", "bc"]),
                     help="Behaviour probabilities: logged, else counts (tabular data), else fitted BC."),
        click.option("--bootstrap", default=200, show_default=True, type=_range("bootstrap"),
                     help="Resamples of the episodes behind each bootstrap interval."),
        click.option("--confidence", default=0.95, show_default=True, type=_range("confidence")),
        click.option("--fqe-steps", default=20_000, show_default=True, type=_range("fqe_steps"),
                     help="FQE updates (FQE is the model of dr and wdr)."),
        click.option("--fqe-bootstrap", default=None, type=_range("fqe_bootstrap"),
                     help="FQE refits on resampled episodes behind FQE's own interval "
                          "[default: 10 where fqe is among the methods, else 0]."),
        click.option("--gamma", type=_range("gamma"), default=None,
                     help="Discount [default: the dataset's metadata gamma]."),
        click.option("--stochastic", is_flag=True,
                     help="Evaluate each run's action probabilities (continuous: its actor's own "
                          "Gaussian) instead of its greedy (deterministic) policy."),
        click.option("--smoothing", default=0.1, show_default=True, type=_range("smoothing"),
                     help="Continuous runs: σ (unit actions, [-1, 1] per dimension) of the Gaussian "
                          "smoothing of act that the IS family, DR and WDR evaluate (FQE evaluates "
                          "act itself); 0: FQE only."),
        click.option("--state-shift", is_flag=True,
                     help="Also predict, in a dynamics model fitted on the data, how far from the "
                          "logged states each policy leads the system; a flagged policy's fqe, dr, "
                          "wdr and model estimates carry the warning."),
        click.option("--seed", default=0, show_default=True, type=SEED,
                     help="Seed of the bootstrap resamples and of the fitted models (behaviour, FQE)."),
        click.option("--env", "env_id", default=None,
                     help="Also roll the policies out in this environment: true values, rank "
                          "correlation, regret@k."),
        click.option("--episodes", default=20, show_default=True, type=_range("episodes"),
                     help="Rollouts per policy with --env."),
        click.option("--json", "json_path", type=click.Path(dir_okay=False),
                     help="Also write the results as JSON here; '-' prints only JSON."),
    ]):
        f = opt(f)
    return f


def _ope_settings(kw: dict) -> dict:
    return {"behavior": kw["behavior"], "bootstrap": kw["bootstrap"], "confidence": kw["confidence"],
            "fqe_steps": kw["fqe_steps"], "fqe_bootstrap": kw["fqe_bootstrap"], "gamma": kw["gamma"],
            "seed": kw["seed"], "stochastic": kw["stochastic"], "smoothing": kw["smoothing"],
            "state_shift": kw["state_shift"],
            "env_id": kw["env_id"],
            "episodes": kw["episodes"]}


def _emit_json(json_path: str | None, payload: dict) -> bool:
    """Write JSON where asked; True when it went to stdout (and the tables should not)."""
    if not json_path:
        return False
    text = json.dumps(payload, indent=2)
    if json_path == "-":
        click.echo(text)
        return True
    from tether.atomic import atomic_write

    atomic_write(Path(json_path), text.encode())
    return False


@cli.command()
@click.argument("run_dirs", metavar="RUN [RUN ...]", nargs=-1, required=True, type=click.Path())
@click.option("--method", default="all", show_default=True,
              help="all, or a comma list of is, pdis, wis, cwpdis, fqe, dr, wdr, model.")
@_ope_options
def ope(run_dirs, method, dataset_path, json_path, **kw) -> None:
    """Estimate every seed's policy of each RUN from the dataset alone, with intervals."""
    from tether import load
    from tether.ope.commands import ope_tables, run_ope

    _output(json_path, "--json")
    ev, sel = run_ope(run_dirs, load(dataset_path), methods=method, **_ope_settings(kw))
    if not _emit_json(json_path, {**ev.to_dict(), "selection": sel}):
        out = console if console.is_terminal else Console(width=160)
        for item in ope_tables(ev, sel):
            out.print(item)


@cli.command()
@click.argument("run_dirs", metavar="RUN [RUN ...]", nargs=-1, required=True, type=click.Path())
@click.option("--method", default=None,
              help="The estimator whose lower bound decides: is, pdis, wis, cwpdis, fqe, dr, wdr, model "
                   "[default: the first calibrated for the data of wdr, model, fqe, dr, pdis, cwpdis].")
@click.option("--bound", default="bootstrap", show_default=True, type=click.Choice(["bootstrap", "hcope"]),
              help="hcope: the high-confidence IS bound (with --method is).")
@click.option("--margin", default=0.0, show_default=True, type=_range("margin"),
              help="How far above the behaviour's value the lower bound must be.")
@click.option("--allow-unmeasured", is_flag=True,
              help="Also decide with a method whose coverage was never measured on this kind of data "
                   "(continuous actions); one measured to undercover is refused regardless.")
@_ope_options
def recommend(run_dirs, method, bound, margin, allow_unmeasured, dataset_path, json_path, **kw) -> None:
    """Deployment gate: recommend the policy whose lower bound beats the behaviour, or none.

    The deciding method must have been shown to cover at its level on this kind of data
    (tether.ope.calibration; docs/ope-and-gate.md)."""
    from tether import load
    from tether.ope.commands import recommend_lines, run_recommend

    _output(json_path, "--json")
    rec = run_recommend(run_dirs, load(dataset_path), method=method, bound=bound, margin=margin,
                        allow_unmeasured=allow_unmeasured, **_ope_settings(kw))
    if not _emit_json(json_path, rec.to_dict()):
        out = console if console.is_terminal else Console(width=160)
        for item in recommend_lines(rec):
            out.print(item)


@cli.command("fit")
@click.argument("data", metavar="DATA")
@click.option("--mapping", type=click.Path(dir_okay=False),
              help="DATA is an event-log table (CSV or Parquet): the TOML file naming its columns, as "
                   "for `dataset import-table`.")
@click.option("--budget", type=click.Choice(["quick", "standard", "thorough"]), default="standard",
              show_default=True, help="Updates, seeds and knob grid per candidate, and the OPE's effort.")
@click.option("--out", type=click.Path(file_okay=False), help="The folder to write (default: fit-NAME).")
@click.option("--resume", is_flag=True, help="Continue a fit in --out: finished candidates are reused.")
@click.option("--seed", type=SEED, default=0, show_default=True,
              help="Seeds the episode split and the candidates' training.")
@click.option("--method", default=None,
              type=click.Choice(["is", "pdis", "wis", "cwpdis", "fqe", "dr", "wdr", "model"]),
              help="The estimator whose lower bound decides; it must be calibrated for the data "
                   "[default: the first calibrated of wdr, model, fqe, dr, pdis, cwpdis].")
@ray_option
def fit_command(data, mapping, budget, out, resume, seed, method, ray) -> None:
    """From a log to a decision: deploy an offline-RL policy, use BC, or keep the behaviour.

    DATA is a dataset file or name, or an event-log table with --mapping. The episodes are split
    (train 50 %, select 10 %, test 40 %), BC and the offline-RL candidates are trained on the
    first part, chosen among on the second and decided on the third. OUT gets decision.json,
    report.html, the candidates' run folders and the chosen policy (policy.npz, policy.onnx)."""
    from tether.pipeline import fit

    if mapping is not None:
        from tether.data.formats.table import import_table as from_table

        data = from_table(data, mapping)
    result = fit(data, budget=budget, out=out, resume=resume, seed=seed, method=method, ray=ray)
    c = result.chosen
    print({"deploy": "decision: deploy", "bc": "decision: use BC", "behavior": "decision: keep the behaviour policy"}
          [result.decision] + (f" ({c['policy']})" if c else ""))
    b = result.behavior
    if c is not None:
        gain = (f", gain {c['gain']:+.4g} [{c['gain_lower']:+.4g}, {c['gain_upper']:+.4g}]"
                if c.get("gain") is not None else "")
        print(f"estimate: {c['value']:.4g} [{c['lower']:.4g}, {c['upper']:.4g}] ({result.method}, held-out test "
              f"episodes; the behaviour's {b['value']:.4g}{gain})")
    else:
        print(f"estimate: the behaviour's observed {b['value']:.4g} [{b['lower']:.4g}, {b['upper']:.4g}] "
              "(held-out test episodes)")
    print(f"report: {result.report}")


@cli.command("finetune")
@click.argument("fit_dir", metavar="FIT_DIR", type=click.Path(file_okay=False))
@click.option("--env", "env_id", required=True,
              help="The gymnasium environment to act in (its spaces must be the log's), e.g. "
                   "tether.envs.sepsis_env:tether/ICUSepsis-v0.")
@click.option("--budget", type=_range("budget_episodes"), required=True,
              help="Online episodes in all (a fit), or environment steps per seed (a run).")
@click.option("--stages", type=_range("stages"), default=4, show_default=True,
              help="Stages the budget is released in (a fit: each after the first opens with a gate; "
                   "a run: 1 unless given, a rollback rule in each).")
@click.option("--blocks", type=_range("blocks"), default=5, show_default=True,
              help="Blocks per stage: the realised return is checked against the rollback rule after each.")
@click.option("--margin", type=_range("rollback_margin"), default=None,
              help="Roll a new policy back when its realised mean falls below the previous policy's lower "
                   "bound by more than this (units of return) [default: 5% of the log's range of returns; "
                   "a run: staged only].")
@click.option("--n-wedge", "n_wedge", type=_range("n_wedge"), default=None,
              help="N∧ of the stages' SPIBB re-planning [default: the fit's SPIBB table's, else 10].")
@click.option("--data", default=None, help="The log the fit was given [default: what its decision.json names].")
@click.option("--scratch/--no-scratch", default=True, show_default=True,
              help="Also spend the budget learning from scratch (no log), for the regret against it "
                   "[a run: off unless given].")
@click.option("--out", type=click.Path(file_okay=False), help="The folder to write (default: finetune-FIT).")
@click.option("--resume", is_flag=True, help="Continue a finetune in --out: the episodes a fit or a staged run collected are "
                   "kept.")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Seeds the stages' splits and episodes.")
@click.option("--offline-share", type=_range("offline_share"), default=0.5, show_default=True,
              help="A run: the share of each batch drawn from the log (the rest from online episodes).")
@click.option("--no-gate", "no_gate", is_flag=True,
              help="A staged run: end each stage without its FQE gate (the rollback rule still holds).")
@click.option("--eval-episodes", type=_range("eval_episodes"), default=10, show_default=True,
              help="A run: greedy episodes per seed scoring its start and its result, for the dip and the "
                   "regret against the start (0: none).")
@click.option("--epsilon", type=_range("epsilon"), default=0.0, show_default=True,
              help="A run with discrete actions: the share of uniformly random actions online (0: greedy).")
def finetune_command(fit_dir, env_id, budget, stages, blocks, margin, n_wedge, data, scratch, out, resume,
                     seed, offline_share, no_gate, eval_episodes, epsilon) -> None:
    """Continue a tether fit online in gated stages (tabular data: SPIBB re-planned from counts),
    or a trained run online with a mixed replay.

    A fit (FIT_DIR holds decision.json): stage 1 deploys the fit's recommendation; each later
    stage deploys a policy re-planned on the episodes gathered so far only if its paired gain over
    the deployed one clears 0 on held-out episodes, and a new policy whose realised return falls
    too low is rolled back. OUT gets finetune.json, report.html and every online episode
    (episodes/*.parquet).

    A run folder (`tether train`'s --out): every seed acts online in ENV_ID for --budget steps,
    updating on batches drawn --offline-share from its log and the rest from its own episodes;
    OUT (required) is the new run folder. With --stages K (2 or more) the steps come in K stages,
    and a seed whose realised return in a stage falls below its floor by more than --margin (the
    behaviour's lower bound in stage 1, then its own last stage's) is rolled back to the stage's
    start, and the stage stops. Each stage then ends with a gate: a seed goes on with what it
    learned only where FQE, on the log and all online data so far, puts its gain over the stage's
    start above 0 (--no-gate: without it). OUT/finetune.json says so per stage and seed. The
    online data and state are kept as each chunk ends (OUT/online/), and --resume goes on from
    the last chunk kept. The start's and the result's greedy policies are scored over
    --eval-episodes episodes, and each seed's dip and regrets are printed (against scratch with
    --scratch, which spends the budget again from nothing)."""
    if (Path(fit_dir) / "config.json").is_file():  # a run folder's record (engine.folder.CONFIG_FILE, not
        # imported: the engine brings JAX, which a fit's finetune never needs)
        ctx = click.get_current_context()
        given = {name for name in ("stages", "blocks", "margin", "n_wedge", "scratch", "resume", "seed")
                 if ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE}
        fit_only = [f"--{name.replace('_', '-')}" for name in ("blocks", "n_wedge", "seed") if name in given]
        if fit_only:
            raise click.UsageError(f"{', '.join(fit_only)} apply to a fit folder; {fit_dir} is a run folder")
        if out is None:
            raise click.UsageError("a run folder is continued into a new one: give --out")
        stages = stages if "stages" in given else 1  # a run goes online in one stage unless told
        scratch = scratch and "scratch" in given  # and without a scratch track: it doubles the steps
        if no_gate:
            given.add("no_gate")
        for option in ("margin", "resume", "no_gate"):
            if option in given and stages == 1:
                raise click.UsageError(f"--{option.replace('_', '-')} applies to a staged fine-tune of a run: "
                                       "give --stages 2 or more")
        from tether.online import STAGES_FILE, finetune_run
        from tether.ope.stages import stage_gate

        gate = stage_gate() if stages > 1 and not no_gate else None
        tuned = finetune_run(fit_dir, env_id, budget, out, data=data, offline_share=offline_share,
                             stages=stages, margin=margin, resume=resume, gate=gate, eval_episodes=eval_episodes,
                             scratch=scratch, epsilon=epsilon)
        print(f"{tuned.algo.name}: {tuned.step:,} online steps × {len(tuned.seeds)} seeds in {env_id}, "
              f"{100 * offline_share:g} % of each batch from the log")
        record = json.loads((tuned.path / STAGES_FILE).read_text())
        if stages > 1:
            for row in record["rows"]:
                said, floor = ("—" if row[k] is None else f"{row[k]:.4g}" for k in ("realised", "floor"))
                g = row.get("gate")
                ruled = ("" if g is None else f"; gate: {'deploy' if g['deploy'] else 'keep the start'} (FQE gain "
                         f"{g['gain']:+.4g}, lower bound " + ("—" if g["gain_lower"] is None else f"{g['gain_lower']:+.4g}")
                         + ")")
                print(f"stage {row['stage']}, seed {row['seed']}: {row['steps']:,} steps, {row['episodes']} episodes, "
                      f"realised {said} (floor {floor})"
                      + (": rolled back to the stage's start" if row["rolled_back"] else ruled))
        for row in record["summary"]["seeds"]:
            print(_run_outcome(row))
        from tether.report.finetune_run import write_run_report

        print(f"report: {write_run_report(tuned.path)}")
        print(f"run: {tuned.path}")
        return
    for option in ("offline_share", "eval_episodes", "epsilon"):
        if click.get_current_context().get_parameter_source(option) == click.core.ParameterSource.COMMANDLINE:
            raise click.UsageError(f"--{option.replace('_', '-')} applies to a run folder; a fit is continued "
                                   "with SPIBB")
    if no_gate:
        raise click.UsageError("--no-gate applies to a staged run folder; a fit's stages always open with their gate")
    from tether.finetune import finetune

    result = finetune(fit_dir, env_id, budget, stages=stages, blocks=blocks, margin=margin, n_wedge=n_wedge,
                      data=data, scratch=scratch, out=out, resume=resume, seed=seed)
    s = result.summary
    print(f"stages: {len(result.stages)}, {s['deployed']} new policies deployed, {s['rollbacks']} rolled back, "
          f"{s['episodes']:,} online episodes")
    true = "" if s.get("final_true_value") is None else f" (true value {s['final_true_value']:.4g})"
    print(f"final: {s['final']}{true}; regret against the start {s['regret_vs_start']:+.4g}"
          + ("" if s.get("regret_vs_scratch") is None else f", against scratch {s['regret_vs_scratch']:+.4g}"))
    print(f"report: {result.report}")


def _run_outcome(row: dict) -> str:
    """One seed of a fine-tuned run's summary (tether.online.run_summary), as the command prints it."""
    from tether.report.finetune_run import number, scored

    text = (f"seed {row['seed']}: start {scored(row.get('start'))} → result {scored(row.get('final'))}; "
            f"{row['online_episodes']} online episodes, lowest chunk {number(row['lowest_chunk'])}, dip "
            f"{number(row['dip'])}; regret against the start {number(row['regret_vs_start'], True)}")
    return text + ("" if "regret_vs_scratch" not in row else f", against scratch {number(row['regret_vs_scratch'], True)}")


@cli.command("sweep")
@click.argument("spec", metavar="SPEC.toml", type=click.Path(dir_okay=False))
@click.option("--out", type=click.Path(file_okay=False),
              help="The folder to write (default: the spec's out, else sweep-NAME).")
@click.option("--resume", is_flag=True, help="Continue a sweep in --out: finished runs are kept.")
@ray_option
def sweep_command(spec, out, resume, ray) -> None:
    """Train a grid of runs from a TOML spec: datasets × algorithms × option values.

    Each run is an engine run with its own run folder (OUT/DATASET/NAME), in this process one
    after another, or with --ray as Ray Tune trials (a worker that dies is retried from its last
    checkpoint). OUT/sweep.json holds every run's final metrics; docs/scale.md shows a spec."""
    from tether.sweep import sweep

    rows = sweep(spec, out=out, ray=ray, resume=resume,
                 say=lambda text: print(f"tether sweep: {text}", file=sys.stderr, flush=True))
    keys = sorted({k for r in rows for k in r["metrics"]} & {"loss", "q_data", "q_ood", "td_error", "actor_loss"})
    _print_table("sweep", ["run", "step", *keys],
                 [[r["name"], r["step"], *(f"{r['metrics'][k]:.4g}" if k in r["metrics"] else "" for k in keys)]
                  for r in rows])


def _print_table(title: str, columns: list[str], rows: list[list]) -> None:
    from rich.table import Table

    t = Table(title=title)
    for c in columns:
        t.add_column(c)
    for r in rows:
        t.add_row(*(str(x) for x in r))
    console.print(t)


def main(argv: list[str] | None = None) -> None:
    """Entry point: every error a person can fix is one line on stderr and exit code 2."""
    from tether.xla import use_compilation_cache

    use_compilation_cache()  # a command's programs compile once per machine, not once per command
    try:
        cli.main(args=argv, prog_name="tether", standalone_mode=False)
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)
    except click.exceptions.NoArgsIsHelpError as e:  # `tether`, `tether dataset`: the help, as click shows it
        e.show()
        sys.exit(e.exit_code)
    except click.UsageError as e:
        hint = f" (see '{e.ctx.command_path} --help')" if e.ctx is not None else ""
        _fail(f"{e.format_message()}{hint}")
    except click.ClickException as e:
        _fail(e.format_message())
    except (TetherError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
            PermissionError) as e:  # the OS's errors about a path a person gave
        _fail(str(e))
    except (KeyboardInterrupt, click.exceptions.Abort):
        err.print("tether: interrupted")
        sys.exit(130)


def _fail(message: str) -> None:
    line = " ".join(str(message).split())
    print(f"tether: error: {line}", file=sys.stderr)
    sys.exit(2)

