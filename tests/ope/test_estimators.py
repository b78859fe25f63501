"""Exactness of the estimators where the truth is a linear solve: the lesson's two-state MDP and
seeded random MDPs (unbiasedness over many datasets, convergence with more data, coverage)."""

import numpy as np
import pytest

from helpers import one_state
from tether.algos import tabular
from tether.envs import two_state as ts
from tether.ope import (
    TabularPolicy,
    behavior_value,
    dr,
    effective_sample_size,
    estimate,
    fqe,
    importance,
    model,
)
from tether.ope.core import MIN_ESS
from tether.ope.inputs import prepare

CONSERVATIVE = np.array([[1.0, 0.0], [1.0, 0.0]])  # a1 everywhere: only what the data shows
NAIVE = np.array([[1.0, 0.0], [0.0, 1.0]])  # the greedy policy of naive Q-iteration: a2 at s2
SMALL_FQE = {"hidden": (32, 32)}


@pytest.fixture(scope="module")
def two_state_data():
    return ts.dataset(100, 0)


def test_naive_q_iteration_gives_the_naive_policy(two_state_data):
    d = two_state_data
    s, s_next = np.argmax(d.observations, 1), np.argmax(d.next_observations, 1)
    q_init = np.zeros((2, 2))
    q_init[ts.S2, ts.A2] = 5.0
    q, _ = tabular.offline_q_iteration(s, d.actions, d.rewards.astype(float), s_next, d.terminals,
                                       q_init, ts.GAMMA)
    assert np.array_equal(tabular.greedy(q), NAIVE)


def test_two_state_conservative_is_exact(two_state_data):
    pol = TabularPolicy(CONSERVATIVE)
    inp = prepare(pol, two_state_data)
    assert inp.behavior.source == "counts"  # no behavior_probs logged: counts on tabular data
    # every episode the policy could produce returns exactly γ: the weighted estimators are exact
    for m in ("wis", "cwpdis"):
        e = importance.from_inputs(m, inp)
        assert e.value == pytest.approx(0.9, abs=1e-12) and e.lower == pytest.approx(0.9, abs=1e-12)
    e = model.estimate(pol, two_state_data)
    assert e.value == pytest.approx(0.9, abs=1e-12)
    # trajectory IS: the share of episodes starting with a1, over the counted p(a1 | s1)
    n_a1 = int((two_state_data.actions[two_state_data.episode_starts] == ts.A1).sum())
    at_s1 = np.argmax(two_state_data.observations, 1) == ts.S1
    p_a1 = int((two_state_data.actions[at_s1] == ts.A1).sum()) / int(at_s1.sum())
    assert importance.from_inputs("is", inp).value == pytest.approx(0.9 * n_a1 / 100 / p_a1)


def test_behavior_on_its_own_data_is_the_observed_return(two_state_data):
    pol = TabularPolicy(ts.BEHAVIOR)
    inp = prepare(pol, two_state_data, behavior="counts")
    observed = behavior_value(two_state_data).value
    assert importance.from_inputs("wis", inp).value == pytest.approx(observed, rel=1e-2)
    # the count model's value is the behaviour's exact value in the estimated MDP, near the truth
    truth = tabular.policy_evaluation(ts.mdp(), ts.BEHAVIOR)[ts.S1]
    assert model.estimate(pol, two_state_data).value == pytest.approx(truth, abs=0.02)


def test_two_state_naive_is_unsupported_or_far_below(two_state_data):
    pol = TabularPolicy(NAIVE)
    inp = prepare(pol, two_state_data)
    assert inp.overlap["unsupported_mass"] == pytest.approx(100 / 229)
    behavior = behavior_value(two_state_data).value
    for m in ("is", "wis"):
        e = importance.from_inputs(m, inp)
        assert not e.supported and "no overlap" in e.unsupported and e.value is None
    for m in ("pdis", "cwpdis"):  # the reward at s2 is never reached with weight: 0, far below ...
        e = importance.from_inputs(m, inp)
        v = e.details["unsupported_value"]
        assert v == 0.0 and v < behavior - 0.8
        assert any("never took" in w for w in e.warnings)
        # ... and refused: no episode keeps its weight to the horizon
        assert not e.supported and e.value is None and e.details["ess_basis"] == 0.0
        assert "weights are worth 0" in e.unsupported
    m = model.estimate(pol, two_state_data)
    assert not m.supported and "[0.0, 1.0], action 1" in m.unsupported
    q = np.zeros((two_state_data.num_steps, 2))
    assert not dr.from_inputs("wdr", inp, q).supported


def test_fqe_on_the_engine_matches_the_count_model(two_state_data):
    pols = [TabularPolicy(CONSERVATIVE), TabularPolicy(ts.BEHAVIOR)]
    fitted = fqe.fit(pols, two_state_data, steps=3000, bootstrap=2, config=SMALL_FQE, batch_size=64)
    for i, p in enumerate(pols):
        v = fitted.values(i)
        assert v.shape == (3,)
        assert v[0] == pytest.approx(model.estimate(p, two_state_data).value, abs=5e-3)
    est = fqe.estimate_from_fit(fitted, 0)
    assert est.lower is not None and est.lower <= est.upper
    assert {"q_data", "q_ood", "td_error", "loss"} <= set(fitted.metrics[0][0])


def test_dr_with_exact_model_is_exact_and_with_zero_model_is_pdis(mdp_case):
    (data,) = mdp_case.sample(mdp_case.mdp, mdp_case.behavior, 1, 300, seed=5)
    inp = prepare(mdp_case.policy, data, behavior="logged")
    # a zero model leaves per-decision IS
    zero = np.zeros((data.num_steps, 2))
    assert dr.dr_values(inp, zero, np.ones((1, 300)))[0] == pytest.approx(
        importance.pdis_values(inp, np.ones((1, 300)))[0])
    # the true Q makes every correction a zero-mean term: DR's spread is far below PDIS's
    v = tabular.policy_evaluation(mdp_case.mdp, mdp_case.target)
    q_true = tabular.q_from_v(mdp_case.mdp, v)[np.argmax(data.observations, 1)]
    c = np.random.default_rng(0).multinomial(300, np.full(300, 1 / 300), size=200).astype(float)
    assert np.std(dr.dr_values(inp, q_true, c)) < 0.8 * np.std(importance.pdis_values(inp, c))
    assert dr.wdr_values(inp, q_true, np.ones((1, 300)))[0] == pytest.approx(mdp_case.truth, abs=0.12)


def test_is_and_pdis_are_unbiased(mdp_case):
    # unbiasedness is the raw estimator's: on 40 episodes about half the datasets' weights are worth
    # fewer than MIN_ESS episodes, refused as evidence but with their value kept, and counted here
    # (leaving them out would select on the weights and bias the mean)
    datasets = mdp_case.sample(mdp_case.mdp, mdp_case.behavior, 300, 40, seed=1)
    values = {"is": [], "pdis": []}
    refused = {"is": 0, "pdis": 0}
    for d in datasets:
        inp = prepare(mdp_case.policy, d, behavior="logged")
        for m in values:
            e = importance.from_inputs(m, inp, bootstrap=0)
            thin = e.details["ess_basis"] < MIN_ESS
            assert e.supported == (not thin), (m, e.details["ess_basis"], e.unsupported)
            if thin:
                assert f"fewer than {MIN_ESS}" in e.unsupported and e.value is None
                refused[m] += 1
            values[m].append(e.value if e.supported else e.details["unsupported_value"])
    for m, v in values.items():
        assert 0.2 * len(datasets) < refused[m] < 0.9 * len(datasets), (m, refused[m])  # both kinds occur
        v = np.asarray(v, np.float64)
        se = v.std() / np.sqrt(len(v))
        assert se < 0.05  # the test has power: a bias of 0.15 would fail it
        assert abs(v.mean() - mdp_case.truth) < 3.5 * se, (m, v.mean(), mdp_case.truth, se)


def test_weighted_and_model_estimators_converge(mdp_case):
    # 150 episodes: enough that the weights of most small datasets are worth MIN_ESS episodes
    # (30 episodes never are: their ESS is at most 30, and only with equal weights)
    small = mdp_case.sample(mdp_case.mdp, mdp_case.behavior, 20, 150, seed=2)
    large = mdp_case.sample(mdp_case.mdp, mdp_case.behavior, 4, 3000, seed=3)

    def errors(datasets, method):
        out = []
        for d in datasets:
            if method == "model":
                e = model.estimate(mdp_case.policy, d, bootstrap=0)
            else:
                e = importance.from_inputs(method, prepare(mdp_case.policy, d, behavior="logged"), bootstrap=0)
            if e.value is None:  # a pair the policy takes never logged, or weights worth < MIN_ESS: refused
                assert datasets is small, (method, e.unsupported)
                continue
            out.append(abs(e.value - mdp_case.truth))
        assert len(out) >= 0.75 * len(datasets)
        return float(np.sqrt(np.mean(np.square(out))))

    for m in ("wis", "cwpdis", "model"):
        big, few = errors(large, m), errors(small, m)
        assert big < 0.4 * few and big < 0.05, (m, big, few)


def test_bootstrap_intervals_cover_near_nominal(mdp_case):
    datasets = mdp_case.sample(mdp_case.mdp, mdp_case.behavior, 80, 200, seed=4)
    hits = {"pdis": 0, "wis": 0, "cwpdis": 0}
    supported = dict.fromkeys(hits, 0)
    hcope_valid = 0
    for d in datasets:
        inp = prepare(mdp_case.policy, d, behavior="logged")
        for m in hits:
            e = importance.from_inputs(m, inp, bootstrap=200, seed=1)
            if not e.supported:  # heavy-tailed weights now and then: worth fewer than MIN_ESS episodes
                assert f"fewer than {MIN_ESS}" in e.unsupported, (m, e.unsupported)
                continue
            supported[m] += 1
            hits[m] += e.lower <= mdp_case.truth <= e.upper
        h = importance.hcope_lower_bound(inp, 0.05)
        hcope_valid += h["lower"] <= mdp_case.truth
    for m, n in hits.items():  # the coverage that counts is the supported estimates' (what the gate reads)
        assert supported[m] >= 0.9 * len(datasets), (m, supported[m])
        assert 0.85 <= n / supported[m] <= 1.0, (m, n, supported[m])
    assert hcope_valid == len(datasets)  # a 95% bound that held in every dataset


def test_hcope_bound_is_below_the_estimate_and_informative(mdp_case):
    (d,) = mdp_case.sample(mdp_case.mdp, mdp_case.behavior, 1, 3000, seed=6)
    inp = prepare(mdp_case.policy, d, behavior="logged")
    h = importance.hcope_lower_bound(inp, 0.05)
    lo, hi = importance.return_range(inp)
    assert lo < h["lower"] < importance.from_inputs("is", inp, bootstrap=0).value
    assert h["lower"] > lo + 0.2 * (mdp_case.truth - lo)  # not the trivial bound


def test_effective_sample_size():
    assert effective_sample_size(np.ones(10)) == pytest.approx(10)
    assert effective_sample_size(np.array([1.0, 0, 0, 0])) == pytest.approx(1)
    assert effective_sample_size(np.zeros(3)) == 0.0


def test_estimate_entry_point_and_json(two_state_data):
    e = estimate(TabularPolicy(CONSERVATIVE), two_state_data, "model")
    d = e.to_dict()
    assert d["supported"] and d["value"] == pytest.approx(0.9)
    e = estimate(TabularPolicy(NAIVE), two_state_data, "wis")
    assert e.to_dict()["value"] is None and e.to_dict()["unsupported"]


def test_the_count_model_takes_the_pairs_a_part_lacks_from_its_fallback():
    rng = np.random.default_rng(0)
    part = one_state(np.zeros(40), rng.random(40) < 0.3, "part")  # only action 0 shown
    other = one_state(np.r_[np.zeros(30), np.ones(30)], np.r_[np.ones(30), rng.random(30) < 0.6], "other")
    mixed = TabularPolicy(np.array([[0.5, 0.5]]))
    assert "never shows" in model.estimate(mixed, part).unsupported
    e = model.estimate(mixed, part, fallback=other, bootstrap=200)
    # action 0 from the part alone (the fallback's action-0 rewards, all 1, are not used); action 1 from the fallback
    r0, r1 = part.rewards.mean(), other.rewards[other.actions == 1].mean()
    assert e.value == pytest.approx(0.5 * r0 + 0.5 * r1, abs=1e-6)
    assert e.details["fallback"] == "other" and e.details["fallback_visits"] == pytest.approx(0.5)
    assert e.details["visits"] == pytest.approx(1.0)  # one step per episode: half of it on the fallback's pair
    assert e.lower < e.value < e.upper and e.samples.shape == (200,)
    # a policy on the part's own pairs is the part's value whatever the fallback holds
    zero = TabularPolicy(np.array([[1.0, 0.0]]))
    assert model.estimate(zero, part, fallback=other).value == pytest.approx(model.estimate(zero, part).value)
    assert model.estimate(zero, part, fallback=other).details["fallback_visits"] == 0.0
    # a pair neither shows is refused
    only_zero = one_state(np.zeros(10), np.ones(10), "zeros")
    assert "neither the data nor its fallback" in model.estimate(mixed, part, fallback=only_zero).unsupported


def test_a_paired_gain_cancels_the_noise_two_estimates_share():
    from tether.ope.core import paired_gain

    rng = np.random.default_rng(1)
    d = one_state(rng.random(80) < 0.5, rng.random(80) < 0.5, "coin")
    base = behavior_value(d, bootstrap=300, seed=3)
    inp = prepare(TabularPolicy(np.array([[0.5, 0.5]])), d)  # the behaviour itself: every weight is 1
    same = importance.from_inputs("is", inp, bootstrap=300, seed=3)
    assert same.value == pytest.approx(base.value) and same.upper - same.lower > 0.1
    gain, lo, hi = paired_gain(same, base, 0.95)
    assert gain == pytest.approx(0.0) and lo == pytest.approx(0.0) and hi == pytest.approx(0.0)
    # other seeds' resamples do not pair: the difference then has the width of both
    other = importance.from_inputs("is", inp, bootstrap=300, seed=4)
    _, lo, hi = paired_gain(other, base, 0.95)
    assert hi - lo > same.upper - same.lower
    assert paired_gain(same, base.__class__("behavior", None, None, None), 0.95) is None


def test_with_gamma_1_a_loop_the_counts_never_leave_earns_its_rewards():
    from tether.data import Dataset, Discrete

    def loop_data(loop_reward):
        # every episode: s0 --a0--> s0 (reward loop_reward), then s0 --a1--> end (reward 1)
        e = 20
        obs = np.tile(np.asarray([[1.0, 0.0]], np.float32), (2 * e, 1))
        actions = np.tile([0, 1], e)
        rewards = np.tile(np.asarray([loop_reward, 1.0], np.float32), e)
        ends = np.tile([False, True], e)
        return Dataset.from_transitions(obs, actions, rewards, obs.copy(), ends, np.zeros(2 * e, bool),
                                        Discrete(2), metadata={"gamma": 1.0}, origin="loop")

    d = loop_data(0.0)
    assert model.estimate(TabularPolicy(np.array([[0.5, 0.5]])), d, bootstrap=50).value == pytest.approx(1.0)
    stuck = model.estimate(TabularPolicy(np.array([[1.0, 0.0]])), d, bootstrap=50)
    assert stuck.value == pytest.approx(0.0) and stuck.lower == stuck.upper == pytest.approx(0.0)
    # a loop that earns a reward forever has no value with γ = 1
    assert "singular" in model.estimate(TabularPolicy(np.array([[1.0, 0.0]])), loop_data(0.5)).unsupported


def test_a_pair_no_count_shows_can_count_as_the_worst_value_when_it_is_rarely_reached():
    rng = np.random.default_rng(2)
    part = one_state(np.zeros(60), rng.random(60) < 0.5, "part")  # only action 0 shown, rewards 0 or 1
    rare = TabularPolicy(np.array([[0.995, 0.005]]))
    assert "never shows" in model.estimate(rare, part).unsupported  # the default refuses
    e = model.estimate(rare, part, unseen="worst", bootstrap=100)
    assert e.value == pytest.approx(0.995 * part.rewards.mean() + 0.005 * 0.0)  # 0: the rewards' lowest value
    assert e.details["unseen_visits"] == pytest.approx(0.005) and e.details["unseen_value"] == 0.0
    often = model.estimate(TabularPolicy(np.array([[0.9, 0.1]])), part, unseen="worst")
    assert "more than the 0.01" in often.unsupported
    # how often is an argument: allowed that much, the same policy is priced at the worst
    allowed = model.estimate(TabularPolicy(np.array([[0.9, 0.1]])), part, unseen="worst", max_unseen=0.2)
    assert allowed.value == pytest.approx(0.9 * part.rewards.mean())
    assert "more than the 0.05" in model.estimate(TabularPolicy(np.array([[0.9, 0.1]])), part, unseen="worst",
                                                 max_unseen=0.05).unsupported
