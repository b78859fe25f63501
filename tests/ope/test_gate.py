"""The deployment gate on the lesson's two-state MDP, its calibration rule, selection metrics, and
bad input."""

import dataclasses
import json

import numpy as np
import pytest

from helpers import assert_one_line_error, run_cli
from tether.data import Box, Dataset, Discrete
from tether.envs import two_state as ts
from tether.ope import (
    FunctionPolicy,
    OPEError,
    TabularPolicy,
    behavior_of,
    calibration,
    decide,
    estimate,
    evaluate,
    recommend,
)
from tether.ope.core import vet
from tether.ope.selection import compare, ranks, regret_at_k, spearman

CONSERVATIVE = np.array([[1.0, 0.0], [1.0, 0.0]])
NAIVE = np.array([[1.0, 0.0], [0.0, 1.0]])
SMALL_FQE = {"fqe_steps": 500, "fqe_config": {"hidden": (32, 32)}}  # 2-step episodes: converged to 1e-5
# a coverage table of our own, so that these tests do not hang on what the benchmark last measured:
# model and fqe calibrated for tabular data, wis measured to undercover, wdr on too few cases
KNOWN = {"tabular": {"model": (0.97, 100), "fqe": (0.96, 60), "wis": (0.70, 100), "wdr": (0.95, 12)},
         "features": {"fqe": (0.95, 50)}, "continuous": {}}


@pytest.fixture
def known_coverage(monkeypatch):
    monkeypatch.setattr(calibration, "COVERAGE", KNOWN)


@pytest.fixture(scope="module")
def data():
    return ts.dataset(100, 0)


@pytest.fixture(scope="module")
def two_state_evaluation(data):
    return evaluate([TabularPolicy(NAIVE, "naive"), TabularPolicy(CONSERVATIVE, "conservative")], data,
                    "all", bootstrap=200, **SMALL_FQE)


@pytest.mark.parametrize("method", ["wdr", "model", "wis", "fqe"])
def test_gate_refuses_naive_and_passes_conservative(two_state_evaluation, method):
    ev = two_state_evaluation
    if method == "fqe":  # FQE's own interval: a t interval on the spread of 10 refits (the default)
        e = ev.policies[1].estimates["fqe"]
        assert e.details["refits"] == 10 and "10 FQE refits" in e.details["interval"]
    r = decide(ev, method=method, calibrated_only=False)  # the gate's mechanics, whatever is calibrated
    naive, cons = r.candidates
    assert not naive["passed"] and "cannot support" in naive["why"]
    assert cons["passed"] and cons["lower"] > r.behavior_value
    assert r.choice == "conservative" and r.deploy
    assert "Deploy conservative" in r.reason and f"{r.behavior_value:.4g}" in r.reason


def test_gate_alone_with_naive_keeps_the_behaviour(data, known_coverage):
    r = recommend([TabularPolicy(NAIVE, "naive")], data, method="model")
    assert r.choice is None and not r.deploy
    assert r.reason.startswith("Keep the behaviour policy") and "0.8744" in r.reason
    d = r.to_dict()
    assert d["keep_behavior"] and d["candidates"][0]["supported"] is False


def test_gate_refuses_an_estimate_the_rewards_cannot_produce(two_state_evaluation):
    import copy
    import dataclasses

    ev = copy.deepcopy(two_state_evaluation)
    assert ev.value_range == pytest.approx((0.0, 10.0))
    cons = ev.policies[1]
    # every estimator vets its estimate (tether.ope.core.vet) before the gate reads it
    wdr = cons.estimates["wdr"]
    within = vet(dataclasses.replace(wdr, value=10.05, lower=9.9, upper=10.09), ev.value_range)
    assert within.supported and within.value == 10.05  # inside the 1 % slack of the range
    beyond = vet(dataclasses.replace(wdr, value=10.5, lower=10.2, upper=10.8), ev.value_range)
    assert not beyond.supported and beyond.value is None
    assert beyond.details["unsupported_value"] == 10.5 and beyond.details["unsupported_interval"] == [10.2, 10.8]
    cons.estimates["wdr"] = beyond
    r = decide(ev, method="wdr", calibrated_only=False)
    assert r.choice is None and "outside the values 0 to 10 the rewards allow" in r.candidates[1]["why"]


def test_gate_margin_and_hcope(two_state_evaluation):
    r = decide(two_state_evaluation, method="wdr", margin=0.05, calibrated_only=False)  # 0.9 − 0.874 < 0.05
    assert r.choice is None and "by 0.05" in r.reason
    r = decide(two_state_evaluation, method="wdr", margin=0.02, calibrated_only=False)
    assert r.choice == "conservative"
    r = decide(two_state_evaluation, method="is", bound="hcope")
    assert r.choice is None  # 100 episodes are too few for a concentration bound this tight
    with pytest.raises(OPEError, match="hcope"):
        decide(two_state_evaluation, method="wdr", bound="hcope")


def test_naive_estimates_far_below_or_unsupported(two_state_evaluation):
    ev = two_state_evaluation
    naive = ev.policies[0].estimates
    base = ev.behavior.value
    for m, e in naive.items():
        assert (not e.supported) or e.value < base - 0.8, (m, e)
    assert sum(e.supported for e in naive.values()) == 0
    for m in ("pdis", "cwpdis"):  # 0, far below, and refused: no episode keeps its weight to the horizon
        e = naive[m]
        assert e.details["unsupported_value"] == 0.0 and e.details["ess_basis"] == 0.0, (m, e)
        assert "weights are worth 0" in e.unsupported
    cons = ev.policies[1].estimates
    assert all(e.supported and e.value == pytest.approx(0.9, abs=0.03) for e in cons.values())


def test_selection_metrics():
    assert list(ranks([3.0, 1.0, 2.0, 2.0])) == [3.0, 0.0, 1.5, 1.5]
    assert spearman([1, 2, 3], [10, 20, 30]) == pytest.approx(1.0)
    assert spearman([1, 2, 3], [30, 20, 10]) == pytest.approx(-1.0)
    assert spearman([1, 1, 1], [1, 2, 3]) is None
    true = [5.0, 9.0, 7.0]
    assert regret_at_k([0.3, 0.1, 0.2], true, 1) == pytest.approx(4.0)  # picks policy 0 (5) not 9
    assert regret_at_k([0.3, 0.1, 0.2], true, 2) == pytest.approx(2.0)
    assert regret_at_k([0.3, 0.1, 0.2], true, 3) == 0.0
    c = compare(["a", "b", "c"], [0.3, None, 0.2], true, k=2)
    assert c["ranking"] == ["a", "c", "b"] and c["regret@1"] == pytest.approx(4.0)
    assert c["normalized_regret@1"] == pytest.approx(1.0)


# ---------------------------------------------------------------------- bad input


def test_mismatched_action_space_is_refused(data):
    three = TabularPolicy(np.full((2, 3), 1 / 3))
    with pytest.raises(OPEError, match="action space"):
        estimate(three, data, "wis")


def test_discrete_policy_on_continuous_actions_is_refused(tiny_continuous):
    pol = FunctionPolicy(lambda o: np.ones((len(o), 1)), 1)
    with pytest.raises(OPEError, match="continuous actions but the policy gives no action distribution"):
        estimate(pol, tiny_continuous, "wis")


def test_zero_behaviour_probability_is_refused(data):
    probs = np.where(np.arange(data.num_steps) == 3, 0.0, 0.5).astype(np.float32)
    broken = dataclasses.replace(data, behavior_probs=probs)  # what validate() would refuse
    with pytest.raises(OPEError, match="probability of the logged action is 0.0 at 1 rows.*first at row 3"):
        behavior_of(broken, "logged")


def test_bad_policy_probabilities_are_refused(data):
    nan = FunctionPolicy(lambda o: np.full((len(o), 2), np.nan), 2)
    with pytest.raises(OPEError, match="not a distribution"):
        estimate(nan, data, "pdis")


def test_missing_gamma_and_unknown_method(data):
    no_gamma = dataclasses.replace(data, metadata={})
    with pytest.raises(OPEError, match="no gamma"):
        estimate(TabularPolicy(CONSERVATIVE), no_gamma, "wis")
    with pytest.raises(OPEError, match="unknown OPE method"):
        estimate(TabularPolicy(CONSERVATIVE), data, "magic")


def test_model_refuses_non_tabular_data():
    rng = np.random.default_rng(0)
    n = 200  # 40 episodes of 5 steps: the weights (all 1) are worth 40 episodes, at least MIN_ESS
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    nxt = np.concatenate([obs[1:], rng.normal(size=(1, 3))]).astype(np.float32)
    term = (np.arange(n) % 5) == 4
    ds = Dataset.from_transitions(obs, rng.integers(0, 2, n), rng.uniform(0, 1, n), nxt, term, np.zeros(n, bool),
                                  Discrete(2), behavior_probs=np.full(n, 0.5), metadata={"gamma": 0.9})
    uniform = FunctionPolicy(lambda o: np.full((len(o), 2), 0.5), 2)
    with pytest.raises(OPEError, match="tabular"):
        estimate(uniform, ds, "model")
    # the overlap check's BC model of π̂_b(·|s) (on these features; the weights use the logged 0.5):
    # 300 updates instead of evaluate's 3 000, the rest as evaluate builds it
    ev = evaluate([uniform], ds, ["wis", "model"], behavior=behavior_of(ds, "auto", bc_steps=300))
    assert ev.data_kind == "features" and ev.behavior_model.startswith("logged")
    wis = ev.policies[0].estimates["wis"]
    assert wis.details["ess_basis"] == pytest.approx(40.0)
    assert wis.value == pytest.approx(ds.discounted_returns(0.9).mean())
    assert not ev.policies[0].estimates["model"].supported


def test_box_space_policy_against_discrete_data(data):
    class BoxPolicy:
        action_space = Box((-1.0,), (1.0,))

        def action_probs(self, obs):
            return np.ones((len(obs), 1))

    with pytest.raises(OPEError, match="action space"):
        evaluate([BoxPolicy()], data, ["wis"])


def test_overflowing_weights_are_unsupported_not_nan():
    # 400 steps with ratio 10 each: the product is 1e400, beyond float64
    n = 400
    obs = np.zeros((n, 1), np.float32)
    term = np.zeros(n, bool)
    term[-1] = True
    ds = Dataset.from_transitions(obs, np.zeros(n, np.int64), np.ones(n), obs, term, np.zeros(n, bool),
                                  Discrete(2), behavior_probs=np.full(n, 0.1), metadata={"gamma": 0.99})
    always0 = FunctionPolicy(lambda o: np.tile([1.0, 0.0], (len(o), 1)), 2)
    ev = evaluate([always0], ds, ["is", "pdis", "wis", "cwpdis"], behavior="logged", bootstrap=10)
    for m, e in ev.policies[0].estimates.items():
        assert not e.supported and "overflow" in e.unsupported, m
        assert "NaN" not in str(e.to_dict()) and "nan" not in str(e.to_dict())


def test_diverged_fqe_is_refused(data):
    from tether.ope import fqe as fqe_mod

    pol = TabularPolicy(CONSERVATIVE)
    fitted = fqe_mod.fit([pol], data, steps=200, batch_size=32, config={"hidden": (8,)})
    pi = pol.action_probs(data.observations)
    assert fqe_mod.divergence(fitted, 0, data, pi) is None
    assert fqe_mod.value_range(data, 0.9) == pytest.approx((0.0, 10.0))  # −10 is never logged
    fitted.q[0] = fitted.q[0] + 1e4  # what a diverging regression leaves behind
    assert "FQE diverged" in fqe_mod.divergence(fitted, 0, data, pi)


def test_near_zero_estimated_probabilities_warn_and_say_which_model():
    n = 2000  # one state, one-step episodes; action 1 logged once: counted probability 0.0005
    obs = np.ones((n, 1), np.float32)
    actions = np.zeros(n, np.int64)
    actions[7] = 1
    ds = Dataset.from_transitions(obs, actions, np.ones(n), np.zeros((n, 1)), np.ones(n, bool),
                                  np.zeros(n, bool), Discrete(2), metadata={"gamma": 0.9})
    ev = evaluate([FunctionPolicy(lambda o: np.full((len(o), 2), 0.5), 2, "uniform")], ds, ["is", "wis"])
    assert ev.behavior_model.startswith("estimated: action frequencies")
    assert any("below 0.001" in w and "exceed 1000" in w for w in ev.warnings)
    e = ev.policies[0].estimates["wis"]
    assert e.details["unsupported_value"] == pytest.approx(1.0) and e.details["max_weight"] == pytest.approx(1000.0)
    # one weight of 1000 against 1999 of 0.5: worth 4 episodes of 2000, so not evidence
    assert not e.supported and e.details["ess_basis"] == pytest.approx(4.0, abs=0.01)
    assert "weights are worth 4" in e.unsupported


# ---------------------------------------------------------------------- calibration


def test_an_uncalibrated_method_is_refused_in_one_line_naming_an_alternative(two_state_evaluation, known_coverage):
    ev = two_state_evaluation
    assert ev.data_kind == "tabular"
    assert decide(ev, method="model").choice == "conservative"  # calibrated: the gate decides
    with pytest.raises(OPEError) as measured_low:
        decide(ev, method="wis")
    words = str(measured_low.value)
    assert "\n" not in words and "wis's 95% intervals covered the true value in 70% of 100 cases" in words
    assert words.endswith("use model or fqe")  # the calibrated ones, best covered first
    with pytest.raises(OPEError, match="70% of 100 cases"):  # measured below the floor: never allowed
        decide(ev, method="wis", allow_unmeasured=True)
    with pytest.raises(OPEError, match="only 12 supported estimates.*fewer than the 30"):
        decide(ev, method="wdr")
    assert decide(ev, method="wdr", allow_unmeasured=True).choice == "conservative"
    with pytest.raises(OPEError, match="pdis's intervals have not been shown to cover.*; use model or fqe"):
        decide(ev, method="pdis")
    r = decide(ev, method="pdis", allow_unmeasured=True)  # allowed; its lower bound 0.775 is below 0.874
    assert r.choice is None and "below the behaviour's" in r.candidates[1]["why"]
    assert decide(ev, method="is", bound="hcope").choice is None  # HCOPE's bound holds by construction


def test_with_nothing_calibrated_the_refusal_says_so(two_state_evaluation, monkeypatch):
    monkeypatch.setattr(calibration, "COVERAGE", {"tabular": {}, "features": {}, "continuous": {}})
    with pytest.raises(OPEError, match="no estimator has been shown to cover on this kind of data"):
        decide(two_state_evaluation, method="model")


def test_recommend_refuses_an_uncalibrated_method_before_fitting_anything(data, known_coverage, monkeypatch):
    from tether.ope import gate

    policies = [TabularPolicy(CONSERVATIVE, "conservative")]
    r = recommend(policies, data, method="wdr", allow_unmeasured=True, **SMALL_FQE)  # unmeasured enough: allowed
    assert r.choice == "conservative" and r.method == "wdr"

    def fitted(*args, **kwargs):
        raise AssertionError("recommend evaluated before refusing the method")

    monkeypatch.setattr(gate, "evaluate", fitted)
    with pytest.raises(OPEError, match="wis's 95% intervals covered .*; use model or fqe$"):
        recommend(policies, data, method="wis")
    with pytest.raises(OPEError, match="70% of 100 cases"):
        recommend(policies, data, method="wis", allow_unmeasured=True)
    with pytest.raises(OPEError, match="only 12 supported estimates"):
        recommend(policies, data, method="wdr")


@pytest.fixture(scope="module")
def run_files(tmp_path_factory, data):
    from tether.engine import train

    root = tmp_path_factory.mktemp("gate-cli")
    data.save(root / "two.parquet")
    train(data, "bc", {"hidden": (8,)}, steps=100, batch_size=32, chunk_size=100, out=root / "bc", progress=False,
          diagnostics=False)
    return root


def test_cli_recommend_refuses_an_uncalibrated_method_in_one_line(run_files, known_coverage, monkeypatch):
    from tether.ope import gate

    base = ["recommend", run_files / "bc", "--dataset", run_files / "two.parquet", "--bootstrap", "20",
            "--fqe-steps", "500"]
    ok = run_cli(*base, "--method", "wdr", "--allow-unmeasured")
    assert ok.returncode == 0 and "RECOMMEND" in ok.stdout, ok.stderr
    default = run_cli(*base, "--json", "-")  # no --method: the first calibrated, wdr's 12 cases skipped
    assert default.returncode == 0 and json.loads(default.stdout)["method"] == "model", default.stderr

    def fitted(*args, **kwargs):
        raise AssertionError("tether recommend evaluated before refusing the method")

    monkeypatch.setattr(gate, "evaluate", fitted)  # a refusal must come before any estimate is fitted
    assert_one_line_error(run_cli(*base, "--method", "wis"), "tether: error: wis's 95% intervals covered",
                          "70% of 100 cases", "use model or fqe")
    assert_one_line_error(run_cli(*base, "--method", "wis", "--allow-unmeasured"), "70% of 100 cases")
    assert_one_line_error(run_cli(*base, "--method", "wdr"), "only 12 supported estimates", "use model or fqe")


def test_cli_fit_with_an_uncalibrated_method_is_one_line(run_files, known_coverage, tmp_path):
    out = tmp_path / "fit"
    assert_one_line_error(run_cli("fit", run_files / "two.parquet", "--method", "wis", "--out", out),
                          "--method wis: wis's 95% intervals covered the true value in 70% of 100 cases",
                          "use model or fqe")
    assert not out.exists()  # refused before anything was written or trained
