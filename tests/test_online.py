"""The online ε-greedy loop around the same update (the lesson's "off-policy is not offline")."""

import json

import numpy as np
import pytest

from tether.errors import ConfigError
from tether.online import _epsilon, train_online


def test_online_dqn_runs_and_logs_returns():
    run = train_online("CartPole-v1", "dqn", {"hidden": (16, 16)}, steps=2000, seeds=2, chunk_size=250,
                       batch_size=32, learning_starts=500, epsilon_decay_steps=1000, progress=False)
    assert run.step == 2000 and len(run.metrics) == 2 * 8
    early, late = run.metrics[0], run.metrics[-1]
    assert "q_data" not in early and "q_data" in late  # no updates before learning_starts
    assert early["episode_return"] is not None and early["episode_return"] > 0
    assert late["epsilon"] == pytest.approx(0.05)
    assert np.isfinite(late["q_data"]) and np.isfinite(late["q_ood"])
    assert run.act(np.zeros((3, 4), np.float32)).shape == (2, 3)
    again = train_online("CartPole-v1", "dqn", {"hidden": (16, 16)}, steps=2000, seeds=2, chunk_size=250,
                         batch_size=32, learning_starts=500, epsilon_decay_steps=1000, progress=False)
    assert again.metrics == run.metrics  # seeded: the same run twice


def test_epsilon_schedule():
    assert _epsilon(0, 1.0, 0.05, 100) == 1.0
    assert _epsilon(50, 1.0, 0.05, 100) == pytest.approx(0.525)
    assert _epsilon(500, 1.0, 0.05, 100) == 0.05


def test_kind_mismatch_is_refused():
    with pytest.raises(ConfigError, match="dqn needs a discrete environment; Pendulum-v1 has continuous"):
        train_online("Pendulum-v1", "dqn", steps=10, progress=False)
    with pytest.raises(ConfigError, match="td3bc has no exploring policy.*sac"):
        train_online("Pendulum-v1", "td3bc", steps=10, progress=False)


def test_online_sac_on_pendulum():
    chunks = []
    kw = dict(config={"hidden": (32, 32)}, steps=1500, chunk_size=250, learning_starts=500, batch_size=32,
              progress=False)
    run = train_online("Pendulum-v1", "sac", on_chunk=chunks.append, **kw)
    assert run.step == 1500 and [c.step for c in chunks] == list(range(250, 1501, 250))
    assert "alpha" not in run.metrics[0] and "epsilon" not in run.metrics[0]
    late = run.metrics[-1]
    assert np.isfinite(late["q_data"]) and 0 < late["alpha"] < 1  # α falls from its initial 1
    actions = np.concatenate([c.rows.actions[0] for c in chunks])
    assert actions.shape == (1500, 1) and np.all(np.abs(actions) <= 2.0)  # Pendulum's torque bound
    # Pendulum never terminates; its 200-step limit is a truncation, and the step after each
    # cut is the vector env's reset, which is no transition
    valid = np.concatenate([c.valid[0] for c in chunks])
    cut = np.concatenate([c.truncated[0] for c in chunks])
    assert not np.concatenate([c.rows.terminals[0] for c in chunks]).any()
    assert np.flatnonzero(cut & valid).tolist() == [199, 400, 601, 802, 1003, 1204, 1405]
    assert np.flatnonzero(~valid).tolist() == [200, 401, 602, 803, 1004, 1205, 1406]
    assert [m["episode_return"] for m in run.metrics if m["episode_return"] is not None]
    again = train_online("Pendulum-v1", "sac", **kw)
    assert again.metrics == run.metrics  # seeded: the same run twice


def _pendulum_log(steps: int = 1000):
    """Uniformly random torques on Pendulum-v1, episodes cut by its 200-step limit."""
    import gymnasium as gym

    import tether

    env, rng = gym.make("Pendulum-v1"), np.random.default_rng(0)
    rows = {k: [] for k in ("obs", "act", "rew", "nxt", "term", "tout")}
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        a = rng.uniform(-2, 2, 1).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(a)
        for k, v in zip(rows, (obs, a, r, nxt, term, trunc), strict=True):
            rows[k].append(v)
        obs = env.reset()[0] if term or trunc else nxt
    env.close()
    return tether.Dataset.from_transitions(*(np.array(rows[k]) for k in rows), tether.Box([-2.0], [2.0]))


def test_a_discrete_run_is_fine_tuned_online_greedily_or_epsilon_greedily():
    """A discrete IQL run goes online acting with its greedy policy, or ε-greedily: its first
    chunk (before any update) shows which, action by action."""
    import gymnasium as gym

    import tether
    from tether.online import finetune_online

    env, rng = gym.make("CartPole-v1"), np.random.default_rng(0)
    rows = {k: [] for k in ("obs", "act", "rew", "nxt", "term", "tout")}
    obs, _ = env.reset(seed=0)
    for _ in range(600):  # uniformly random pushes
        a = int(rng.integers(2))
        nxt, r, term, trunc, _ = env.step(a)
        for k, v in zip(rows, (obs, a, r, nxt, term, trunc), strict=True):
            rows[k].append(v)
        obs = env.reset()[0] if term or trunc else nxt
    env.close()
    log = tether.Dataset.from_transitions(*(np.array(rows[k]) for k in rows), tether.Discrete(2))
    offline = tether.train(log, "iql", {"hidden": (16, 16)}, steps=100, chunk_size=100, progress=False,
                           diagnostics=False)
    for epsilon, (low, high) in ((0.0, (0.0, 0.0)), (1.0, (0.3, 0.7))):
        chunks = []
        tuned = finetune_online(offline, "CartPole-v1", steps=200, offline=log, chunk_size=100, epsilon=epsilon,
                                progress=False, on_chunk=chunks.append)
        first = chunks[0]
        acted = first.rows.actions[0][first.valid[0]]
        greedy = np.asarray(offline.act(first.rows.observations[0][first.valid[0]][None]))[0]
        assert low <= float(np.mean(acted != greedy)) <= high
        assert [m["epsilon"] for m in tuned.metrics] == [epsilon, epsilon] and np.isfinite(tuned.metrics[-1]["loss"])
    with pytest.raises(ConfigError, match="epsilon must be a number in"):
        finetune_online(offline, "CartPole-v1", steps=100, chunk_size=100, epsilon=1.5, progress=False)


def test_mixed_replay_draws_its_share_from_the_log():
    import jax
    import jax.numpy as jnp

    import tether
    from tether.engine import DeviceData
    from tether.online import Filled, Mixed, Replay

    log = tether.Dataset.from_transitions(np.full((50, 2), 7.0), np.zeros(50, np.int64), np.ones(50),
                                          np.full((50, 2), 7.0), np.r_[np.zeros(49), 1], np.zeros(50),
                                          tether.Discrete(2))
    online = Replay(jnp.full((10, 2), -3.0), jnp.ones(10, jnp.int32), jnp.zeros(10), jnp.full((10, 2), -3.0),
                    jnp.zeros(10))
    for rows in (0, 5, 16):
        batch = Mixed(DeviceData.from_dataset(log), Filled(online, jnp.int32(10)), rows).sample(
            jax.random.PRNGKey(0), 16)
        from_log = np.asarray(batch.observations[:, 0]) == 7.0
        assert from_log.sum() == rows and np.all(np.asarray(batch.rewards)[from_log] == 1.0)
        assert np.all(np.asarray(batch.has_next_action)[~from_log] == 0.0)  # no logged next action online
        assert batch.mc_returns is None  # only for an algorithm that reads them
    # with Monte-Carlo returns (Cal-QL's): the log's rows carry their return to go, online rows theirs
    to_go = log.returns_to_go(0.9)
    batch = Mixed(DeviceData.from_dataset(log).with_returns(log, 0.9),
                  Filled(online, jnp.int32(10), jnp.full(10, -2.0)), 5).sample(jax.random.PRNGKey(1), 16)
    got = np.asarray(batch.mc_returns)
    assert np.all(got[5:] == -2.0)
    assert all(np.isclose(to_go, g, rtol=1e-6).any() for g in got[:5]) and len(set(got[:5])) > 1


def test_online_returns_to_go_are_written_when_each_episode_ends():
    from tether.online import ReturnsToGo

    to_go = ReturnsToGo(2, 8, gamma=0.5)
    # seed 0: rows 0-2 an episode that ends, row 3 its reset step, rows 4-5 an episode still running;
    # seed 1: rows 0-4 one episode that ends, row 5 its reset step
    steps = [([1, 1], [0, 0], [0, 0]), ([2, 1], [0, 0], [0, 0]), ([4, 1], [0, 0], [1, 0]),
             ([9, 1], [1, 0], [0, 0]), ([1, 8], [0, 0], [0, 1]), ([1, 9], [0, 1], [0, 0])]
    for row, (rewards, resetting, ended) in enumerate(steps):
        to_go.step(row, np.array(rewards, float), np.array(resetting, bool), np.array(ended, bool))
    inf = -np.inf
    np.testing.assert_array_equal(to_go.values[0], [3.0, 4.0, 4.0, inf, inf, inf, inf, inf])
    np.testing.assert_array_equal(to_go.values[1], [2.375, 2.75, 3.5, 5.0, 8.0, inf, inf, inf])
    # after the rows a replay already holds (a staged fine-tune's earlier stages), its first episode
    # starts there
    later = ReturnsToGo(1, 4, gamma=0.5, first=2)
    for row, (reward, ended) in ((2, (1.0, False)), (3, (2.0, True))):
        later.step(row, np.array([reward]), np.array([False]), np.array([ended]))
    np.testing.assert_array_equal(later.values[0], [inf, inf, 2.0, 2.0])


def test_an_offline_run_goes_on_online_from_its_own_parameters():
    import jax

    import tether
    from tether.online import finetune_online

    log = _pendulum_log()
    offline = tether.train(log, "iql", {"hidden": (32, 32)}, steps=200, seeds=2, chunk_size=100,
                           progress=False, diagnostics=False)
    before = [np.asarray(x).copy() for x in jax.tree.leaves(offline.state)]
    kw = dict(steps=750, chunk_size=250, batch_size=64, progress=False)
    tuned = finetune_online(offline, "Pendulum-v1", offline=log, **kw)
    # the offline run keeps its parameters; the fine-tuned one moved from them
    for a, b in zip(before, jax.tree.leaves(offline.state), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    assert tuned.seeds == offline.seeds and tuned.spec == offline.spec
    assert not np.array_equal(np.asarray(jax.tree.leaves(tuned.state)[0]), before[0])
    first, last = tuned.metrics[0], tuned.metrics[-1]
    assert len(tuned.metrics) == 2 * 3 and np.isfinite(first["q_data"]) and np.isfinite(last["q_data"])
    assert first["episode_return"] is not None  # 250 steps: at least one 200-step episode per seed
    # the log's share changes what is learned; the same call twice is the same run
    alone = finetune_online(offline, "Pendulum-v1", offline=log, offline_share=0.0, **kw)
    assert alone.metrics[-1]["loss"] != last["loss"]
    assert finetune_online(offline, "Pendulum-v1", offline=log, **kw).metrics == tuned.metrics
    with pytest.raises(ConfigError, match="CartPole-v1 does not match the run"):
        finetune_online(offline, "CartPole-v1", **kw)
    with pytest.raises(ConfigError, match="Pendulum-v1 does not match the log"):
        finetune_online(offline, "Pendulum-v1", offline=tether.Dataset.from_transitions(
            np.zeros((4, 3)), np.zeros(4, np.int64), np.zeros(4), np.zeros((4, 3)), np.r_[0, 0, 0, 1],
            np.zeros(4), tether.Discrete(2)), **kw)
    with pytest.raises(ConfigError, match="offline_share must be"):
        finetune_online(offline, "Pendulum-v1", offline=log, offline_share=1.5, **kw)


def test_calql_goes_online_with_the_online_episodes_monte_carlo_returns():
    import tether
    from tether.online import finetune_online

    log = _pendulum_log(400)
    # γ = 0.01: a row's Monte-Carlo return is about its reward, which the critic (at a fast rate)
    # learns within these updates, and the penalty pushes the policy's samples below it
    cfg = {"hidden": (16, 16), "num_samples": 2, "gamma": 0.01, "critic_learning_rate": 3e-3}
    offline = tether.train(log, "calql", cfg, steps=100, seeds=1, chunk_size=50, batch_size=32,
                           progress=False, diagnostics=False)
    assert 0.0 < offline.metrics[-1]["bound_rate"] <= 1.0  # the log's returns lift some of its samples
    # the online half alone: a floor there can only come from the online episodes' own returns,
    # known once the first 200-step episode ended within the first chunk
    tuned = finetune_online(offline, "Pendulum-v1", offline=log, offline_share=0.0, steps=400, chunk_size=250,
                            batch_size=32, progress=False)
    rates = [m["bound_rate"] for m in tuned.metrics]
    assert len(rates) == 2 and all(0.0 < r <= 1.0 for r in rates) and np.isfinite(tuned.metrics[-1]["loss"])


def test_the_summary_of_a_fine_tuned_run_states_its_dip_and_regrets():
    """run_summary against sums done by hand: the dip is the lowest chunk's mean below the start's,
    the regret against the start its mean times the finished episodes less what they earned, and
    against scratch the same with scratch's mean episode in place of the start's."""
    from tether.online import run_summary
    from tether.rollouts import Returns

    start = Returns("Hopper-v5", [0, 1], np.array([[100.0, 120.0], [50.0, 50.0]]))
    final = Returns("Hopper-v5", [0, 1], np.array([[200.0, 220.0], [40.0, 60.0]]))
    metrics = [{"seed": 0, "episode_return": 80.0}, {"seed": 1, "episode_return": 70.0},
               {"seed": 0, "episode_return": None}, {"seed": 0, "episode_return": 130.0}]
    out = run_summary([0, 1], metrics, [(3, 330.0), (1, 70.0)], start, final, scratch=[(5, 100.0), (1, 90.0)])
    a, b = out["seeds"]
    assert a["start"]["mean"] == 110.0 and a["start"]["lower"] == pytest.approx(110.0 - 1.96 * np.std([100, 120], ddof=1) / np.sqrt(2))
    assert b["start"]["lower"] == b["start"]["upper"] == 50.0 and "normalized" in a["final"]
    assert (a["lowest_chunk"], a["dip"], b["dip"]) == (80.0, 30.0, 0.0)
    assert (a["regret_vs_start"], b["regret_vs_start"]) == (3 * 110.0 - 330.0, 50.0 - 70.0)
    assert (a["scratch_mean"], a["regret_vs_scratch"], b["regret_vs_scratch"]) == (20.0, 3 * 20.0 - 330.0, 90.0 - 70.0)
    assert out["mean"]["dip"] == 15.0 and out["mean"]["final"] == pytest.approx(130.0)
    bare = run_summary([0], [], [(0, 0.0)])
    assert bare["seeds"][0]["dip"] is None and bare["mean"]["regret_vs_start"] is None and "start" not in bare["seeds"][0]
    # no online episode finished (or none from scratch): no regret, rather than a regret of 0
    none = run_summary([0, 1], [], [(0, 0.0), (2, 10.0)], start, scratch=[(3, 3.0), (0, 0.0)])["seeds"]
    assert [r["regret_vs_start"] for r in none] == [None, 2 * 50.0 - 10.0]
    assert [r["regret_vs_scratch"] for r in none] == [None, None] and none[1]["scratch_mean"] is None


def test_finetune_continues_a_run_folder_into_a_new_one(tmp_path):
    import jax

    import tether
    from helpers import assert_one_line_error, run_cli

    log = _pendulum_log(600)
    log.save(tmp_path / "log.parquet")
    trained = run_cli("train", "--algo", "iql", "--dataset", tmp_path / "log.parquet", "--steps", "100",
                      "--chunk-size", "100", "--batch-size", "32", "--set", "hidden=16,16", "--out", tmp_path / "run",
                      "--no-diagnostics")
    assert trained.returncode == 0, trained.stderr
    proc = run_cli("finetune", tmp_path / "run", "--env", "Pendulum-v1", "--budget", "500", "--out", tmp_path / "tuned",
                   "--eval-episodes", "3", "--scratch")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 4 and lines[0].startswith("iql: 500 online steps × 1 seeds in Pendulum-v1, 50 %")
    tuned, offline = tether.load_run(tmp_path / "tuned"), tether.load_run(tmp_path / "run")
    assert tuned.step == 500 and tuned.spec == offline.spec and tuned.record.dataset.sha256 == tether.data.fingerprint(log)
    assert not np.array_equal(np.asarray(jax.tree.leaves(tuned.state)[0]), np.asarray(jax.tree.leaves(offline.state)[0]))
    assert all(m["episode_return"] is not None for m in tuned.metrics)  # 500 steps: two 200-step episodes
    # the report: the start and the result scored as `tether evaluate` scores them; the two finished
    # online episodes (the third is cut by the budget) against the start and against scratch
    row = json.loads((tmp_path / "tuned" / "finetune.json").read_text())["summary"]["seeds"][0]
    assert row["start"]["mean"] == pytest.approx(float(tether.evaluate(offline, "Pendulum-v1", episodes=3).mean[0]))
    assert row["final"]["mean"] == pytest.approx(float(tether.evaluate(tuned, "Pendulum-v1", episodes=3).mean[0]))
    online = tether.load(tmp_path / "tuned" / "online" / "stage01-seed0.parquet")
    assert online.num_episodes == 3 and online.num_steps == 498  # two reset steps left out
    assert row["online_episodes"] == 2
    assert row["online_return"] == pytest.approx(float(online.episode_returns[:2].sum()), rel=1e-5)
    assert row["regret_vs_start"] == pytest.approx(2 * row["start"]["mean"] - row["online_return"])
    assert row["dip"] == pytest.approx(max(0.0, row["start"]["mean"] - min(m["episode_return"] for m in tuned.metrics)))
    assert row["scratch_episodes"] == 2 and row["scratch_mean"] != row["online_return"] / 2
    assert row["regret_vs_scratch"] == pytest.approx(2 * row["scratch_mean"] - row["online_return"])
    assert lines[1].startswith(f"seed 0: start {row['start']['mean']:.4g} [") and "against scratch" in lines[1]
    # the report: the verdict first, then the seed's row
    assert lines[2] == f"report: {tmp_path / 'tuned' / 'report.html'}"
    md = (tmp_path / "tuned" / "report.md").read_text()
    up = int(row["final"]["mean"] > row["start"]["mean"])
    assert md.splitlines()[2].startswith(f"> **The greedy policy ended above its start in {up} of 1 seeds: mean return "
                                         f"{row['start']['mean']:.4g} → {row['final']['mean']:.4g}")
    assert f"| 0 | {row['start']['mean']:.4g} [" in md and f"{row['regret_vs_scratch']:+.4g} |" in md
    assert "## Stages" not in md and (tmp_path / "tuned" / "report.html").is_file()
    assert run_cli("evaluate", tmp_path / "tuned", "--env", "Pendulum-v1", "--episodes", "1").returncode == 0
    # options of the tabular path, a second run into the same folder, another log: one line each
    assert_one_line_error(run_cli("finetune", tmp_path / "run", "--env", "Pendulum-v1", "--budget", "10",
                                  "--blocks", "2", "--out", tmp_path / "x"), "--blocks apply to a fit folder")
    assert_one_line_error(run_cli("finetune", tmp_path / "run", "--env", "Pendulum-v1", "--budget", "10",
                                  "--stages", "2", "--out", tmp_path / "x"), "0 chunks of 500 steps, fewer than the 2")
    assert_one_line_error(run_cli("finetune", tmp_path / "run", "--env", "Pendulum-v1", "--budget", "10"),
                          "give --out")
    assert_one_line_error(run_cli("finetune", tmp_path / "run", "--env", "Pendulum-v1", "--budget", "10",
                                  "--out", tmp_path / "tuned"), "already holds a run")
    _pendulum_log(300).save(tmp_path / "log.parquet")
    assert_one_line_error(run_cli("finetune", tmp_path / "run", "--env", "Pendulum-v1", "--budget", "10",
                                  "--out", tmp_path / "y"), "is not the dataset", "SHA-256 differs")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    from tether.online import finetune_run

    with pytest.raises(ConfigError, match="epsilon applies to a run with discrete actions; .*run's are continuous"):
        finetune_run(tmp_path / "run", "Pendulum-v1", 10, tmp_path / "e", data=log, epsilon=0.1, eval_episodes=0)
    assert not (tmp_path / "e").exists()
    # an environment that is not the run's: refused, and nothing is left to block a second try
    assert_one_line_error(run_cli("finetune", tmp_path / "run", "--env", "CartPole-v1", "--budget", "10",
                                  "--data", tmp_path / "log.parquet", "--out", tmp_path / "z"),
                          "CartPole-v1 takes discrete ones")
    assert not (tmp_path / "z").exists()


def test_a_staged_finetune_of_a_run_rolls_a_falling_seed_back_and_keeps_a_holding_one(tmp_path, capsys):
    """`tether finetune RUN --stages K`: in each stage a seed whose realised return falls below
    its floor (the log's behaviour in stage 1) by more than the margin is restored to the stage's
    start, and the stage stops; one that holds keeps what it learned. The log's rewards set the
    floor: 0 per step, which Pendulum never reaches, makes every seed fall; −100 per step, which
    it always beats, makes none."""
    import dataclasses

    import jax

    import tether
    from helpers import assert_one_line_error, run_cli
    from tether.online import STAGES_FILE, finetune_run

    log = _pendulum_log(600)
    log.save(tmp_path / "log.parquet")
    trained = run_cli("train", "--algo", "iql", "--dataset", tmp_path / "log.parquet", "--steps", "100", "--seeds", "2",
                      "--chunk-size", "100", "--batch-size", "32", "--set", "hidden=16,16", "--out", tmp_path / "run",
                      "--no-diagnostics")
    assert trained.returncode == 0, trained.stderr
    offline = tether.load_run(tmp_path / "run")
    for reward, falls in ((0.0, True), (-100.0, False)):
        same = dataclasses.replace(log, rewards=np.full_like(log.rewards, reward))
        tuned = finetune_run(tmp_path / "run", "Pendulum-v1", 1000, tmp_path / f"tuned{reward}", data=same,
                             chunk_size=50, stages=2, margin=1.0, progress=False, eval_episodes=0)
        record = json.loads((tmp_path / f"tuned{reward}" / STAGES_FILE).read_text())
        rows = record["rows"]
        assert [(r["stage"], r["seed"]) for r in rows] == [(1, 0), (1, 1), (2, 0), (2, 1)]
        assert record["behavior"]["mean"] == pytest.approx(200 * reward)  # three 200-step episodes
        assert rows[0]["floor"] == pytest.approx(200 * reward - 1.0)  # the behaviour's bound, less the margin
        leaves = zip(jax.tree.leaves(tuned.state), jax.tree.leaves(offline.state), strict=True)
        if falls:
            # episodes end at steps 199 and 400: the rule fires after the 9th chunk of 10, in each stage
            assert all(r["rolled_back"] and r["episodes"] == 2 and r["steps"] == 450 for r in rows)
            assert record["rollbacks"] == 4
            assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in leaves)  # the start, restored
        else:
            assert not any(r["rolled_back"] for r in rows[:2]) and all(r["steps"] == 500 for r in rows[:2])
            assert record["rollbacks"] == rows[2]["rolled_back"] + rows[3]["rolled_back"]  # stage 1 held
            assert all(r["episodes"] == 2 and r["realised"] > r["floor"] for r in rows[:2])
            assert not all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in leaves)
            # stage 2's floor is each seed's own stage-1 bound, less the margin
            assert [r["floor"] for r in rows[2:]] == pytest.approx([r["realised_lower"] - 1.0 for r in rows[:2]])
        assert tuned.step == rows[0]["steps"] + rows[2]["steps"]
        assert sorted({m["stage"] for m in tuned.metrics}) == [1, 2]
        steps = [m["step"] for m in tuned.metrics if m["seed"] == 0]
        assert steps == sorted(steps) and steps[-1] == tuned.step
    # each stage's online data, a Dataset per seed: 500 steps less the 2 spent resetting after the
    # episodes that ended at steps 200 and 401; the third, cut by the stage's end, marked a timeout
    for k in (1, 2):
        part = tether.load(tmp_path / "tuned-100.0" / "online" / f"stage{k:02d}-seed1.parquet")
        assert part.num_steps == 498 and part.num_episodes == 3 and part.timeouts.sum() == 3
        assert part.metadata == {"stage": k, "seed": 1}

    # stopped after stage 1 (here from the stage hook; a kill leaves the same files), then resumed:
    # the same run as without the stop, and stage 1's online data were not collected again
    def stop(stage):
        raise KeyboardInterrupt

    kw = dict(data=dataclasses.replace(log, rewards=np.full_like(log.rewards, -100.0)), chunk_size=50, stages=2,
              margin=1.0, progress=False, eval_episodes=0)  # the scoring is tested with the unstaged command
    with pytest.raises(KeyboardInterrupt):
        finetune_run(tmp_path / "run", "Pendulum-v1", 1000, tmp_path / "cut", on_stage=stop, **kw)
    first = (tmp_path / "cut" / "online" / "stage01-seed0.parquet").stat().st_mtime_ns
    assert not (tmp_path / "cut" / "online" / "stage02-seed0.parquet").exists()
    with pytest.raises(ConfigError, match="cannot resume .*with --stages 2, --no-gate, this command gives --stages 3, the gate"):
        finetune_run(tmp_path / "run", "Pendulum-v1", 1000, tmp_path / "cut", resume=True, **{**kw, "stages": 3},
                     gate=lambda *a: None)
    resumed = finetune_run(tmp_path / "run", "Pendulum-v1", 1000, tmp_path / "cut", resume=True, **kw)
    whole = tether.load_run(tmp_path / "tuned-100.0")
    for a, b in zip(jax.tree.leaves(resumed.state), jax.tree.leaves(whole.state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert resumed.metrics == whole.metrics
    assert json.loads((tmp_path / "cut" / STAGES_FILE).read_text()) == json.loads(
        (tmp_path / "tuned-100.0" / STAGES_FILE).read_text())
    assert (tmp_path / "cut" / "online" / "stage01-seed0.parquet").stat().st_mtime_ns == first

    # stopped within a stage, twice: after stage 1's second chunk is written (no stage is done),
    # then, resumed, after stage 2's fifth. Each chunk on disk is kept and counts toward its stage's
    # steps; the stage goes on from its last chunk's state, with fresh resets
    def kill_at(stage, step):
        def kill(k, chunk):
            if (k, chunk.step) == (stage, step):
                raise KeyboardInterrupt
        return kill

    mid = tmp_path / "mid" / "online"
    with pytest.raises(KeyboardInterrupt):
        finetune_run(tmp_path / "run", "Pendulum-v1", 1000, tmp_path / "mid", on_chunk=kill_at(1, 100), **kw)
    assert sorted(f.name for f in mid.iterdir()) == [
        "stage01-chunk0000000050.npz", "stage01-chunk0000000100.npz", "stage01-state.msgpack"]
    with np.load(mid / "stage01-chunk0000000050.npz") as z:
        first_chunk = z["observations"][1][z["valid"][1]]  # seed 1's rows
    # as if the stop had come between the second chunk's data and its state: that chunk's updates
    # are lost, its data are not, and the stage goes on from its start
    (mid / "stage01-state.msgpack").unlink()
    capsys.readouterr()
    with pytest.raises(KeyboardInterrupt):
        finetune_run(tmp_path / "run", "Pendulum-v1", 1000, tmp_path / "mid", resume=True,
                     on_chunk=kill_at(2, 250), **kw)
    assert "the state after step 100 of stage 1 was not written; it goes on from the stage's start" in " ".join(
        capsys.readouterr().err.split())
    assert sorted(f.name for f in mid.iterdir()) == [
        "stage01-seed0.parquet", "stage01-seed1.parquet",
        *(f"stage02-chunk{step:010d}.npz" for step in range(50, 300, 50)), "stage02-state.msgpack"]
    with np.load(mid / "stage02-chunk0000000250.npz") as z:
        killed_at = z["observations"][0][z["valid"][0]][-1]  # seed 0's last row before the stop
    seen = []
    finished = finetune_run(tmp_path / "run", "Pendulum-v1", 1000, tmp_path / "mid", resume=True,
                            on_chunk=lambda k, chunk: seen.append((k, chunk.step)), **kw)
    assert seen == [(2, step) for step in range(300, 550, 50)]  # the stage goes on after its fifth chunk
    assert sorted(f.name for f in mid.iterdir()) == [f"stage0{k}-seed{s}.parquet" for k in (1, 2) for s in (0, 1)]
    one, two = (tether.load(mid / f"stage0{k}-seed{s}.parquet") for k, s in ((1, 1), (2, 0)))
    np.testing.assert_array_equal(one.observations[:len(first_chunk)], first_chunk)
    # the stop cut stage 2's episode at its 250th step: a timeout there, then an episode from a fresh reset
    cut = int(np.flatnonzero((two.observations == killed_at).all(axis=1))[0])
    assert two.timeouts[cut] and not two.terminals[cut]
    assert not np.array_equal(two.next_observations[cut], two.observations[cut + 1])
    def no_nan(name):
        raise AssertionError(f"{name} in finetune.json")

    rows = json.loads((tmp_path / "mid" / STAGES_FILE).read_text(), parse_constant=no_nan)["rows"]
    assert rows[0]["realised_lower"] is None  # one episode: no interval
    assert [r["steps"] for r in rows] == [500] * 4 and finished.step == 1000
    assert [m["step"] for m in finished.metrics if m["seed"] == 0] == list(range(50, 1050, 50))
    # Pendulum's episodes are 200 steps long. Stage 1: none finished in the 100 steps before its stop,
    # one after it from the fresh reset, the next cut by the stage's end. Stage 2: one before its
    # stop, counted, and one after it
    assert [r["episodes"] for r in rows] == [1, 1, 2, 2]

    # the gate at each stage's end. One that never finds a gain sends every seed that held back to
    # its stage's start: the offline parameters, after both stages
    def never(candidate, incumbent, log, online):
        assert [d.num_steps for d in online] in ([498, 498], [996, 996])  # each seed's online data so far
        return [{"deploy": False} for _ in candidate.seeds]

    shut = finetune_run(tmp_path / "run", "Pendulum-v1", 1000, tmp_path / "shut", gate=never, **kw)
    record = json.loads((tmp_path / "shut" / STAGES_FILE).read_text())
    assert record["gated"] and record["gate_keeps"] == 4 and not any(r["rolled_back"] for r in record["rows"])
    # the policy deployed in stage 2 is stage 1's start, so its floor is too: the behaviour's bound
    assert [r["floor"] for r in record["rows"][2:]] == [r["floor"] for r in record["rows"][:2]]
    for a, b in zip(jax.tree.leaves(shut.state), jax.tree.leaves(offline.state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # FQE's paired gain (tiny: 200 updates, 3 refits); a seed it keeps goes on from its stage's start
    from tether.engine.folder import RunFolder, read_state
    from tether.ope.stages import stage_gate

    gated = finetune_run(tmp_path / "run", "Pendulum-v1", 1000, tmp_path / "fqe", **kw,
                         gate=stage_gate(steps=200, bootstrap=3, config={"hidden": (16, 16)}))
    rows = json.loads((tmp_path / "fqe" / STAGES_FILE).read_text())["rows"]
    for r in rows:
        g = r["gate"]
        assert g["method"] == "fqe" and g["gain"] == pytest.approx(g["candidate"] - g["incumbent"])
        assert g["gain_lower"] < g["gain"] < g["gain_upper"] and g["deploy"] == (g["gain_lower"] > 0)
    template = (offline.state, tether.engine.init_keys(gated.settings))
    _, (after_one, _) = read_state(RunFolder(tmp_path / "fqe").checkpoints()[0], template)
    for i, r in enumerate(rows[2:]):
        same = all(np.array_equal(np.asarray(a)[i], np.asarray(b)[i])
                   for a, b in zip(jax.tree.leaves(gated.state), jax.tree.leaves(after_one), strict=True))
        assert same != r["gate"]["deploy"]
    assert_one_line_error(run_cli("finetune", tmp_path / "run", "--env", "Pendulum-v1", "--budget", "400",
                                  "--margin", "1", "--out", tmp_path / "m"), "--margin applies to a staged")
    # the command, on the log whose behaviour no seed reaches: each stage is one chunk, rolled back at its end
    dataclasses.replace(log, rewards=np.zeros_like(log.rewards)).save(tmp_path / "perfect.parquet")
    proc = run_cli("finetune", tmp_path / "run", "--env", "Pendulum-v1", "--budget", "1000", "--stages", "2",
                   "--eval-episodes", "1",
                   "--data", tmp_path / "perfect.parquet", "--out", tmp_path / "cli")
    assert proc.returncode == 0, proc.stderr
    said = [line for line in proc.stdout.splitlines() if line.startswith("stage ")]
    assert len(said) == 4 and all(line.endswith("rolled back to the stage's start") for line in said), said
    assert (tmp_path / "cli" / STAGES_FILE).is_file()
    md = (tmp_path / "cli" / "report.md").read_text()
    assert md.count("| rolled back to the stage's start |") == 4 and "rollbacks: 4; the gate kept" in md
