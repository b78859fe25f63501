"""The state-shift check on a system whose states are known: s' ≈ s + 0.1 a on the line, logged by
a behaviour that holds s near 0. A policy that holds it too stays on the data; one that pushes
steadily leaves it, and the check (a dynamics model fitted on the data) must say so, in the
numbers the true system gives, for continuous and for discrete actions."""

import numpy as np
import pytest

from tether.data import Box, Dataset, Discrete
from tether.ope import DeterministicPolicy, FunctionPolicy, behavior_of, evaluate, shift
from tether.ope.gate import decide

GAMMA = 0.95  # horizon 1 / (1 − γ) = 20 steps
EPISODES, LENGTH = 200, 50
SPACE = Box((-1.0,), (1.0,))
PUSH = 0.3 * np.ones(1)  # the drifting policy's action: inside what the behaviour does at s = 0


def line_data(discrete: bool, seed: int = 0) -> Dataset:
    """Episodes of s' = s + 0.1 a + N(0, 0.01²), r = −s², from s0 ~ U(−0.5, 0.5); the behaviour pulls s to 0 with
    a = clip(−2 s + 0.5 ε, −1, 1), or for discrete actions {−1, 0, +1} picks the pull with
    probability 0.8 and another action otherwise."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-0.5, 0.5, EPISODES)
    cols = {k: [] for k in ("s", "a", "r", "s2")}
    for _ in range(LENGTH):
        if discrete:
            pull = np.where(s > 0.05, 0, np.where(s < -0.05, 2, 1))
            other = rng.integers(0, 3, EPISODES)
            a = np.where(rng.random(EPISODES) < 0.8, pull, other)
            push = a - 1.0
        else:
            a = np.clip(-2.0 * s + 0.5 * rng.standard_normal(EPISODES), -1.0, 1.0)
            push = a
        s2 = s + 0.1 * push + 0.01 * rng.standard_normal(EPISODES)  # (no state repeats: not tabular)
        for k, v in (("s", s), ("a", a), ("r", -(s**2)), ("s2", s2)):
            cols[k].append(v)
        s = s2
    col = {k: np.stack(v, axis=1).reshape(-1) for k, v in cols.items()}  # episode-major rows
    ends = np.zeros((EPISODES, LENGTH), bool)
    ends[:, -1] = True
    space = Discrete(3) if discrete else SPACE
    actions = col["a"].astype(np.int64) if discrete else col["a"][:, None].astype(np.float32)
    return Dataset.from_transitions(col["s"][:, None].astype(np.float32), actions, col["r"],
                                    col["s2"][:, None].astype(np.float32), np.zeros(EPISODES * LENGTH, bool),
                                    ends.reshape(-1), space, metadata={"gamma": GAMMA},
                                    origin=f"line {'discrete' if discrete else 'continuous'}")


def policies(discrete: bool):
    if discrete:
        hold = FunctionPolicy(lambda o: np.eye(3)[np.where(o[:, 0] > 0.05, 0, np.where(o[:, 0] < -0.05, 2, 1))],
                              3, "hold")
        drift = FunctionPolicy(lambda o: np.tile([0.0, 0.0, 1.0], (len(o), 1)), 3, "drift")
    else:
        hold = DeterministicPolicy(lambda o: np.clip(-2.0 * o, -1, 1), SPACE, name="hold")
        drift = DeterministicPolicy(lambda o: np.tile(PUSH, (len(o), 1)), SPACE, name="drift")
    return hold, drift


def true_off_share(check: shift.ShiftCheck, push_of) -> np.ndarray:
    """[H] per step, the share of off-data states along the *true* system's rollouts, measured as
    the check measures its model's."""
    s = check.dataset.observations[check.starts].astype(np.float64)
    off = []
    for _ in range(check.horizon):
        s = s + 0.1 * push_of(s)
        off.append(check.neighbours(check.model.normalize(s))[0] > check.threshold)
    return np.mean(off, axis=1)


@pytest.fixture(scope="module")
def continuous_line():
    """The continuous line's data and the behaviour model evaluate would fit on it (no logged
    densities: the clipped-Gaussian BC fit, seed 0), fitted once for the tests that evaluate there."""
    data = line_data(False)
    return data, behavior_of(data, "auto")


# the discrete case is the slow tier's: it fits the default 20 000-update dynamics model
@pytest.mark.parametrize("discrete", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_a_drifting_policy_is_flagged_and_a_holding_one_is_not(discrete, request):
    data, behavior = request.getfixturevalue("continuous_line") if not discrete else (line_data(True), "auto")
    hold, drift = policies(discrete)
    # fitted once, for the evaluation and the truth below; the fast case with a smaller model
    # (3 000 updates of 32×32: the off-data shares below stay within 0.08 of the truth's)
    small = {} if discrete else {"steps": 3_000, "hidden": (32, 32)}
    check = shift.prepare_check(data, GAMMA, **small)
    # FQE only has to give an estimate that the flag can travel with: a small, short fit in the fast case
    fqe = {"fqe_steps": 200, "fqe_config": {"hidden": (32, 32)}} if not discrete else {"fqe_steps": 500}
    ev = evaluate([hold, drift], data, "fqe" if not discrete else "fqe,wis", bootstrap=20, fqe_bootstrap=2,
                  state_shift=check, behavior=behavior, **fqe)
    h, d = (p.state_shift for p in ev.policies)
    assert h["checked"] and d["checked"] and h["horizon"] == 20 and h["starts"] == EPISODES
    print(h["off_data"], h["off_data_control"], d["off_data"], d["off_data_control"])
    # the control (the behaviour's clone in the same model) and the holding policy stay on the data
    assert h["off_data_control"] < 0.05 and h["off_data"] < 0.05 and not h["flagged"]
    # the drifting one leaves it: s grows by 0.03 a step, past the logged states of its start
    assert d["off_data"] > 0.3 and d["flagged"]
    assert d["off_data_by_step"][-1] > d["off_data_by_step"][0]
    # ... as the true system does, step for step
    truth = true_off_share(check, lambda s: np.ones_like(s) * (1.0 if discrete else PUSH[0]))
    print("max step difference", np.abs(np.asarray(d["off_data_by_step"]) - truth).max())
    assert d["off_data"] == pytest.approx(truth.mean(), abs=0.1), (d["off_data"], truth.mean())
    np.testing.assert_allclose(d["off_data_by_step"], truth, atol=0.1)
    hold_truth = true_off_share(check, lambda s: (np.where(s > 0.05, -1.0, np.where(s < -0.05, 1.0, 0.0))
                                                  if discrete else np.clip(-2.0 * s, -1, 1)))
    assert hold_truth.mean() < 0.05
    # the flag travels with the model-based estimates (not with IS) and the gate refuses on it
    fqe = ev.policies[1].estimates["fqe"]
    assert any(w.startswith("state shift: in a dynamics model fitted on the data") for w in fqe.warnings)
    assert not any("state shift" in w for w in ev.policies[0].estimates["fqe"].warnings)
    if discrete:
        assert not any("state shift" in w for w in ev.policies[1].estimates["wis"].warnings)
    rec = decide(ev, method="fqe", calibrated_only=False)  # the refusal's mechanics, whatever is calibrated
    assert "lie off the data" in rec.candidates[1]["why"] and not rec.candidates[1]["passed"]
    assert "lie off the data" not in rec.candidates[0]["why"]


def test_without_the_option_nothing_is_checked(continuous_line):
    data, behavior = continuous_line
    ev = evaluate(list(policies(False)), data, "wis", bootstrap=0, behavior=behavior)
    assert all(p.state_shift == {"checked": False} for p in ev.policies)
    assert all(not any("state shift" in w for w in p.estimates["wis"].warnings) for p in ev.policies)


def ending_line_data(seed: int = 1) -> Dataset:
    """The continuous line with a boundary: an episode terminates on the step that takes |s| past
    END; a looser behaviour (a = clip(−0.5 s + 0.8 ε, −1, 1)) crosses it now and then."""
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("s", "a", "r", "s2", "term", "trunc")}
    for _ in range(EPISODES):
        s = rng.uniform(-0.4, 0.4)
        for t in range(LENGTH):
            a = float(np.clip(-0.5 * s + 0.8 * rng.standard_normal(), -1.0, 1.0))
            s2 = s + 0.1 * a + 0.01 * rng.standard_normal()
            term = abs(s2) > END
            for k, v in (("s", s), ("a", a), ("r", -(s**2)), ("s2", s2), ("term", term),
                         ("trunc", t == LENGTH - 1 and not term)):
                rows[k].append(v)
            s = s2
            if term:
                break
    col = {k: np.asarray(v) for k, v in rows.items()}
    return Dataset.from_transitions(col["s"][:, None].astype(np.float32), col["a"][:, None].astype(np.float32),
                                    col["r"], col["s2"][:, None].astype(np.float32), col["term"], col["trunc"],
                                    SPACE, metadata={"gamma": GAMMA}, origin="line with a boundary")


END = 0.45


@pytest.mark.slow  # learning quality: the termination head of a 20 000-update model
def test_the_model_ends_the_episodes_the_system_would_end():
    data = ending_line_data()
    assert 0.2 < data.terminals.sum() / EPISODES < 0.9  # some cross, not all
    hold, drift = policies(False)
    check = shift.prepare_check(data, GAMMA)
    control = check.control()
    report = check.report(drift, control)
    # the true system: pushing at +0.3, s rises by 0.03 a step from its start and ends past END
    s0 = data.observations[check.starts][:, 0].astype(np.float64)
    true_running = [int(np.sum(s0 + 0.03 * (t + 1) <= END)) for t in range(check.horizon)]
    print(report["running_by_step"], true_running)
    assert report["running_by_step"][-1] < 0.8 * report["starts"]  # many end within the horizon
    np.testing.assert_allclose(report["running_by_step"], true_running, atol=0.1 * report["starts"])
    # the holding policy keeps |s| small: (almost) nothing ends
    assert check.report(hold, control)["running_by_step"][-1] > 0.9 * report["starts"]


def test_the_check_refuses_what_it_cannot_measure_and_takes_gamma_one():
    rng = np.random.default_rng(0)
    n = 2000
    s = np.arange(n) % 5  # five tabular states, one-hot, visited in turn
    obs, nxt = np.eye(5, dtype=np.float32)[s], np.eye(5, dtype=np.float32)[(s + 1) % 5]

    def data(k: int, origin: str) -> Dataset:
        return Dataset.from_transitions(obs[:k], rng.uniform(-1, 1, (k, 1)).astype(np.float32), np.zeros(k),
                                        nxt[:k], np.zeros(k, bool), np.arange(k) % 50 == 49, SPACE, origin=origin)

    with pytest.raises(shift.OPEError, match="repeat logged ones exactly .* tab.parquet|tab.parquet.*repeat"):
        shift.prepare_check(data(n, "tab.parquet"), GAMMA, steps=10)
    with pytest.raises(shift.OPEError, match="at least 100 logged steps.*small.parquet has 50"):
        shift.prepare_check(data(50, "small.parquet"), GAMMA, steps=10)
    # γ = 1 has no effective horizon: the rollouts run to MAX_HORIZON or the longest episode
    assert shift.prepare_check(line_data(False), 1.0, steps=10).horizon == LENGTH
