"""Event-log tables into Datasets: CSV and Parquet files, rows in any order, encodings, episode
ends, and every bad input as one line from the `tether` command (in-process) with no output file
left."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

import helpers
from helpers import run_cli as tether
from tether.data import Discrete, load_file
from tether.data.formats.table import TableMapping, import_table
from tether.errors import ConfigError, DatasetError

# 3 patients; the outcome arrives on the last day only. Sorted by (patient, day):
#   a: days 0-2   b: days 0-1   c: day 0
ROWS = [
    # patient, day, age, hr, ward, drug, outcome, p
    ("a", 0, 50, 80.5, "gen", "placebo", None, 0.5),
    ("a", 1, 50, 82.0, "icu", "drug", None, 0.25),
    ("a", 2, 51, 79.0, "icu", "drug", 1.0, 0.25),
    ("b", 0, 70, 95.0, "icu", "drug", None, 0.5),
    ("b", 1, 70, 99.5, "icu", "surgery", -1.0, 0.125),
    ("c", 0, 30, 60.0, "gen", "placebo", 0.0, 0.5),
]
COLUMNS = ("patient", "day", "age", "hr", "ward", "drug", "outcome", "p")
SHUFFLE = [4, 0, 5, 2, 3, 1]  # the file's row order
MAPPING = dict(episode="patient", step="day", obs=["age", "hr", "ward"], categorical=["ward"],
               action="drug", reward="outcome", reward_at_end=True, behavior_prob="p")
FLAGS = ["--episode", "patient", "--step", "day", "--obs", "age,hr,ward", "--categorical", "ward",
         "--action", "drug", "--reward", "outcome", "--reward-at-end", "--behavior-prob", "p"]


def log_table(rows=ROWS, order=SHUFFLE) -> pa.Table:
    picked = [rows[i] for i in order] if order is not None else list(rows)
    return pa.table({c: [r[k] for r in picked] for k, c in enumerate(COLUMNS)})


def write_csv(path, table: pa.Table):
    pacsv.write_csv(table, path)
    return path


@pytest.fixture
def log_csv(tmp_path):
    return write_csv(tmp_path / "logs.csv", log_table())


def assert_one_line_error(proc, *fragments):
    helpers.assert_one_line_error(proc, *fragments)
    return proc.stderr.strip()


# ---------------------------------------------------------------- conversion


def test_rows_in_any_order_become_sorted_episodes(log_csv):
    ds = import_table(log_csv, **MAPPING)
    assert ds.episode_starts.tolist() == [0, 3, 5]
    # age, hr, then ward one-hot (gen, icu), rows sorted by (patient, day)
    assert ds.observations.tolist() == [
        [50, 80.5, 1, 0], [50, 82, 0, 1], [51, 79, 0, 1], [70, 95, 0, 1], [70, 99.5, 0, 1],
        [30, 60, 1, 0],
    ]
    assert ds.metadata["observation_columns"] == ["age", "hr", "ward=gen", "ward=icu"]
    assert ds.metadata["categories"] == {"ward": ["gen", "icu"]}
    # labels sorted: drug 0, placebo 1, surgery 2
    assert ds.metadata["action_labels"] == ["drug", "placebo", "surgery"]
    assert ds.action_space == Discrete(3)
    assert ds.actions.tolist() == [1, 0, 0, 0, 2, 1]
    assert ds.rewards.tolist() == [0, 0, 1, 0, -1, 0]
    assert ds.behavior_probs.tolist() == [0.5, 0.25, 0.25, 0.5, 0.125, 0.5]
    # no terminal column: every episode's last row ends it, and the metadata says so
    assert ds.terminals.tolist() == [False, False, True, False, True, True]
    assert not ds.timeouts.any()
    assert ds.metadata["import"]["terminals_inferred"] is True
    assert any("no terminal column" in n for n in ds.metadata["import"]["notes"])
    assert ds.final_observations.tolist() == [[51, 79, 0, 1], [70, 99.5, 0, 1], [30, 60, 1, 0]]


def test_csv_parquet_arrow_table_and_toml_mapping_agree(tmp_path, log_csv):
    ref = import_table(log_csv, **MAPPING)
    pq.write_table(log_table(order=[5, 4, 3, 2, 1, 0]), tmp_path / "logs.parquet")
    toml = tmp_path / "map.toml"
    toml.write_text(
        'episode = "patient"\nstep = "day"\nobs = ["age", "hr", "ward"]\ncategorical = ["ward"]\n'
        'action = "drug"\nreward = "outcome"\nreward_at_end = true\nbehavior_prob = "p"\n'
        '[metadata]\ngamma = 0.9\n'
    )
    others = [
        import_table(tmp_path / "logs.parquet", **MAPPING),
        import_table(log_table(), TableMapping.from_dict(MAPPING)),
        import_table(log_csv, toml),
    ]
    for ds in others:
        for name in ("observations", "actions", "rewards", "terminals", "timeouts",
                     "episode_starts", "final_observations", "behavior_probs"):
            assert np.array_equal(getattr(ds, name), getattr(ref, name)), name
    assert others[2].metadata["gamma"] == 0.9
    # a keyword replaces the mapping file's value
    assert import_table(log_csv, toml, behavior_prob=None, reward="age",
                        reward_at_end=False).rewards.tolist() == [50, 50, 51, 70, 70, 30]


def test_terminal_column_and_open_episodes_become_timeouts(tmp_path):
    t = log_table(order=None).append_column("ended", pa.array([0, 0, 1, 0, 0, 1]))
    ds = import_table(t, {**MAPPING, "terminal": "ended"})
    # b's last row is not flagged: it was cut, so its last row is what b bootstraps from
    assert ds.terminals.tolist() == [False, False, True, False, True]
    assert ds.timeouts.tolist() == [False, False, False, True, False]
    assert ds.episode_starts.tolist() == [0, 3, 4]
    assert ds.final_observations[1].tolist() == [70, 99.5, 0, 1]
    assert ds.metadata["import"]["terminals_inferred"] is False
    t2 = log_table(order=None).append_column("ended", pa.array([0, 1, 1, 0, 0, 1]))
    with pytest.raises(DatasetError, match=r"column ended is set at row 1, but episode 'a' goes on"):
        import_table(t2, {**MAPPING, "terminal": "ended"})


@pytest.mark.parametrize("rule, cut", [("all", [True, True, True]), ("day>=1", [True, True, False]),
                                       ("hr>=90", [False, True, False]), ("ward=gen", [False, False, True])])
def test_timeout_rules_cut_episodes(rule, cut):
    ds = import_table(log_table(), {**MAPPING, "timeout": rule, "reward_at_end": False,
                                    "reward": "age"})
    lengths = [3, 2, 1]
    kept = [n - c for n, c in zip(lengths, cut, strict=True) if n - c > 0]
    assert ds.episode_lengths.tolist() == kept
    ends = ds.episode_ends - 1
    assert ds.timeouts[ends].tolist() == [c for n, c in zip(lengths, cut, strict=True) if n - c > 0]
    assert not (ds.terminals & ds.timeouts).any()
    assert ds.terminals.sum() + ds.timeouts.sum() == ds.num_episodes
    if rule == "day>=1":  # a and b were cut: each one's last row is only an observation
        assert ds.final_observations[0].tolist() == [51, 79, 0, 1]
        assert ds.final_observations[1].tolist() == [70, 99.5, 0, 1]


def test_timeout_flag_column():
    t = log_table(order=None).append_column("censored", pa.array([None, None, "yes", None, "no", None]))
    ds = import_table(t, {**MAPPING, "timeout": "censored"})
    assert ds.timeouts.tolist() == [False, True, False, False, False]
    assert ds.terminals.tolist() == [False, False, False, True, True]


def test_reward_at_end_refuses_an_early_reward():
    rows = list(ROWS)
    rows[1] = ("a", 1, 50, 82.0, "icu", "drug", 2.0, 0.25)
    with pytest.raises(DatasetError, match=r"column outcome is 2 at row 1, which is not the last step"):
        import_table(log_table(rows, order=None), MAPPING)
    with pytest.raises(DatasetError, match=r"column outcome is empty at row 1 .*reward-at-end"):
        import_table(log_table(), {**MAPPING, "reward_at_end": False})


def test_integer_actions_and_num_actions():
    t = log_table(order=None).set_column(5, "drug", pa.array([0, 2, 2, 1, 0, 0]))
    assert import_table(t, MAPPING).action_space == Discrete(3)
    ds = import_table(t, MAPPING, num_actions=5)
    assert ds.action_space == Discrete(5) and "action_labels" not in ds.metadata
    with pytest.raises(DatasetError, match=r"column drug has the action 2 at row 1 but num_actions is 2"):
        import_table(t, MAPPING, num_actions=2)


def test_behavior_prob_of_zero_names_the_table_row():
    t = log_table().set_column(7, "p", pa.array([0.5, 0.5, 0.0, 0.5, 0.5, 0.5]))
    with pytest.raises(DatasetError, match=r"column p is 0 at row 2; the probability .* in \(0, 1\]"):
        import_table(t, MAPPING)


def test_urls_are_shown_without_their_password():
    from tether.data.formats.sql import shown

    assert shown("postgresql://me:s3cret@db:5432/clinic") == "postgresql://me:***@db:5432/clinic"
    assert shown("postgresql://me@db/clinic") == "postgresql://me@db/clinic"


def test_mapping_mistakes_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown key 'obsv'"):
        TableMapping.from_dict({**MAPPING, "obsv": ["x"]})
    with pytest.raises(ConfigError, match="no reward column is given in the mapping .*--reward"):
        TableMapping.from_dict({k: v for k, v in MAPPING.items() if k != "reward"})
    with pytest.raises(ConfigError, match="categorical column 'x' .* is not one of the obs"):
        TableMapping.from_dict({**MAPPING, "categorical": ["x"]})
    bad = tmp_path / "m.toml"
    bad.write_text("episode = \n")
    with pytest.raises(ConfigError, match="m.toml is not valid TOML"):
        TableMapping.from_toml(bad)


# ---------------------------------------------------------------- the command line


def test_cli_import_then_info_shows_the_mappings(tmp_path, log_csv):
    out = tmp_path / "out.parquet"
    proc = tether("dataset", "import-table", log_csv, *FLAGS, "--meta", "gamma=0.9", "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "no terminal column: the last row of each episode is taken as terminal" in proc.stdout
    assert "wrote" in proc.stdout and "6 steps, 3 episodes" in proc.stdout
    ds = load_file(out)
    assert ds.metadata["gamma"] == 0.9 and ds.metadata["action_labels"] == ["drug", "placebo", "surgery"]
    info = tether("dataset", "info", out)
    assert info.returncode == 0, info.stderr
    assert "surgery" in info.stdout and "ward: gen, icu" in info.stdout
    assert "ward=gen" in info.stdout
    as_json = json.loads(tether("dataset", "info", out, "--json").stdout)
    assert as_json["metadata"]["categories"] == {"ward": ["gen", "icu"]}

    toml = tmp_path / "map.toml"
    toml.write_text("".join(f"{k} = {json.dumps(v)}\n" for k, v in MAPPING.items()))
    out2 = tmp_path / "out2.npz"
    proc = tether("dataset", "import-table", log_csv, "--mapping", toml, "--out", out2)
    assert proc.returncode == 0, proc.stderr
    assert np.array_equal(load_file(out2).observations, ds.observations)


def _bad(tmp_path, table_or_path, *fragments, flags=FLAGS):
    src = table_or_path if not isinstance(table_or_path, pa.Table) else write_csv(
        tmp_path / "logs.csv", table_or_path)
    before = sorted(tmp_path.iterdir())
    proc = tether("dataset", "import-table", src, *flags, "--out", tmp_path / "out.parquet")
    line = assert_one_line_error(proc, *fragments)
    assert sorted(tmp_path.iterdir()) == before, "a failed import left a file behind"
    return line


def test_error_missing_column(tmp_path):
    _bad(tmp_path, log_table().drop_columns(["hr"]),
         "logs.csv has no column 'hr' (given as the obs column)", "its columns are: patient, day")


def test_error_duplicate_episode_step(tmp_path):
    rows = [*ROWS, ("b", 1, 70, 99.5, "icu", "drug", -1.0, 0.5)]
    _bad(tmp_path, log_table(rows, order=None),
         "episode 'b' has step 1 twice (row 4 (line 6) and row 6 (line 8)", "columns patient, day",
         "in logs.csv")


def test_error_step_gap(tmp_path):
    rows = [r for r in ROWS if not (r[0] == "a" and r[1] == 1)]
    _bad(tmp_path, log_table(rows, order=None),
         "column day jumps from 0 to 2 in episode 'a' (row 0 (line 2) then row 1 (line 3))",
         "step 1 is missing")


def test_error_non_numeric_observation(tmp_path):
    rows = list(ROWS)
    rows[3] = ("b", 0, 70, "high", "icu", "drug", None, 0.5)
    table = log_table(order=None).set_column(3, "hr", pa.array([str(r[3]) for r in rows]))
    _bad(tmp_path, table, "column hr has the non-numeric value 'high' at row 3 (line 5) in logs.csv")


def test_error_empty_table(tmp_path):
    _bad(tmp_path, log_table().slice(0, 0), "logs.csv has no rows: the table is empty")
    empty = tmp_path / "empty.csv"
    empty.write_bytes(b"")
    assert_one_line_error(tether("dataset", "import-table", empty, *FLAGS, "--out",
                                 tmp_path / "o.parquet"), "empty.csv is empty")


def test_error_truncated_parquet(tmp_path):
    whole = tmp_path / "whole.parquet"
    pq.write_table(log_table(), whole)
    data = whole.read_bytes()
    cut = tmp_path / "logs.parquet"
    cut.write_bytes(data[: len(data) // 2])
    whole.unlink()
    _bad(tmp_path, cut, "logs.parquet is not a readable Parquet file")


def test_error_ragged_csv_names_the_line(tmp_path):
    bad = tmp_path / "logs.csv"
    write_csv(bad, log_table())
    lines = bad.read_text().splitlines()
    lines[3] = lines[3].rsplit(",", 1)[0]  # one cell short
    bad.write_text("\n".join(lines) + "\n")
    _bad(tmp_path, bad, "logs.csv is not a readable CSV file", "Expected 8 columns, got 7",
         "(line 4, row 2)")


def test_error_usage_without_source(tmp_path):
    proc = tether("dataset", "import-table", *FLAGS, "--out", tmp_path / "o.parquet")
    assert_one_line_error(proc, "give either FILE or both --sql and --db")


# ---------------------------------------------------------------- SQL


def _same_steps(a, b):
    for name in ("observations", "actions", "rewards", "terminals", "timeouts", "episode_starts",
                 "final_observations", "behavior_probs"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.metadata["action_labels"] == b.metadata["action_labels"]
    assert a.metadata["categories"] == b.metadata["categories"]


def _sqlite_db(path, rows=ROWS, order=SHUFFLE):
    import sqlite3

    con = sqlite3.connect(path)
    con.execute("CREATE TABLE steps (patient TEXT, day INTEGER, age INTEGER, hr REAL, ward TEXT, "
                "drug TEXT, outcome REAL, p REAL, site TEXT)")
    con.executemany("INSERT INTO steps VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'x')", [rows[i] for i in order])
    con.commit()
    con.close()
    return path


QUERY = "SELECT patient, day, age, hr, ward, drug, outcome, p FROM steps"


def test_sqlite_query_equals_the_csv(tmp_path, log_csv):
    db = _sqlite_db(tmp_path / "logs.db")
    out = tmp_path / "sql.parquet"
    proc = tether("dataset", "import-table", "--sql", QUERY + " WHERE site = 'x'", "--db",
                  f"sqlite:///{db}", *FLAGS, "--out", out)
    assert proc.returncode == 0, proc.stderr
    _same_steps(load_file(out), import_table(log_csv, **MAPPING))


def test_sqlite_errors_name_the_row(tmp_path):
    rows = list(ROWS)
    rows[2] = ("a", 2, 51, "n/a", "icu", "drug", 1.0, 0.25)  # SQLite keeps the text in a REAL column
    db = _sqlite_db(tmp_path / "logs.db", rows, order=list(range(6)))
    proc = tether("dataset", "import-table", "--sql", QUERY, "--db", f"sqlite:///{db}", *FLAGS,
                  "--out", tmp_path / "o.parquet")
    assert_one_line_error(proc, "column hr has the non-numeric value 'n/a' at row 2 in the query "
                                f"result from sqlite:///{db}")
    proc = tether("dataset", "import-table", "--sql", "SELECT nope FROM steps", "--db",
                  f"sqlite:///{db}", *FLAGS, "--out", tmp_path / "o.parquet")
    assert_one_line_error(proc, "the query failed", "no such column: nope")
    proc = tether("dataset", "import-table", "--sql", QUERY, "--db", "mysql://h/db", *FLAGS,
                  "--out", tmp_path / "o.parquet")
    assert_one_line_error(proc, "--db must start with one of sqlite:///, postgresql://")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["logs.db"]


def test_postgresql_query_equals_the_csv(tmp_path, log_csv, postgres_url):
    import psycopg

    with psycopg.connect(postgres_url, autocommit=True) as con:
        con.execute("DROP TABLE IF EXISTS steps")
        # NUMERIC arrives as Decimal and BOOLEAN as bool: both must convert like the CSV's numbers
        con.execute("CREATE TABLE steps (patient TEXT, day INTEGER, age INTEGER, hr NUMERIC, "
                    "ward TEXT, drug TEXT, outcome DOUBLE PRECISION, p REAL, ended BOOLEAN)")
        with con.cursor() as cur:
            cur.executemany("INSERT INTO steps VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s)",
                            [(*ROWS[i], ROWS[i][6] is not None) for i in SHUFFLE])
    out = tmp_path / "pg.parquet"
    proc = tether("dataset", "import-table", "--sql",
                  "SELECT patient, day, age, hr, ward, drug, outcome, p, ended FROM steps",
                  "--db", postgres_url, *FLAGS, "--terminal", "ended", "--out", out)
    assert proc.returncode == 0, proc.stderr
    ds = load_file(out)
    _same_steps(ds, import_table(log_csv, **MAPPING))
    assert ds.metadata["import"]["terminals_inferred"] is False

    proc = tether("dataset", "import-table", "--sql", "SELECT * FROM no_such_table", "--db",
                  postgres_url, *FLAGS, "--out", tmp_path / "bad.parquet")
    assert_one_line_error(proc, "the query failed in postgresql://tether@127.0.0.1",
                          'relation "no_such_table" does not exist')
    assert not (tmp_path / "bad.parquet").exists()
