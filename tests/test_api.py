"""The Python API as a user meets it: typed algorithm choices, explicit signatures, the run
record, a run's policies, OPE and the gate on run objects, and errors that are one line."""

import dataclasses
import inspect
import json

import numpy as np
import pytest

import tether
from tether.algos import BC, CQL, IQL
from tether.algos.continuous.iql import IQLConfig
from tether.data import Discrete
from tether.data.dataset import fingerprint
from tether.engine import RunConfig, RunFolder
from tether.envs.collect import rollouts
from tether.errors import ConfigError

SMALL = {"hidden": (16, 16)}
FAST = dict(steps=100, batch_size=32, chunk_size=50, progress=False, diagnostics=False)


@pytest.fixture(scope="module")
def data():
    return rollouts("CartPole-v1", episodes=12, seed=0, metadata={"gamma": 0.95})


@pytest.fixture(scope="module")
def runs(data, tmp_path_factory):
    root = tmp_path_factory.mktemp("api")
    return [tether.train(data, BC(**SMALL), seeds=2, out=root / "bc", **FAST),
            tether.train(data, CQL(alpha=2.0, **SMALL), seeds=2, out=root / "cql", **FAST)]


def test_the_face_names_functions_that_no_submodule_import_replaces():
    import tether.engine
    import tether.ope.commands
    import tether.rollouts  # noqa: F401

    assert tether.train is tether.engine.train and tether.evaluate is tether.rollouts.evaluate
    assert tether.recommend is tether.ope.commands.run_recommend
    assert {"steps", "seeds", "out", "resume"} <= set(inspect.signature(tether.train).parameters)
    assert {"expectile", "beta", "gamma"} <= set(inspect.signature(IQL).parameters)


def test_a_chooser_checks_its_options_at_once():
    assert IQL(expectile=0.8).overrides == {"expectile": 0.8}
    with pytest.raises(ConfigError, match="iql has no option bogus"):
        IQL(bogus=1)
    with pytest.raises(ConfigError, match=r"iql option expectile must be a number in \(0, 1\), got 'high'"):
        IQL(expectile="high")


def test_choice_dict_and_typed_config_train_alike(data, runs):
    cql = runs[1]
    assert cql.config.alpha == 2.0 and cql.config.gamma == 0.95  # the dataset's discount, not set
    again = tether.train(data, "cql", {"alpha": 2.0, **SMALL}, seeds=2, **FAST)
    assert np.array_equal(again.act(data.observations[:20]), cql.act(data.observations[:20]))
    typed = tether.train(data, dataclasses.replace(cql.config), seeds=2, **FAST)
    assert np.array_equal(typed.act(data.observations[:20]), cql.act(data.observations[:20]))


def test_wrong_choices_are_one_line_config_errors(data):
    with pytest.raises(ConfigError, match="IQLConfig is the iql config for continuous actions"):
        tether.train(data, IQLConfig(), **FAST)
    with pytest.raises(ConfigError, match="not both"):
        tether.train(data, CQL(alpha=1.0), {"alpha": 2.0}, **FAST)
    with pytest.raises(ConfigError, match="must be a name"):
        tether.train(data, 3, **FAST)
    with pytest.raises(ConfigError, match="takes a tether Dataset"):
        tether.train("cartpole.parquet", "bc", **FAST)
    with pytest.raises(ConfigError, match="steps must be an integer"):
        tether.train(data, "bc", **{**FAST, "steps": 2.5})


def test_the_run_record_round_trips_through_json(runs, data):
    for run in runs:
        record = RunFolder(run.path).record()
        assert record == run.record
        assert RunConfig.from_dict(json.loads(json.dumps(record.to_dict()))) == record
        assert record.seeds == [0, 1] and record.dataset.steps == data.num_steps
        assert record.dataset.sha256 == fingerprint(data) and record.config == run.config
    with pytest.raises(ConfigError, match="x.json is not a tether run config"):
        RunConfig.from_dict({"algo": "bc"}, "x.json")


def test_a_runs_policy_acts_gives_probabilities_and_exports(runs, data, tmp_path):
    bc = runs[0]
    policy = bc.policy(1)
    obs = data.observations[:5]
    assert policy.name == "bc/seed1"
    assert np.array_equal(policy.act(obs), bc.act(obs)[1])
    assert policy.act(obs[0]) == bc.act(obs)[1][0]
    assert np.allclose(policy.probs(obs).sum(axis=1), 1.0)
    written = policy.export(tmp_path / "bc.npz")
    assert written.seed == 1 and written.format == "numpy"
    with pytest.raises(ConfigError, match="has no seed 7; its seeds are 0, 1"):
        bc.policy(7)


def test_ope_and_the_gate_take_runs_and_name_them_uniquely(runs, data, tmp_path):
    twin = tether.train(data, BC(**SMALL), seeds=1, **FAST)  # in memory: named by its algorithm
    ev = tether.ope.evaluate([*runs, twin, twin], data, "wis", bootstrap=10)
    assert [p.name for p in ev.policies] == ["bc/seed0", "bc/seed1", "cql/seed0", "cql/seed1",
                                             "bc-2/seed0", "bc-3/seed0"]
    gate = dict(method="fqe", fqe_steps=100, fqe_bootstrap=3)
    rec = tether.recommend(runs, data, margin=-1e9, **gate)  # a margin any candidate passes
    assert rec.deploy and rec.policy is not None and rec.policy.name == rec.choice, rec.reason
    out = rec.policy.export(tmp_path / "chosen.onnx")  # three lines: recommend, .policy, .export
    assert out.format == "onnx" and out.seed == rec.policy.seed
    kept = tether.ope.decide(rec.evaluation, method="fqe", margin=1e9)
    assert not kept.deploy and kept.policy is None


def test_wrong_input_from_python_is_the_clis_error(data):
    with pytest.raises(tether.DatasetError):
        tether.load("no-such-file.parquet")
    assert data.action_space == Discrete(2)


@pytest.mark.parametrize(("call", "says"), [
    (lambda d, r: tether.train(d, "bc", **{**FAST, "seed": -1}), "seed must be an integer in [0, 4294967295], got -1"),
    (lambda d, r: tether.train(d, "bc", **{**FAST, "seeds": 0}), "seeds must be an integer >= 1, got 0"),
    (lambda d, r: tether.train(d, "bc", **{**FAST, "checkpoint_every": "x"}), "checkpoint_every must be"),
    (lambda d, r: tether.evaluate(r[0], "CartPole-v1", seed=-1), "seed must be an integer in [0, 4294967295]"),
    (lambda d, r: tether.evaluate(r[0], "CartPole-v1", episodes=0), "episodes must be an integer >= 1"),
    (lambda d, r: tether.evaluate(r[0], "CartPole-v1", max_steps=2.5), "max_steps must be"),
    (lambda d, r: tether.recommend(r, d, margin=float("nan")), "margin must be a finite number"),
    (lambda d, r: tether.recommend(r, d, bootstrap=-1), "bootstrap must be an integer >= 0, got -1"),
    (lambda d, r: tether.recommend(r, d, confidence=1.0), "confidence must be a number in [0.5, 0.999]"),
    (lambda d, r: tether.recommend(r, d, fqe_steps=0), "fqe_steps must be an integer >= 1"),
    (lambda d, r: tether.recommend(r, d, gamma=1.5), "gamma must be a number in (0, 1]"),
    (lambda d, r: tether.recommend(r, d, episodes=0, env_id="CartPole-v1"), "episodes must be"),
    (lambda d, r: tether.recommend(r, d, smoothing=-0.1), "smoothing must be a number in [0, 10]"),
    (lambda d, r: tether.ope.evaluate(r, d, "is", seed=-3), "seed must be an integer in [0, 4294967295]"),
])
def test_the_functions_check_the_domains_the_command_does(call, says, data, runs):
    """The same domains as the CLI's click ranges (tether.domains.ARGUMENTS), as one ConfigError."""
    with pytest.raises(ConfigError) as e:
        call(data, runs)
    assert says in str(e.value) and "\n" not in str(e.value)


def test_evaluate_takes_the_environment_the_dataset_names(data, runs):
    returns = tether.evaluate(runs[0].path, episodes=1)  # a run folder, and no env_id
    assert returns.env_id == "CartPole-v1" and returns.returns.shape == (2, 1)
    unnamed = tether.train(data.with_metadata(env_id=None), BC(**SMALL), **FAST)
    with pytest.raises(ConfigError, match="names no environment .*--env"):
        tether.evaluate(unnamed)
