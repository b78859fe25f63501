"""Every option has a declared domain, checked before any work: each field of every algorithm
config (tether.algos.domains) and each numeric option of every command (click ranges). Values
outside are refused in one line with exit 2, and nothing is trained or written. The tables below
are built from the declarations themselves, so a new option is covered, or fails here, at once."""

from __future__ import annotations

import dataclasses
import math

import click
import pytest

from helpers import assert_one_line_error, every_algorithm
from helpers import run_cli as tether
from tether import algos
from tether.algos import domains
from tether.cli import Finite, cli
from tether.errors import ConfigError

ALGORITHMS = every_algorithm()
FIELDS = [(a, f) for a in ALGORITHMS for f in dataclasses.fields(a.config)]
ANNOTATIONS = {"float": domains.Real, "int": domains.Int, "bool": domains.Flag, "str": domains.Choice,
               "tuple[int, ...]": domains.Widths, "float | None": domains.Maybe}


@pytest.mark.parametrize("algo, field", FIELDS, ids=[f"{a.name}-{a.action_kind}-{f.name}" for a, f in FIELDS])
def test_every_config_field_has_a_domain_that_holds_its_default(algo, field):
    domain = domains.of(algo.name, field.name)  # LookupError: declare it in tether.algos.domains
    assert isinstance(domain, ANNOTATIONS[str(field.type)]), (domain, field.type)
    default = getattr(algo.config(), field.name)
    assert domain.parse(default) == default  # the paper's defaults lie inside (and stay as they were)


def test_choices_are_the_algorithms_own():
    from tether.algos.continuous.bc import POLICIES
    from tether.algos.nets import INITS

    assert domains.of("bc", "policy").values == POLICIES
    assert domains.of("iql", "weight_init").values == tuple(INITS)


def test_the_algorithm_pages_show_the_declared_domains():
    """docs/algorithms/NAME.md: each option table's domain column is the declaration's text."""
    import re
    from pathlib import Path

    pages = sorted((Path(__file__).parents[1] / "docs" / "algorithms").glob("*.md"))
    # a page's title names its algorithm ("# `spibb`: ..." on spibb-dqn.md), else its file name
    titles = [re.match(r"# `([a-z0-9_]+)`", page.read_text()) for page in pages]
    named = [(t.group(1) if t else page.stem, page) for t, page in zip(titles, pages, strict=True)]
    rows = [(name, m.group(1), m.group(2)) for name, page in named for line in page.read_text().splitlines()
            if (m := re.match(r"^\| `([a-z_]+)` \| [^|]* \| ([^|]*) \|", line))]
    assert len(rows) > 100
    for name, option, shown in rows:
        assert shown == domains.of(name, option).text, (name, option, shown)


def bad_values(domain) -> list:
    """Values just outside `domain`, and values of the wrong kind, as --set would write them."""
    if isinstance(domain, domains.Maybe):
        return [v for v in bad_values(domain.inner) if v != "none"]
    if isinstance(domain, domains.Real):
        out = ["nan", "NaN", "abc", "true"]
        if math.isfinite(domain.low):
            out.append(domain.low if domain.low_open else domain.low - 0.5)
        else:
            out.append("-Infinity")
        if math.isfinite(domain.high):
            out.append(domain.high if domain.high_open else domain.high + 0.5)
        else:
            out.append("Infinity")
        return out
    if isinstance(domain, domains.Int):
        return [domain.low - 1, 1.5, "abc", "true"]
    if isinstance(domain, domains.Flag):
        return [2, "maybe", 0.5]
    if isinstance(domain, domains.Choice):
        return ["nope", 3]
    if isinstance(domain, domains.Widths):
        return [0, -5, "[]", "64,0", "abc", 1.5]
    raise AssertionError(domain)


def test_python_api_and_dicts_get_the_same_one_line_error():
    msg = "iql option expectile must be a number in (0, 1), got 2.0"
    with pytest.raises(ConfigError, match=f"^{msg.replace('(', '[(]').replace(')', '[)]')}$"):
        algos.IQL(expectile=2.0)
    with pytest.raises(ConfigError, match="iql option expectile must be a number in"):
        algos.get("iql", "continuous").make_config({"expectile": 2.0})
    from tether.algos.continuous.iql import IQLConfig

    with pytest.raises(ConfigError, match="iql option learning_rate must be a finite number > 0, got nan"):
        algos.configure(IQLConfig(learning_rate=float("nan")), None, "continuous")
    with pytest.raises(ConfigError, match=r"dqn option hidden must be a non-empty list of layer widths"):
        algos.DQN(hidden=(64, 0))
    with pytest.raises(ConfigError, match=r"edac option num_critics must be at least 2 when eta > 0 .*"
                                          r"got num_critics=1, eta=1.0"):
        algos.EDAC(num_critics=1)
    assert algos.get("sacn", "continuous").make_config({"num_critics": 1}).num_critics == 1  # η = 0
    # an option of one kind only gets that kind's domain error, not the other kind's "no option"
    with pytest.raises(ConfigError, match="bc option policy must be one of deterministic, gaussian"):
        algos.BC(policy="laplace")
    # a config built directly is checked too, and gets its hidden layers as a tuple
    _, cfg, _ = algos.configure(IQLConfig(hidden=[32, 32]), None, "continuous")
    assert cfg.hidden == (32, 32)


# ---------------------------------------------------------------------- the command line


@pytest.fixture
def files(tmp_path, tiny_discrete, tiny_continuous):
    """A discrete and a continuous dataset on disk, and the folder's listing before the command."""
    tiny_discrete.save(tmp_path / "discrete.parquet")
    tiny_continuous.save(tmp_path / "continuous.npz")
    return tmp_path


def _listing(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


SET_CASES = sorted({(a.name, f.name, repr(v), v)  # every algorithm `train --algo` takes
                    for a in ALGORITHMS if a.name in algos.names(None)
                    for f in dataclasses.fields(a.config)
                    for v in bad_values(domains.of(a.name, f.name))}, key=lambda c: c[:3])


@pytest.mark.parametrize("name, option, _, value", SET_CASES, ids=[f"{c[0]}-{c[1]}={c[2]}" for c in SET_CASES])
def test_train_refuses_an_algorithm_option_out_of_its_domain(files, name, option, _, value):
    data = files / ("discrete.parquet" if "discrete" in algos.kinds(name) else "continuous.npz")
    before = _listing(files)
    proc = tether("train", "--algo", name, "--dataset", data, "--steps", 1, "--out", files / "run",
                  "--set", f"{option}={value}")
    assert_one_line_error(proc, f"{name} option {option} must be")
    assert _listing(files) == before  # nothing trained, no run folder


def _numeric_options():
    """(command path, option) of every int or float option of every command."""
    def walk(group, path):
        for name, command in sorted(group.commands.items()):
            if isinstance(command, click.Group):
                yield from walk(command, (*path, name))
                continue
            for p in command.params:
                if isinstance(p, click.Option) and not p.is_flag and isinstance(
                        p.type, (click.types.IntParamType, click.types.FloatParamType)):
                    yield (*path, name), p

    return list(walk(cli, ()))


NUMERIC = _numeric_options()


def test_every_numeric_option_has_a_range():
    """An int or float option without a declared range would take -1 or nan and fail later, deep
    inside the work (or not at all)."""
    plain = [f"{' '.join(path)} {p.opts[0]}" for path, p in NUMERIC
             if not isinstance(p.type, (click.IntRange, Finite))]
    assert plain == []
    assert {" ".join(path) for path, _ in NUMERIC} <= set(VALID)


def outside(t) -> list[str]:
    """Values just outside a click range, and a word."""
    out = ["abc"]
    if t.min is not None:
        out.append(str(t.min if t.min_open else t.min - (1 if isinstance(t, click.IntRange) else 0.5)))
    if t.max is not None:
        out.append(str(t.max if t.max_open else t.max + (1 if isinstance(t, click.IntRange) else 0.5)))
    if isinstance(t, Finite):
        out += ["nan", "inf", "-inf"]
    else:
        out.append("1.5")
    return out


# a valid invocation of each command with numeric options, which the bad value then spoils
VALID = {
    "lesson": lambda d: ["--out", d / "lesson"],
    "audit": lambda d: [d / "discrete.parquet"],
    "dataset import-table": lambda d: [d / "log.csv", "--out", d / "x.parquet"],
    "train": lambda d: ["--algo", "bc", "--dataset", d / "discrete.parquet", "--steps", 1, "--out", d / "run"],
    "evaluate": lambda d: [d / "run", "--env", "CartPole-v1"],
    "report": lambda d: [d / "run", "--out", d / "report.html"],
    "export": lambda d: [d / "run", "--format", "numpy", "--out", d / "policy.npz"],
    "ope": lambda d: [d / "run", "--dataset", d / "discrete.parquet"],
    "recommend": lambda d: [d / "run", "--dataset", d / "discrete.parquet"],
    "fit": lambda d: [d / "discrete.parquet", "--out", d / "fit"],
    "finetune": lambda d: [d / "fit", "--env", "CartPole-v1", "--budget", 40, "--out", d / "finetune"],
}
CLI_CASES = [(path, p.opts[0], v) for path, p in NUMERIC for v in outside(p.type)]


@pytest.mark.parametrize("path, option, value", CLI_CASES,
                         ids=[f"{' '.join(c[0])}{c[1]}={c[2]}" for c in CLI_CASES])
def test_every_numeric_option_refuses_values_out_of_its_range(files, path, option, value):
    before = _listing(files)
    proc = tether(*path, *VALID[" ".join(path)](files), f"{option}={value}")
    assert_one_line_error(proc, option)
    assert _listing(files) == before


@pytest.mark.parametrize("meta", ["gamma=abc", "gamma=0", "gamma=1.5", "gamma=nan", "gamma=NaN", "gamma=true",
                                  "gamma=0.9,0.8", "env_id=5", "nothing"])
def test_import_metadata_is_checked_and_named_as_meta(files, meta):
    (files / "log.csv").write_text("episode,step,obs,action,reward\n0,0,1.0,0,1.0\n0,1,2.0,1,0.0\n")
    before = _listing(files)
    proc = tether("dataset", "import-table", files / "log.csv", "--episode", "episode", "--step", "step",
                  "--obs", "obs", "--action", "action", "--reward", "reward", "--out", files / "x.parquet",
                  "--meta", meta)
    assert_one_line_error(proc, "--meta")
    assert "--set" not in proc.stderr
    assert _listing(files) == before


def test_import_metadata_in_its_domain_is_kept(files):
    (files / "log.csv").write_text("episode,step,obs,action,reward\n0,0,1.0,0,1.0\n0,1,2.0,1,0.0\n")
    proc = tether("dataset", "import-table", files / "log.csv", "--episode", "episode", "--step", "step",
                  "--obs", "obs", "--action", "action", "--reward", "reward", "--out", files / "x.parquet",
                  "--meta", "gamma=1", "--meta", "env_id=CartPole-v1")
    assert proc.returncode == 0, proc.stderr
    from tether import load

    meta = load(files / "x.parquet").metadata
    assert meta["gamma"] == 1.0 and meta["env_id"] == "CartPole-v1"


# ---------------------------------------------------------------------- output files


OUTPUTS = {  # every command that writes a file: the argv whose output lies in a missing folder
    "convert": lambda d, o: ["dataset", "convert", d / "discrete.parquet", o],
    "import-table": lambda d, o: ["dataset", "import-table", d / "log.csv", "--out", o],
    "import-minari": lambda d, o: ["dataset", "import-minari", "some/id", "--out", o],
    "audit": lambda d, o: ["audit", d / "discrete.parquet", "--json", o],
    "evaluate": lambda d, o: ["evaluate", d / "run", "--env", "CartPole-v1", "--json", o],
    "report": lambda d, o: ["report", d / "run", "--out", o],
    "export": lambda d, o: ["export", d / "run", "--format", "numpy", "--out", o],
    "ope": lambda d, o: ["ope", d / "run", "--dataset", d / "discrete.parquet", "--json", o],
    "recommend": lambda d, o: ["recommend", d / "run", "--dataset", d / "discrete.parquet", "--json", o],
}


@pytest.mark.parametrize("command", sorted(OUTPUTS))
def test_an_output_file_in_a_missing_folder_is_refused_before_the_work(files, command):
    """One rule for every file the command writes: its folder must exist. Said first (before the
    run or dataset is even read: `run` here is no run folder), naming the option and the path."""
    before = _listing(files)
    out = files / "missing" / "out.json"
    proc = tether(*OUTPUTS[command](files, out))
    assert_one_line_error(proc, str(out), f"folder {out.parent} does not exist")
    assert ".tmp-" not in proc.stderr
    assert _listing(files) == before


def test_an_output_file_that_is_a_folder_is_refused(files):
    proc = tether("evaluate", files / "run", "--env", "CartPole-v1", "--json", files)
    assert_one_line_error(proc, "--json")
    proc = tether("dataset", "convert", files / "discrete.parquet", files)
    assert_one_line_error(proc, "is a folder; give a file name")


@pytest.mark.parametrize("argv", [[], ["dataset"]])
def test_a_group_without_a_command_prints_its_help(argv):
    proc = tether(*argv)
    assert proc.returncode == 2  # as click does for a group without a command
    assert "tether: error" not in proc.stderr and "Usage: tether" in proc.stderr and "Commands:" in proc.stderr
    assert len(proc.stderr.splitlines()) > 5
