"""Continuous-action OPE where the truth is known: a contextual bandit with linear-Gaussian
behaviour and a quadratic reward (every policy's value in closed form), and a three-step
linear-Gaussian system (truth by a million-episode Monte-Carlo sample)."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from tether.data import Box, Dataset
from tether.ope import (
    DeterministicPolicy,
    GaussianPolicy,
    OPEError,
    dr,
    estimate,
    evaluate,
    fqe_continuous,
    importance,
)
from tether.ope import continuous as c
from tether.ope.behavior import continuous_behavior
from tether.ope.inputs import prepare

SPACE = Box((-3.0,), (3.0,))
BETA, SIGMA_B = 0.5, 0.6  # behaviour: a ~ N(β s, σ_b²), s ~ U(−1, 1); clipping at ±3 is negligible
THETA, SHIFT, SIGMA_PI = 0.9, 0.2, 0.4  # target: a ~ N(θ s + shift, σ_π²)
SMALL_FQE = {"hidden": (32, 32)}


def bandit(n: int, seed: int, beta: float = BETA) -> Dataset:
    """n one-step episodes, r = 1 − (a − s)², logged behaviour densities."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    a = np.clip(beta * s + SIGMA_B * rng.standard_normal((n, 1)), -3, 3).astype(np.float32)
    r = 1.0 - (a[:, 0] - s[:, 0]) ** 2
    dens = norm.pdf(a[:, 0], beta * s[:, 0], SIGMA_B)
    return Dataset.from_transitions(s, a, r, np.zeros_like(s), np.ones(n, bool), np.zeros(n, bool), SPACE,
                                    behavior_probs=dens, metadata={"gamma": 0.99}, origin=f"bandit {seed}")


def bandit_value(theta: float, shift: float, sigma: float) -> float:
    """E_s E_a [1 − (a − s)²] with a ~ N(θ s + shift, σ²), s ~ U(−1, 1)."""
    return 1.0 - (theta - 1.0) ** 2 / 3.0 - shift ** 2 - sigma ** 2


TARGET = GaussianPolicy(lambda o: THETA * o + SHIFT, SIGMA_PI, SPACE, "target")
TRUTH = bandit_value(THETA, SHIFT, SIGMA_PI)


def logged(d: Dataset):
    return continuous_behavior(d, "logged", support=False)


def test_clipped_gaussian_is_a_distribution_on_the_box():
    space = Box((-2.0,), (2.0,))
    mean_u, std_u = np.array([[0.7]]), np.array([[0.5]])
    grid = np.linspace(-2, 2, 40_001)[1:-1]
    dens = np.exp(c.clipped_gaussian_log_density(np.repeat(mean_u, len(grid), 0), std_u,
                                                 c.to_unit(grid[:, None], space), space, atoms=True))
    atoms = [np.exp(c.clipped_gaussian_log_density(mean_u, std_u, np.array([[b]]), space, atoms=True))[0]
             for b in (-1.0, 1.0)]
    # the density in action units integrates, with the two atoms, to 1
    assert np.trapezoid(dens, grid) + sum(atoms) == pytest.approx(1.0, abs=1e-4)
    assert atoms[1] == pytest.approx(norm.sf(1.0, 0.7, 0.5), rel=1e-9)
    # without atoms, a bound is valued by the density: the form logged densities can be compared to
    at_bound = c.clipped_gaussian_log_density(mean_u, std_u, np.array([[1.0]]), space, atoms=False)[0]
    assert np.exp(at_bound) == pytest.approx(norm.pdf(2.0, 2 * 0.7, 2 * 0.5), rel=1e-9)


def test_tanh_gaussian_is_a_distribution_on_the_box_and_the_actors_own():
    from tether.algos.nets import tanh_log_prob

    space = Box((-2.0,), (2.0,))
    loc, scale = np.array([[0.7]]), np.array([[0.5]])
    edge = 1.0 - c.BOUND_TOL
    grid = np.linspace(-2 * edge, 2 * edge, 200_001)
    dens = np.exp(c.log_density(np.repeat(loc, len(grid), 0), scale, c.to_unit(grid[:, None], space), space,
                                atoms=True, squash="tanh"))
    atoms = [np.exp(c.log_density(loc, scale, np.array([[b]]), space, atoms=True, squash="tanh"))[0]
             for b in (-1.0, 1.0)]
    # the density in action units, with the mass tanh puts within BOUND_TOL of each bound, sums to 1
    assert np.trapezoid(dens, grid) + sum(atoms) == pytest.approx(1.0, abs=1e-4)
    assert atoms[1] == pytest.approx(norm.sf(np.arctanh(edge), 0.7, 0.5), rel=1e-9)
    # inside the bounds it is the training loss's density (SAC's tanh_log_prob), per unit action
    a_u = np.array([[-0.9], [0.0], [0.6], [0.99]])
    ours = c.log_density(np.repeat(loc, 4, 0), scale, a_u, space, atoms=True, squash="tanh")
    theirs = np.asarray(tanh_log_prob(jnp.asarray(np.repeat(loc, 4, 0), jnp.float32),
                                      jnp.log(jnp.full((4, 1), 0.5)), jnp.asarray(a_u, jnp.float32)))
    np.testing.assert_allclose(ours + np.log(2.0), theirs, rtol=1e-4)
    # and the sampler draws from it: the mean of tanh(u) against the density's
    draws = c.sample_unit(loc, scale, 200_000, np.random.default_rng(0), "tanh")[0, :, 0]
    assert draws.mean() * 2 == pytest.approx(np.trapezoid(grid * dens, grid) + 2 * edge * (atoms[1] - atoms[0]),
                                             abs=0.01)
    with pytest.raises(ValueError, match="squash must be one of clip, tanh"):
        GaussianPolicy(lambda o: o, 0.1, space, squash="sigmoid")


# a tanh-squashed target on the bandit: a = 3 tanh(u), u ~ N(0.3 s + 0.07, 0.15²)
TANH_TARGET = GaussianPolicy(lambda o: 0.3 * o + 0.07, 0.15, SPACE, "tanh target", squash="tanh")


def tanh_truth() -> float:
    """E_s E_u [1 − (3 tanh(u) − s)²] by Gauss–Legendre (s) × Gauss–Hermite (u) quadrature."""
    s, ws = np.polynomial.legendre.leggauss(64)
    z, wz = np.polynomial.hermite_e.hermegauss(64)
    a = 3.0 * np.tanh(0.3 * s[:, None] + 0.07 + 0.15 * z[None, :])
    r = 1.0 - (a - s[:, None]) ** 2
    return float(np.einsum("i,j,ij->", ws / 2, wz / np.sqrt(2 * np.pi), r))


def test_a_deterministic_sample_is_squashed_as_the_policy_says():
    loc = np.array([[2.0, -0.5]])
    zero = np.zeros_like(loc)
    rng = np.random.default_rng(0)
    np.testing.assert_allclose(c.sample_unit(loc, zero, 5, rng, "tanh")[:, 0], np.tanh(loc))
    np.testing.assert_allclose(c.sample_unit(loc, zero, 5, rng, "clip")[:, 0], [[1.0, -0.5]])


def test_is_wis_and_fqe_evaluate_a_tanh_squashed_policy_on_the_bandit():
    truth = tanh_truth()
    # the clip reading of the same Gaussian (a = 3 u clipped, in action units N(0.9 s + 0.21, 0.45²)) is
    # another policy, with another value: 0.750 against the tanh one's 0.771
    clip_reading = GaussianPolicy(lambda o: 0.9 * o + 0.21, 0.45, SPACE, "clip reading")
    values, clipped = [], []
    for k in range(30):
        d = bandit(1000, 3000 + k)
        b = logged(d)
        values.append(importance.from_inputs("is", prepare(TANH_TARGET, d, behavior=b), bootstrap=0).value)
        clipped.append(importance.from_inputs("is", prepare(clip_reading, d, behavior=b), bootstrap=0).value)
    values, clipped = np.array(values), np.array(clipped)
    se = values.std(ddof=1) / np.sqrt(len(values))
    assert abs(values.mean() - truth) < 3 * se and se < 0.01, (values.mean(), truth, se)
    clip_truth = bandit_value(0.9, 0.21, 0.45)
    diff = values - clipped  # paired: the same data
    assert abs(clipped.mean() - clip_truth) < 3 * clipped.std(ddof=1) / np.sqrt(30)
    assert diff.mean() > 3 * diff.std(ddof=1) / np.sqrt(30), (values.mean(), clipped.mean())
    d = bandit(5000, 77)
    inp = prepare(TANH_TARGET, d, behavior=logged(d))
    assert importance.from_inputs("wis", inp).value == pytest.approx(truth, abs=0.02)
    assert "squashed into the action bounds by tanh" in inp.policy_words
    # the clip reading rides along: a two-policy fit on 5 000 rows at batch 32 is the program the
    # deterministic test below runs, traced and compiled once for both (the members train apart)
    fitted = fqe_continuous.fit([TANH_TARGET, clip_reading], d, steps=2000, batch_size=32, config=SMALL_FQE)
    assert fitted.values(0)[0] == pytest.approx(truth, abs=0.03)


def test_is_is_unbiased_and_its_intervals_cover_on_the_bandit():
    values, covered, wis_covered = [], 0, 0
    for k in range(100):
        d = bandit(400, k)
        inp = prepare(TARGET, d, behavior=logged(d))
        e = importance.from_inputs("is", inp, bootstrap=200, seed=k)
        w = importance.from_inputs("wis", inp, bootstrap=200, seed=k)
        values.append(e.value)
        covered += e.lower <= TRUTH <= e.upper
        wis_covered += w.lower <= TRUTH <= w.upper
        assert e.details["ess"] > 100 and e.details["behavior"] == "logged"
    values = np.array(values)
    se = values.std(ddof=1) / np.sqrt(len(values))
    assert abs(values.mean() - TRUTH) < 3 * se and se < 0.005, (values.mean(), TRUTH, se)
    assert 0.88 <= covered / 100 <= 1.0 and 0.88 <= wis_covered / 100 <= 1.0, (covered, wis_covered)


def test_wis_converges_with_data():
    errors = {}
    for n in (200, 20_000):
        errs = []
        for k in range(5):
            d = bandit(n, 1000 + k)
            errs.append(importance.from_inputs("wis", prepare(TARGET, d, behavior=logged(d)), bootstrap=0).value
                        - TRUTH)
        errors[n] = float(np.sqrt(np.mean(np.square(errs))))
    assert errors[20_000] < 0.01 and errors[20_000] < errors[200] / 3, errors


def test_deterministic_policy_is_smoothed_for_is_and_exact_for_fqe():
    d = bandit(5000, 7)
    det = DeterministicPolicy(lambda o: THETA * o, SPACE, smoothing=0.1, name="det")
    sigma = 0.1 * 3.0  # unit σ times the half range
    inp = prepare(det, d, behavior=logged(d))
    wis = importance.from_inputs("wis", inp)
    # the IS family evaluates the smoothing N(θ s, 0.3²), not the deterministic policy ...
    assert wis.value == pytest.approx(bandit_value(THETA, 0, sigma), abs=0.02)
    assert abs(wis.value - bandit_value(THETA, 0, 0)) > 0.05
    assert "smoothing" in wis.details["policy"] and "σ = 0.1 in unit actions (0.3 in action units)" in wis.details["policy"]
    # ... while FQE evaluates the policy itself, backing up its own action
    fitted = fqe_continuous.fit([det, TARGET], d, steps=2000, batch_size=32, config=SMALL_FQE)
    assert fitted.values(0)[0] == pytest.approx(bandit_value(THETA, 0, 0), abs=0.03)
    assert fitted.values(1)[0] == pytest.approx(TRUTH, abs=0.03)
    # DR's V̂ is under the smoothing the weights are for: DR estimates the smoothed value too
    dr_value = dr.from_inputs("dr", inp, fitted.dr_model(0)).value
    assert dr_value == pytest.approx(bandit_value(THETA, 0, sigma), abs=0.02)

    plain = DeterministicPolicy(lambda o: THETA * o, SPACE, smoothing=0.0)
    e = importance.from_inputs("is", prepare(plain, d, behavior=logged(d)))
    assert not e.supported and e.value is None and "deterministic" in e.unsupported
    assert "--smoothing" in e.unsupported


def test_fitted_behaviour_recovers_the_logged_one():
    d = bandit(4000, 3)
    b = continuous_behavior(d, "bc", bc_steps=1500)
    assert b.source == "bc" and b.atoms and "Gaussian" in b.describe()
    assert b.gaussian[1][0] * 3.0 == pytest.approx(SIGMA_B, rel=0.06)  # std back in action units
    true_log = np.log(d.behavior_probs.astype(np.float64))
    assert np.median(np.abs(b.log_logged - true_log)) < 0.05
    wis = importance.from_inputs("wis", prepare(TARGET, d, behavior=b))
    assert wis.value == pytest.approx(TRUTH, abs=0.04) and wis.details["behavior"] == "bc"


def test_clipped_behaviour_is_fitted_with_its_atoms():
    """A behaviour that saturates on a bound half the time: the clipped-Gaussian fit keeps its
    std, and the weights of the saturated steps compare clipped masses."""
    rng = np.random.default_rng(5)
    n, space = 4000, Box((-1.0,), (1.0,))
    s = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    a = np.clip(1.0 + 0.5 * rng.standard_normal((n, 1)), -1, 1).astype(np.float32)  # mean on the bound
    d = Dataset.from_transitions(s, a, -np.abs(a[:, 0]), np.zeros_like(s), np.ones(n, bool),
                                 np.zeros(n, bool), space, metadata={"gamma": 0.9})
    b = continuous_behavior(d, "bc", bc_steps=1500)
    assert b.details["actions_on_bounds"] == pytest.approx(0.5, abs=0.03)
    assert b.gaussian[1][0] == pytest.approx(0.5, rel=0.1) and np.mean(b.gaussian[0]) == pytest.approx(1.0, abs=0.1)
    # the behaviour itself, evaluated through its own clipped model: weights ≈ 1, WIS = on-policy mean
    same = GaussianPolicy(lambda o: np.ones((len(o), 1)), 0.5, space)
    inp = prepare(same, d, behavior=b)
    assert np.median(np.abs(np.log(inp.ratios))) < 0.1
    wis = importance.from_inputs("wis", inp, bootstrap=0)
    assert wis.value == pytest.approx(float(d.rewards.mean()), abs=0.02)


def test_far_policy_warns_refuses_and_never_gives_nan():
    d = bandit(2000, 11)
    far = GaussianPolicy(lambda o: 2.6 + 0 * o, 0.1, SPACE, "far")  # 3.5+ σ_b from every behaviour mean
    ev = evaluate([far], d, ["is", "wis", "fqe", "wdr", "model"], behavior="logged", bootstrap=50,
                  fqe_steps=300, fqe_bootstrap=2, fqe_config=SMALL_FQE)
    (p,) = ev.policies
    assert p.overlap["checked"] and p.overlap["unsupported_mass"] > 0.9
    for m in ("fqe", "wdr"):
        e = p.estimates[m]
        assert not e.supported and "tail probability below 0.001" in e.unsupported and e.value is None
    wis = p.estimates["wis"]  # weights worth about one of the 2000 episodes: warned of, and refused
    assert any("effective sample size is 1 of 2000" in w for w in wis.warnings), wis.warnings
    assert not wis.supported and "fewer than 30: the interval cannot be trusted" in wis.unsupported, wis.unsupported
    assert wis.details["ess_basis"] < 2 and np.isfinite(wis.details["unsupported_value"])
    assert "continuous" in p.estimates["model"].unsupported
    for e in p.estimates.values():
        for x in (e.value, e.lower, e.upper):
            assert x is None or np.isfinite(x)
    with pytest.raises(OPEError, match="count-based model needs discrete actions"):
        estimate(far, d, "model")
    with pytest.raises(OPEError, match="counts need discrete actions"):
        continuous_behavior(d, "counts")


def test_heavy_tailed_behaviour_warns_of_near_zero_densities():
    rng = np.random.default_rng(2)
    n = 4000  # as many rows as test_fitted_behaviour_recovers_the_logged_one: its fit's program, once
    s = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    # 4 % of the actions far out: a Gaussian fit leaves about 2 % beyond its 99.9 % band (20 times the 0.1 %)
    far = rng.random((n, 1)) < 0.04
    a = np.where(far, 2.5 * np.sign(rng.standard_normal((n, 1))), 0.1 * rng.standard_normal((n, 1)))
    a = a.astype(np.float32)
    d = Dataset.from_transitions(s, a, np.zeros(n), np.zeros_like(s), np.ones(n, bool), np.zeros(n, bool),
                                 SPACE, metadata={"gamma": 0.9})
    b = continuous_behavior(d, "bc", bc_steps=1000)
    assert any("beyond the fitted behaviour's central 99.9%" in w for w in b.warnings), b.warnings


# ---------------------------------------------------------------------- three steps


H = 3


def linear_system(n: int, seed: int, behavior: tuple[float, float]) -> tuple[np.ndarray, ...]:
    """s' = s + a + N(0, 0.1²), r = −s² − 0.1 a², three steps from s ~ U(−1, 1); obs = (s, t / H)."""
    k, sd = behavior
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, n)
    obs, acts, rews, probs = [], [], [], []
    for t in range(H):
        a = np.clip(k * s + sd * rng.standard_normal(n), -2, 2)
        obs.append(np.stack([s, np.full(n, t / H)], 1))
        acts.append(a)
        rews.append(-s ** 2 - 0.1 * a ** 2)
        probs.append(norm.pdf(a, k * s, sd))
        s = s + a + 0.1 * rng.standard_normal(n)
    final = np.stack([s, np.ones(n)], 1)
    return np.stack(obs, 1), np.stack(acts, 1), np.stack(rews, 1), np.stack(probs, 1), final


def linear_dataset(n: int, seed: int) -> Dataset:
    obs, acts, rews, probs, final = linear_system(n, seed, (-0.3, 0.5))
    nxt = np.concatenate([obs[:, 1:], final[:, None]], 1)
    term = np.zeros((n, H), bool)
    term[:, -1] = True
    f = lambda x: x.reshape((n * H,) + x.shape[2:])  # noqa: E731
    return Dataset.from_transitions(f(obs).astype(np.float32), f(acts)[:, None].astype(np.float32), f(rews),
                                    f(nxt).astype(np.float32), f(term), np.zeros(n * H, bool),
                                    Box((-2.0,), (2.0,)), behavior_probs=f(probs),
                                    metadata={"gamma": 0.9}, origin=f"linear {seed}")


@pytest.fixture(scope="module")
def linear_truth():
    _, _, rews, _, _ = linear_system(1_000_000, 99, (-0.6, 0.3))
    return float((rews @ (0.9 ** np.arange(H))).mean())


def test_three_steps_pdis_unbiased_fqe_and_wdr_converge(linear_truth):
    target = GaussianPolicy(lambda o: -0.6 * o[:, :1], 0.3, Box((-2.0,), (2.0,)), "target")
    pdis = []
    for k in range(40):
        d = linear_dataset(300, k)
        pdis.append(importance.from_inputs("pdis", prepare(target, d, behavior=logged(d)), bootstrap=0).value)
    pdis = np.array(pdis)
    se = pdis.std(ddof=1) / np.sqrt(len(pdis))
    assert abs(pdis.mean() - linear_truth) < 3 * se, (pdis.mean(), linear_truth, se)
    d = linear_dataset(3000, 500)
    fitted = fqe_continuous.fit([target], d, steps=3000, config=SMALL_FQE)
    inp = prepare(target, d, behavior=logged(d))
    wdr = dr.from_inputs("wdr", inp, fitted.dr_model(0), bootstrap=0).value
    assert fitted.values(0)[0] == pytest.approx(linear_truth, abs=0.05 * abs(linear_truth))
    assert wdr == pytest.approx(linear_truth, abs=0.05 * abs(linear_truth))
    assert fitted.divergence(0, d) is None
