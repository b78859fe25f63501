"""Run configs: `tether train --config FILE` reads any train option from a TOML file, or repeats
a run from its config.json. Options given on the command line override the file's."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import click

from tether.errors import ConfigError

SET_KEY = "set"  # the table of algorithm options, as --set KEY=VALUE
_META = "tether.runconfig"


def option(command):
    """The `--config FILE` option of a click command; its keys are the command's long options."""
    return click.option(
        "--config", "config_file", type=click.Path(dir_okay=False), is_eager=True,
        expose_value=False, callback=_apply, metavar="FILE",
        help="Read options from FILE: a TOML file whose keys are this command's long options (batch_size "
             "or batch-size; algorithm options in a [set] table), or a run's config.json to repeat "
             "that run. Options given on the command line override the file's.",
    )(command)


def algo_options(algo: str) -> dict:
    """The file's algorithm options, checked against `algo`; {} when no file was given."""
    from tether import algos

    loaded = click.get_current_context().meta.get(_META)
    if loaded is None or not loaded["set"]:
        return {}
    path, options = loaded["path"], loaded["set"]
    try:  # the dataset's kind is not known yet: any kind's options do
        algos.check_options(algo, options)
    except ConfigError as e:
        raise ConfigError(f"{path}: key {SET_KEY}: {e}") from None
    return dict(options)


def check_dataset(ds) -> None:
    """A run repeated from its config.json must read the very dataset it was trained on."""
    from tether.data.dataset import fingerprint

    ctx = click.get_current_context()
    loaded = ctx.meta.get(_META)
    if loaded is None or loaded["sha256"] is None:
        return
    name = next(p.name for p in ctx.command.params if _key(p) == "dataset")
    if ctx.get_parameter_source(name) != click.core.ParameterSource.DEFAULT_MAP:
        return  # --dataset on the command line: the person chose other data on purpose
    if fingerprint(ds) != loaded["sha256"]:
        raise ConfigError(f"{ds.origin} is not the dataset {loaded['path']} was trained on (its "
                          "SHA-256 differs); pass --dataset to train on it anyway")


def read(path: str | Path) -> tuple[dict, str | None]:
    """(options by key, dataset digest or None) from a TOML file or a run's config.json."""
    path = Path(path)
    try:
        text = path.read_bytes().decode()
    except OSError as e:
        raise ConfigError(f"cannot read config {path} ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path} is not UTF-8 text (byte {e.object[e.start]:#04x} at offset {e.start})") from None
    if path.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path} is not valid JSON ({e})") from None
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path} is not valid TOML ({e})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a table of options")
    if path.suffix == ".json":  # a run folder's config.json
        return _from_run_record(path, data)
    return data, None


def _from_run_record(path: Path, record: dict) -> tuple[dict, str | None]:
    """The train options that repeat the run whose record config.json holds, read through the
    typed run record (tether.engine.RunConfig), and the digest of the data it was trained on."""
    import dataclasses

    from tether.engine import RunConfig

    run = RunConfig.from_dict(record, str(path))
    options = {"algo": run.algo, SET_KEY: dataclasses.asdict(run.config), **dataclasses.asdict(run.settings),
               "no_diagnostics": not run.diagnostics, "stop_on_divergence": run.stop_on_divergence}
    if run.dataset is not None and run.dataset.path is not None:
        options["dataset"] = run.dataset.path
    if run.dataset is not None and run.dataset.stream:  # streamed: read it the same way again
        options.update(stream=True, window=run.dataset.stream["window"], block=run.dataset.stream["block"])
    return options, None if run.dataset is None else run.dataset.sha256 or None


def _apply(ctx: click.Context, param: click.Parameter, value: str | None) -> None:
    if value is None:
        return
    options, sha256 = read(value)
    by_key = {}
    for p in ctx.command.params:
        if isinstance(p, click.Option) and p.name != param.name and not p.hidden:
            key = _key(p)
            if key != SET_KEY:
                by_key[key] = p
    defaults, algo_set = {}, {}
    for raw_key, v in options.items():
        key = raw_key.replace("-", "_")
        if key == SET_KEY:
            if not isinstance(v, dict):
                raise ConfigError(f"{value}: key {raw_key} must be a table of algorithm options, got {v!r}")
            algo_set = v
            continue
        if key not in by_key:
            known = ", ".join(sorted([*by_key, SET_KEY]))
            raise ConfigError(f"{value}: unknown key {raw_key!r}; the keys are {known}")
        p = by_key[key]
        _check_type(value, raw_key, p, v)
        if key == "algo":
            _check_algo(value, raw_key, v)
        try:
            p.type_cast_value(ctx, v)
        except click.BadParameter as e:
            raise ConfigError(f"{value}: key {raw_key}: {e.format_message()}") from None
        defaults[p.name] = v
    ctx.default_map = {**(ctx.default_map or {}), **defaults}
    ctx.meta[_META] = {"path": value, "set": algo_set, "sha256": sha256}


def _check_algo(path: str, key: str, name: str) -> None:
    from tether import algos

    try:
        algos.get(name)
    except ConfigError as e:
        raise ConfigError(f"{path}: key {key}: {e}") from None


def _key(p: click.Parameter) -> str:
    """An option's key in a config file: its long name, with _ for -."""
    return max(p.opts, key=len).lstrip("-").replace("-", "_")


def _check_type(path: str, key: str, p: click.Option, v) -> None:
    """TOML and JSON values are typed: refuse what click would silently coerce (1.5 steps)."""
    if p.is_flag:
        ok, want = isinstance(v, bool), "true or false"
    elif isinstance(p.type, click.types.IntParamType):
        ok, want = isinstance(v, int) and not isinstance(v, bool), "an integer"
    elif isinstance(p.type, click.types.FloatParamType):
        ok, want = isinstance(v, (int, float)) and not isinstance(v, bool), "a number"
    elif p.multiple:
        ok, want = isinstance(v, list), "a list"
    else:
        ok, want = isinstance(v, str), "a string"
    if not ok:
        raise ConfigError(f"{path}: key {key} must be {want}, got {v!r}")
