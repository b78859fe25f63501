"""The extrapolation monitors and the divergence alarm: exact pieces, the rule, and the engine."""

import json

import numpy as np
import pytest

from tether import diagnostics as diag
from tether.data.audit import value_range
from tether.data.registry import load_any
from tether.engine import Run, train
from tether.envs import suite


def test_value_range_is_the_set_of_possible_returns():
    assert value_range(0.0, 1.0, 0.9) == pytest.approx((0.0, 10.0))
    assert value_range(1.0, 1.0, 0.99) == pytest.approx((1.0, 100.0))  # a terminal may end it at once
    assert value_range(-1.0, 0.0, 0.99) == pytest.approx((-100.0, 0.0))
    assert value_range(-2.0, -1.0, 0.5) == pytest.approx((-4.0, -1.0))
    assert value_range(-1.0, 2.0, 1.0, horizon=10) == pytest.approx((-10.0, 20.0))
    assert value_range(0.0, 1.0, 1.0) == (-np.inf, np.inf)


def test_discounted_returns_and_which_are_whole(tiny_discrete):
    g, known = diag.discounted_returns(tiny_discrete, 0.5)
    # episode 0-2 terminates: rewards 1, 0, 2; episode 3-4 times out: −1, 0.5; 5-6 is cut: 0, 3
    np.testing.assert_allclose(g, [1.5, 1.0, 2.0, -0.75, 0.5, 1.5, 3.0])
    assert known.tolist() == [True, True, True, False, False, False, False]
    _, known = diag.discounted_returns(tiny_discrete, 0.001)  # γ² ≤ 0.01: the cut tail is negligible
    assert known.tolist() == [True] * 7


def _line(step, seed=0, above=0.0, gap=0.0):
    return {"step": step, "seed": seed, "q_above_bound": above, "ood_gap": gap, "q_max": 1.0}


def test_alarm_fires_on_values_above_the_bound_once_per_seed():
    alarm = diag.Alarm(scale=100.0)
    assert alarm.observe(_line(1000, above=0.01)) is None  # exactly at the allowed share
    fired = alarm.observe(_line(2000, above=0.2))
    assert fired["step"] == 2000 and "above the value bound" in fired["reason"]
    assert alarm.observe(_line(3000, above=0.5)) is None  # already fired
    assert alarm.observe(_line(3000, seed=1)) is None and set(alarm.fired) == {0}
    assert alarm.observe({"step": 1, "seed": 2, "loss": 1.0}) is None  # bc: nothing to judge


def test_a_non_finite_metric_is_a_divergence_whatever_the_bound_says():
    alarm = diag.Alarm(scale=100.0)
    # a NaN Q compares false with the bound, so no Q counts as above it: the NaN itself fires
    fired = alarm.observe({**_line(1000), "loss": float("nan"), "q_data": float("nan")})
    assert fired["reason"] == "non-finite metrics: loss nan, q_data nan"
    assert alarm.observe({"step": 1, "seed": 1, "loss": float("inf")})["reason"] == "non-finite metrics: loss inf"
    # one action only: no other action to take a max over, so the OOD terms are −inf by construction
    single = {**_line(1000, seed=2), "q_ood": -np.inf, "ood_gap": -np.inf, "probe_q_ood": -np.inf}
    assert alarm.observe(single) is None
    assert alarm.observe({**_line(2000, seed=2), "q_data": -np.inf})["reason"] == "non-finite metrics: q_data -inf"


def test_a_run_that_goes_nan_fires_the_alarm(tiny_discrete, tmp_path):
    """learning_rate=1e30 is in its domain (finite, > 0) and blows every parameter up within the
    first chunk: the alarm fires on the non-finite metrics, for an algorithm with values and for
    bc without, and the command line says so instead of "no divergence alarm"."""
    for name in ("dqn", "bc"):
        run = train(tiny_discrete, name, {"hidden": (8,), "learning_rate": 1e30}, steps=20, chunk_size=10,
                    batch_size=4, progress=False)
        assert not np.isfinite(run.metrics[-1]["loss"]), name
        fired = run.diagnostics["alarm"]["0"]
        assert fired["step"] == 10 and fired["reason"].startswith("non-finite metrics: "), (name, fired)
    from helpers import run_cli

    path = tmp_path / "tiny.parquet"
    tiny_discrete.save(path)
    argv = ["train", "--algo", "dqn", "--dataset", path, "--steps", 20, "--chunk-size", 10, "--batch-size", 4,
            "--set", "hidden=8", "--set", "learning_rate=1e30"]
    proc = run_cli(*argv, "--out", tmp_path / "run")
    assert proc.returncode == 0, proc.stderr
    assert "non-finite metrics: loss" in proc.stdout and "no divergence alarm" not in proc.stdout
    off = run_cli(*argv, "--out", tmp_path / "off", "--no-diagnostics")
    assert off.returncode == 0, off.stderr
    assert "non-finite metrics: loss" in off.stdout and "diagnostics off: no alarm" in off.stdout


def test_alarm_fires_on_a_sustained_ood_gap_rise_only():
    rising = [1, 4, 9, 15, 22, 30]  # scale 100: > 10 rise, > 10 level, rising at every check
    alarm = diag.Alarm(scale=100.0)
    steps = [alarm.observe(_line(1000 * (i + 1), gap=g)) for i, g in enumerate(rising)]
    assert [s is not None for s in steps] == [False, False, False, False, True, False]
    assert "OOD gap grew from 1 to 22" in alarm.fired[0]["reason"]
    for gaps in ([20, 25, 20, 25, 20, 25, 20], [1, 2, 3, 4, 5, 6, 7], [30, 29, 28, 27, 26, 25]):
        quiet = diag.Alarm(scale=100.0)  # noisy-flat, rising but small, high but shrinking
        assert all(quiet.observe(_line(i, gap=g)) is None for i, g in enumerate(gaps)), gaps


def test_monitor_measures_every_seed_on_the_probe(tiny_discrete):
    from tether import algos
    from tether.algos.core import Spec
    from tether.engine import Settings, init_states

    algo = algos.get("dqn")
    cfg = algo.make_config({"hidden": (8,)})
    spec = Spec(tiny_discrete.obs_dim, tiny_discrete.action_space)
    monitor = diag.make_monitor(algo, cfg, spec, tiny_discrete, k=3)
    assert monitor.info["probe_states"] == 7 and monitor.info["neighbours"] == 3
    assert monitor.bound == pytest.approx((-1.0 / 0.01, 3.0 / 0.01))
    states = init_states(algo, spec, cfg, Settings(steps=1, seeds=3))
    out = monitor.check(states)
    assert set(out) == {"q_above_bound", "q_below_bound", "ood_gap", "probe_q_data", "probe_q_ood",
                        "q_max", "overestimation", "policy_unsupported"}
    for key, value in out.items():
        assert value.shape == (3,) and np.isfinite(value).all(), key
    assert (out["q_above_bound"] == 0).all()  # untrained nets output small values
    # overestimation: Q at the logged action minus the observed return, over the terminating
    # episode's rows only (returns 2.9602, 1.98, 2 at γ = 0.99)
    q = Run(algo, cfg, spec, Settings(steps=1, seeds=3), states, 0).q_values(tiny_discrete.observations)
    q_logged = q[:, np.arange(3), tiny_discrete.actions[:3]]
    np.testing.assert_allclose(out["overestimation"], (q_logged - [2.9602, 1.98, 2.0]).mean(axis=1), rtol=1e-5)
    others = [[a for a in range(3) if a != b] for b in tiny_discrete.actions]
    gap = [q[:, i, o].max(axis=-1) - q[:, i, tiny_discrete.actions[i]] for i, o in enumerate(others)]
    np.testing.assert_allclose(out["ood_gap"], np.mean(gap, axis=0), rtol=1e-5, atol=1e-6)


# The short-horizon version of the lesson's CartPole claim: γ = 0.9 and a target copy every 250
# updates make the naive backup reach (and cross) the bound in a few thousand updates.
SHORT = {"hidden": (64, 64), "gamma": 0.9}
# naive DQN that diverges within 2 000 updates (its alarm fired at 1 500 in both seeds): small
# networks and a target copied every 100 updates
DIVERGING = {"hidden": (32, 32), "gamma": 0.9, "target_update_period": 100}
# The divergence runs below train it at batch 32 on the first 20 000 steps of the same set: its
# alarm fires at 1 500 in both seeds there too (as at batch 256, and on the whole set), and the
# monitor's neighbour search over the data, once per run, costs a fifth.
FAST = {"batch_size": 32}


@pytest.fixture(scope="module")
def narrow():
    return load_any("cartpole-narrow-v0")


@pytest.fixture(scope="module")
def small_narrow():
    """cartpole-narrow-v0's generation cut at 20 000 steps (40 whole episodes): a fifth of the
    whole set's generation time."""
    return suite.generate("cartpole-narrow-v0", steps=20_000)


@pytest.mark.slow  # learning quality: four algorithms, 3 000 updates, two seeds each (about a minute)
def test_alarm_fires_for_naive_dqn_and_not_for_the_fixes(narrow):
    period = {"target_update_period": 250}
    configs = {"dqn": {**SHORT, **period}, "cql": {**SHORT, **period}, "iql": SHORT, "bc": {"hidden": (64, 64)}}
    runs = {name: train(narrow, name, cfg, steps=3000, seeds=2, chunk_size=500, progress=False)
            for name, cfg in configs.items()}
    assert sorted(runs["dqn"].diagnostics["fired"]) == [0, 1]
    for name in ("cql", "iql", "bc"):
        assert runs[name].diagnostics["fired"] == [], (name, runs[name].diagnostics["alarm"])
    last = {n: [m for m in r.metrics if m["step"] == 3000] for n, r in runs.items()}
    # the naive policy goes where the data is thin; the fixes stay where it is thick
    assert min(m["policy_unsupported"] for m in last["dqn"]) > 0.2
    for name in ("cql", "iql", "bc"):
        assert max(m["policy_unsupported"] for m in last[name]) < 0.05, name


def test_stop_on_divergence_keeps_the_last_healthy_state(small_narrow, tmp_path):
    narrow, cfg = small_narrow, DIVERGING
    run = train(narrow, "dqn", cfg, steps=6000, seeds=2, chunk_size=500, checkpoint_every=500,
                out=tmp_path / "run", stop_on_divergence=True, progress=False, **FAST)
    stopped = run.diagnostics["stopped"]
    first = min(a["step"] for a in run.diagnostics["alarm"].values() if a)
    assert stopped["step"] == first and stopped["kept_step"] == first - 500 and run.step == first - 500
    saved = json.loads((tmp_path / "run" / "diagnostics.json").read_text())
    assert saved["stopped"] == stopped
    loaded = Run.load(tmp_path / "run")
    assert loaded.step == first - 500
    ckpts = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir())
    assert ckpts[-1] == f"step_{first - 500:010d}.msgpack"
    # the kept parameters are the ones an uninterrupted run had at that step
    plain = train(narrow, "dqn", cfg, steps=first - 500, seeds=2, chunk_size=500, progress=False, **FAST)
    for a, b in zip(jax_leaves(loaded.state), jax_leaves(plain.state), strict=True):
        np.testing.assert_array_equal(a, b)
    # the metrics keep the chunk that fired: it is the evidence
    assert max(m["step"] for m in loaded.metrics) == first


def jax_leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_resumed_run_rebuilds_the_same_alarm(small_narrow, tmp_path):
    narrow, cfg = small_narrow, DIVERGING
    whole = train(narrow, "dqn", cfg, steps=2000, seeds=1, chunk_size=500, progress=False, **FAST)
    train(narrow, "dqn", cfg, steps=1000, seeds=1, chunk_size=500, out=tmp_path / "r", progress=False, **FAST)
    resumed = train(narrow, "dqn", cfg, steps=2000, seeds=1, chunk_size=500, out=tmp_path / "r",
                    resume=True, progress=False, **FAST)
    assert resumed.diagnostics["alarm"] == whole.diagnostics["alarm"]
    assert whole.diagnostics["fired"] == [0]


def test_diagnostics_can_be_switched_off(tiny_discrete, tmp_path):
    run = train(tiny_discrete, "dqn", {"hidden": (8,)}, steps=20, chunk_size=10, out=tmp_path / "r",
                diagnostics=False, progress=False)
    assert run.diagnostics is None and not (tmp_path / "r" / "diagnostics.json").exists()
    assert "ood_gap" not in run.metrics[-1]


@pytest.mark.slow
def test_alarm_on_the_lessons_own_runs(narrow):
    """The lesson's default CartPole setting (64×64, 25k updates, 5 seeds): dqn's alarm fires in
    every seed, and never for cql, iql or bc on the same data."""
    from tether.lesson import CARTPOLE_CONFIG, MODES

    steps, seeds = MODES["default"].steps, MODES["default"].seeds
    for name in ("dqn", "cql", "iql", "bc"):
        run = train(narrow, name, CARTPOLE_CONFIG, steps=steps, seeds=seeds, progress=False)
        fired = run.diagnostics["fired"]
        assert fired == (list(range(seeds)) if name == "dqn" else []), (name, run.diagnostics["alarm"])
