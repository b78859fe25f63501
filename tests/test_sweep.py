"""tether sweep in this process: a TOML spec becomes its grid of trials (datasets × algorithms ×
option values), every key checked first (a bad one is one line, exit 2, nothing written), the
runs land in OUT/DATASET/NAME with sweep.json, and a resumed sweep keeps what finished."""

import json

import numpy as np
import pytest

from helpers import assert_one_line_error, run_cli
from tether import sweep as sweeping
from tether.engine import Run

SPEC = """
datasets = ["{data}"]
steps = 200
seeds = 2
chunk_size = 100
checkpoint_every = 100
diagnostics = false

[algos.bc]
hidden = [8]

[algos.cql]
hidden = [8]
[algos.cql.grid]
alpha = [0.5, 2.0]
"""


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    from tether.envs import two_state as ts

    path = tmp_path_factory.mktemp("sweep-data") / "two.parquet"
    ts.dataset(60, 0).save(path)
    return path


def write_spec(folder, data_file, text=SPEC):
    spec = folder / "spec.toml"
    spec.write_text(text.format(data=data_file))
    return spec


def test_a_spec_is_its_grid(data_file, tmp_path):
    spec = sweeping.read_spec(write_spec(tmp_path, data_file))
    trials = sweeping.trials_of(spec, "spec.toml", tmp_path / "out")
    assert [t.name for t in trials] == ["two/bc", "two/cql-alpha0.5", "two/cql-alpha2"]
    cql = trials[2]
    assert cql.algo == "cql" and cql.options == {"hidden": [8], "alpha": 2.0}
    assert (cql.steps, cql.seeds, cql.seed, cql.chunk_size, cql.checkpoint_every, cql.diagnostics) == \
        (200, 2, 0, 100, 100, False)
    assert cql.folder == str((tmp_path / "out" / "two" / "cql-alpha2").resolve())


def test_a_sweep_trains_every_run_writes_its_table_and_resumes(data_file, tmp_path, capsys):
    spec = write_spec(tmp_path, data_file)
    out = tmp_path / "out"
    proc = run_cli("sweep", spec, "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "two/cql-alpha2" in proc.stdout and "trial 3/3 two/cql-alpha2" in proc.stderr
    table = json.loads((out / "sweep.json").read_text())
    assert [r["name"] for r in table["runs"]] == ["two/bc", "two/cql-alpha0.5", "two/cql-alpha2"]
    for row in table["runs"]:
        assert row["step"] == 200 and row["seeds"] == [0, 1] and np.isfinite(row["metrics"]["loss"])
    run = Run.load(out / "two" / "cql-alpha2")
    assert run.step == 200 and run.config.alpha == 2.0 and run.seeds == [0, 1]
    # the same seeds give the same parameters as tether train would
    from tether import train
    from tether.data.registry import load_any

    alone = train(load_any(str(data_file)), "cql", {"hidden": (8,), "alpha": 2.0}, steps=200, seeds=2,
                  chunk_size=100, diagnostics=False, progress=False)
    import jax

    for a, b in zip(jax.tree.leaves(run.state), jax.tree.leaves(alone.state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # again without --resume: refused; with it, finished runs stay as they are
    assert_one_line_error(run_cli("sweep", spec, "--out", out), "already holds files", "--resume")
    files = [out / "two" / "bc" / name for name in ("metrics.jsonl", "params.msgpack")]
    before = [(f.stat().st_mtime_ns, f.read_bytes()) for f in files]  # retraining would rewrite the same bytes
    proc = run_cli("sweep", spec, "--out", out, "--resume")
    assert proc.returncode == 0, proc.stderr
    assert [(f.stat().st_mtime_ns, f.read_bytes()) for f in files] == before


@pytest.mark.parametrize("change, words", [
    (("steps = 200", "steps = 0"), "steps: must be an integer >= 1, got 0"),
    (("seeds = 2", "seeds = 2\nwidth = 3"), "width: not a sweep key"),
    (("[algos.bc]", "[algos.dqnn]"), "algos.dqnn: no such algorithm"),
    (("alpha = [0.5, 2.0]", "alpha = [0.5, -1.0]"), "algos.cql"),
    (("alpha = [0.5, 2.0]", "alpha = 0.5"), "algos.cql.grid: must be a table of non-empty lists"),
    (("diagnostics = false", "diagnostics = 3"), "diagnostics: must be true or false"),
    (('datasets = ["{data}"]', "datasets = []"), "datasets: must be a non-empty list"),
    (("steps = 200", "steps = = 200"), "is not valid TOML"),
])
def test_a_bad_spec_is_one_line_and_writes_nothing(data_file, tmp_path, change, words):
    spec = write_spec(tmp_path, data_file, SPEC.replace(*change))
    out = tmp_path / "out"
    assert_one_line_error(run_cli("sweep", spec, "--out", out), str(spec) if "TOML" in words else "spec.toml",
                          words)
    assert not out.exists()


def test_a_bad_ray_address_is_one_line(data_file, tmp_path):
    spec = write_spec(tmp_path, data_file)
    assert_one_line_error(run_cli("sweep", spec, "--out", tmp_path / "o", "--ray", "nowhere"),
                          "'nowhere' is not auto, local or a Ray address")


def test_a_ray_value_outside_its_domain_is_refused_before_any_work(tmp_path):
    from test_fit import bandit
    from tether import pipeline
    from tether.errors import ConfigError

    with pytest.raises(ConfigError, match=r"ray must be auto, local or a Ray address .*got 'nowhere'"):
        pipeline.fit(bandit(), ray="nowhere", out=tmp_path / "fit", quiet=True)
    with pytest.raises(ConfigError, match=r"ray must be auto, local or a Ray address"):
        sweeping.sweep(tmp_path / "missing.toml", ray="host:99999")
    assert not (tmp_path / "fit").exists()


def test_an_unreachable_cluster_is_one_line(data_file, tmp_path):
    spec = write_spec(tmp_path, data_file)
    assert_one_line_error(run_cli("sweep", spec, "--out", tmp_path / "o", "--ray", "127.0.0.1:1"),
                          "--ray 127.0.0.1:1: cannot connect to a Ray cluster there")


def test_a_trial_restored_from_its_checkpoint_alone_ends_as_an_uninterrupted_one(data_file, tmp_path):
    """What a Ray retry on a node without the run folder does: the folder is rebuilt from the
    files a trial reports as its checkpoint (the record and the newest state), and the run
    continues from there to the parameters an uninterrupted run has."""
    import shutil

    import jax

    from tether import trials
    from tether.engine.folder import CHECKPOINT_DIR

    def trial(folder, steps):
        return trials.Trial("t", str(data_file), "cql", {"hidden": [8], "alpha": 1.0}, str(folder), steps=steps,
                            seeds=2, batch_size=32, chunk_size=50, checkpoint_every=100, diagnostics=False)

    trials.run_trial(trial(tmp_path / "cut", 200))
    saved = tmp_path / "reported"  # as the trainable reports it
    (saved / CHECKPOINT_DIR).mkdir(parents=True)
    for name in trials.RECORD_FILES:
        if (tmp_path / "cut" / name).exists():
            shutil.copy2(tmp_path / "cut" / name, saved / name)
    newest = sorted((tmp_path / "cut" / CHECKPOINT_DIR).iterdir())[-1]
    shutil.copy2(newest, saved / CHECKPOINT_DIR / newest.name)
    trials.restore_folder(saved, tmp_path / "elsewhere")
    resumed = trials.run_trial(trial(tmp_path / "elsewhere", 400))
    whole = trials.run_trial(trial(tmp_path / "whole", 400))
    assert resumed.step == 400
    for a, b in zip(jax.tree.leaves(resumed.state), jax.tree.leaves(whole.state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a folder at least as new as the checkpoint is left as it is
    before = (tmp_path / "whole" / "metrics.jsonl").read_bytes()
    trials.restore_folder(saved, tmp_path / "whole")
    assert (tmp_path / "whole" / "metrics.jsonl").read_bytes() == before
