"""Learning checks of FQE (slow): convergence on a random MDP as data grows, and accuracy on a
benchmark dataset against rollouts (the issue's 10 % target)."""

import numpy as np
import pytest

import tether
from tether.envs import suite
from tether.ope import FunctionPolicy, dr, fqe
from tether.ope.inputs import prepare
from tether.ope.selection import rollout_values

pytestmark = pytest.mark.slow


def test_fqe_and_wdr_converge_on_a_random_mdp(mdp_case):
    errors = {}
    for episodes in (30, 3000):
        datasets = mdp_case.sample(mdp_case.mdp, mdp_case.behavior, 3, episodes, seed=episodes)
        fqe_err, wdr_err = [], []
        for d in datasets:
            fitted = fqe.fit([mdp_case.policy], d, steps=4000, config={"hidden": (32, 32)}, batch_size=128)
            fqe_err.append(fitted.values(0)[0] - mdp_case.truth)
            inp = prepare(mdp_case.policy, d, behavior="logged")
            wdr_err.append(dr.wdr_values(inp, fitted.q[0][0], np.ones((1, d.num_episodes)))[0] - mdp_case.truth)
        errors[episodes] = (np.sqrt(np.mean(np.square(fqe_err))), np.sqrt(np.mean(np.square(wdr_err))))
    for i, name in enumerate(("fqe", "wdr")):
        assert errors[3000][i] < 0.05 and errors[3000][i] < errors[30][i], (name, errors)


def test_fqe_within_ten_percent_on_cartpole_medium():
    ds = tether.load("cartpole-medium-v0")
    env = suite.get("cartpole-medium-v0").env

    def probs(obs, eps=0.1):
        p = np.full((len(obs), 2), eps / 2)
        p[np.arange(len(obs)), env.expert(obs)] += 1 - eps
        return p

    policy = FunctionPolicy(probs, 2, "expert ε=0.1")
    fitted = fqe.fit([policy], ds, steps=20_000, config={"hidden": (64, 64)})
    (truth,) = rollout_values([policy], env.env_id, episodes=20, gamma=0.99, seed=1_000_000)
    assert abs(fitted.values(0)[0] - truth["discounted"]) < 0.1 * abs(truth["discounted"])


def test_continuous_fqe_on_pendulum_matches_rollouts(tmp_path, capsys):
    """`tether ope` on BC and TD3+BC runs from noisy-controller Pendulum data: FQE of each run's
    deterministic act within 10 % of its discounted value by rollouts from the same initial states
    as the data's episodes (env seeds 0..19: Pendulum's dynamics and the policies are deterministic,
    so the truth carries no sampling noise), whose undiscounted returns are tether.rollouts.evaluate's."""
    import json
    import sys
    from pathlib import Path

    from tether.cli import main
    from tether.engine import Run, train
    from tether.envs.collect import rollouts
    from tether.ope.core import policies_of
    from tether.rollouts import evaluate

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from test_algos_continuous import pendulum_controller

    # γ = 0.97: γ^200 = 0.002, so bootstrapping past Pendulum's 200-step time limit adds next to
    # nothing that 200-step rollouts do not see
    data = rollouts("Pendulum-v1", pendulum_controller(1.0), episodes=20, seed=0, metadata={"gamma": 0.97})
    data.save(tmp_path / "pendulum.parquet")
    runs = [str(tmp_path / a) for a in ("bc", "td3bc")]
    for algo, out in zip(("bc", "td3bc"), runs, strict=True):
        train(data, algo, {"hidden": (64, 64)}, steps=2000, seeds=1, chunk_size=1000, out=out, progress=False)
    main(["ope", *runs, "--dataset", str(tmp_path / "pendulum.parquet"), "--method", "fqe,wdr,wis",
          "--fqe-steps", "5000", "--bootstrap", "50", "--json", "-"])
    out = json.loads(capsys.readouterr().out)
    policies, names, _, _ = policies_of(runs, data)
    truth = rollout_values(policies, "Pendulum-v1", episodes=20, gamma=0.97, seed=0)
    print({p["policy"]: {m: e["value"] for m, e in p["estimates"].items()} for p in out["policies"]}, truth)
    for p, t, run_dir in zip(out["policies"], truth, runs, strict=True):
        fqe_value = p["estimates"]["fqe"]["value"]
        assert abs(fqe_value - t["discounted"]) < 0.1 * abs(t["discounted"]), (p["policy"], fqe_value, t)
        assert not p["estimates"]["wis"]["supported"]  # 200 steps of density ratios: the weights collapse
        result = evaluate(Run.load(run_dir), "Pendulum-v1", episodes=20, seed=0)
        assert result.mean[0] == pytest.approx(t["return"], rel=1e-5)


@pytest.mark.slow
def test_continuous_stochastic_actor_on_pendulum_matches_rollouts(tmp_path, capsys):
    """`tether ope --stochastic` on a Gaussian BC run: FQE of the actor's own clipped Gaussian
    (sampled actions backed up) within 15 % of its discounted value by 200 sampled rollouts from
    the data's 20 initial states, 10 each (measured: 10.5 % optimistic, see the README), and that
    value below the deterministic mode's, which the same run deploys by default."""
    import json
    import sys
    from pathlib import Path

    from tether.cli import main
    from tether.engine import train
    from tether.envs.collect import rollouts
    from tether.ope.core import policies_of

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from test_algos_continuous import pendulum_controller

    data = rollouts("Pendulum-v1", pendulum_controller(1.0), episodes=20, seed=0, metadata={"gamma": 0.97})
    data.save(tmp_path / "pendulum.parquet")
    run = str(tmp_path / "bc-gaussian")
    train(data, "bc", {"hidden": (64, 64), "policy": "gaussian"}, steps=2000, chunk_size=1000, out=run,
          progress=False)
    main(["ope", run, "--dataset", str(tmp_path / "pendulum.parquet"), "--stochastic", "--method",
          "fqe,wdr,pdis", "--fqe-steps", "15000", "--bootstrap", "50", "--json", "-"])
    (p,) = json.loads(capsys.readouterr().out)["policies"]
    policies, _, _, _ = policies_of([run], data, stochastic=True)
    runs = [rollout_values(policies, "Pendulum-v1", episodes=20, gamma=0.97, seed=0, action_seed=1 + k)[0]
            for k in range(10)]
    truth = np.mean([r["discounted"] for r in runs])
    se = np.std([r["discounted"] for r in runs], ddof=1) / np.sqrt(len(runs))
    mode, _, _, _ = policies_of([run], data)
    mode_truth = rollout_values(mode, "Pendulum-v1", episodes=20, gamma=0.97, seed=0)[0]["discounted"]
    print({m: e["value"] for m, e in p["estimates"].items()}, truth, se, mode_truth)
    fqe_value = p["estimates"]["fqe"]["value"]
    assert p["estimates"]["fqe"]["details"]["policy"] == "the stochastic policy, sampled actions backed up"
    assert abs(fqe_value - truth) < 0.15 * abs(truth) + 2 * se, (fqe_value, truth, se)
    assert truth < mode_truth - 5 * se  # the actor's noise costs: its own value is below its mode's
