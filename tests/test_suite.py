"""The benchmark datasets: regenerated bit-identically from their names, checked against the
registry, cached under TETHER_DATA_DIR, loadable by name from the library and the CLI."""

import json
import logging
from dataclasses import replace

import numpy as np
import pytest

import tether
from helpers import run_cli as tether_cli
from tether.data import Dataset, Discrete
from tether.data.dataset import fingerprint
from tether.envs import suite
from tether.envs.behavior import EpsilonGreedy, acrobot_expert, cartpole_expert
from tether.errors import DatasetError

ARRAYS = ("observations", "actions", "rewards", "terminals", "timeouts", "episode_starts",
          "final_observations", "behavior_probs")
NAMES = [f"{env}-{level}-v0" for env in ("cartpole", "acrobot")
         for level in ("random", "medium", "expert", "mixed", "narrow")]
SMALL = 1_500  # steps of the small sets that check determinism
# Full-size sets checked against the registry in the fast tests: the one the CLI tests load.
# Acrobot's mixed set (a union of three policies, and the floating-point-heaviest dynamics) costs
# 12 s and is the slow tier's, with the others; the small sets' determinism is checked below.
FAST_FULL = ["cartpole-narrow-v0"]

_full: dict[str, Dataset] = {}
_small: dict[str, Dataset] = {}
_generate = suite.generate  # tests below replace suite.generate to count calls


def full(name: str) -> Dataset:
    """A full-size set, generated once per test session."""
    if name not in _full:
        _full[name] = _generate(name)
    return _full[name]


def small(name: str) -> Dataset:
    """A set at SMALL steps, generated once per test session (the tests that read one)."""
    if name not in _small:
        _small[name] = _generate(name, steps=SMALL)
    return _small[name]


@pytest.fixture
def data_dir(tmp_path, monkeypatch):
    path = tmp_path / "datasets"
    monkeypatch.setenv("TETHER_DATA_DIR", str(path))
    return path


def assert_identical(a: Dataset, b: Dataset) -> None:
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y), name
    assert a.action_space == b.action_space and a.metadata == b.metadata


# ---------------------------------------------------------------------- the registry


def test_every_name_is_registered_with_what_list_shows():
    # the discrete sets, in order; the continuous ones are tests/test_suite_continuous.py's
    assert [n for n in suite.names() if suite.get(n).env in suite.ENVS.values()] == NAMES
    for name in NAMES:
        e = suite.get(name)
        assert e.steps >= suite.STEPS and e.episodes > 0 and len(e.digest) == 64
        assert np.isfinite(e.return_mean) and f"{e.env.env_id} {e.level}:" in e.description


@pytest.mark.parametrize("name", NAMES)
def test_regeneration_is_bit_identical(name):
    a, b = small(name), suite.generate(name, steps=SMALL)  # two generations (the first kept for the tests below)
    assert_identical(a, b)
    assert fingerprint(a) == fingerprint(b)
    assert a.num_steps >= SMALL and a.metadata["source"] == "tether.envs.suite"
    assert a.metadata["env_id"] == suite.get(name).env.env_id and a.metadata["gamma"] == 0.99


def test_names_do_not_share_episodes():
    # each set's seeds come from its own name: no two sets start an episode from the same state
    for env in ("cartpole", "acrobot"):
        sets = [small(n) for n in NAMES if n.startswith(env)]
        firsts = np.concatenate([ds.observations[ds.episode_starts] for ds in sets])
        assert len(np.unique(firsts, axis=0)) == len(firsts), env


def check_against_registry(name):
    if name.startswith("acrobot") and not suite.on_reference_platform():
        pytest.skip("Acrobot's bits depend on libm and FMA; digests recorded on x86-64 Linux + FMA")
    ds = full(name)
    e = suite.get(name)
    assert (ds.num_steps, ds.num_episodes) == (e.steps, e.episodes)
    assert ds.episode_returns.mean() == pytest.approx(e.return_mean, abs=1e-9)
    assert ds.episode_returns.std() == pytest.approx(e.return_std, abs=1e-9)
    assert fingerprint(ds) == e.digest
    assert suite.probs_digest(ds) == e.probs_digest
    assert ds.metadata == e.metadata()
    # whole episodes until the target: one episode fewer would not reach it
    assert ds.num_steps - ds.episode_lengths[-1] < suite.STEPS <= ds.num_steps or e.level == "mixed"


@pytest.mark.parametrize("name", FAST_FULL)
def test_full_size_set_matches_the_registry(name):
    check_against_registry(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in NAMES if n not in FAST_FULL])
def test_every_full_size_set_matches_the_registry(name):
    check_against_registry(name)


def test_reference_returns_are_what_the_policies_score():
    for key, env in suite.ENVS.items():
        if key == "acrobot" and not suite.on_reference_platform():
            continue  # its chaotic dynamics carry a last-bit libm difference (see README)
        assert suite.reference_returns(key) == pytest.approx((env.random_return, env.expert_return),
                                                             abs=1e-9)
    # the levels are ordered, and medium is about halfway from random to expert
    for key, env in suite.ENVS.items():
        ret = {lv: suite.get(f"{key}-{lv}-v0").return_mean for lv in ("random", "medium", "expert")}
        assert ret["random"] < ret["medium"] < ret["expert"]
        assert 35 < env.normalized_score(ret["medium"]) < 65


# ---------------------------------------------------------------------- behaviour and flags


def test_behavior_probs_are_exactly_those_of_epsilon_greedy():
    ds = full("cartpole-narrow-v0")
    eps, n = suite.NARROW_EPSILON, 2
    greedy = ds.actions == cartpole_expert(ds.observations)
    assert np.all(ds.behavior_probs[greedy] == np.float32(1 - eps + eps / n))
    assert np.all(ds.behavior_probs[~greedy] == np.float32(eps / n))
    # the other action is rare but present: about ε/n of the steps (binomial, ±5 sd)
    off = int((~greedy).sum())
    assert abs(off - ds.num_steps * eps / n) < 5 * np.sqrt(ds.num_steps * eps / n)

    for name in (n for n in NAMES if not n.endswith("mixed-v0")):  # mixed: see the next test
        ds = small(name)
        env = suite.get(name).env
        expected = env.policy(suite.get(name).epsilon).probs(ds.observations, ds.actions)
        assert np.array_equal(ds.behavior_probs, expected), name
    assert np.all(small("acrobot-random-v0").behavior_probs == np.float32(1 / 3))


def test_mixed_sets_hold_each_part_with_its_own_probabilities():
    ds = suite.generate("acrobot-mixed-v0", steps=3 * SMALL)
    env = suite.ENVS["acrobot"]
    # the parts follow each other in MIXED_PARTS order, random first (all probs 1/3): the first
    # other probability starts an episode, after the random part's share of the steps
    first = np.flatnonzero(ds.behavior_probs != np.float32(1 / 3))[0]
    part = int(np.searchsorted(ds.episode_starts, first, side="right") - 1)
    assert ds.episode_starts[part] == first and first >= SMALL
    random_rows = slice(0, int(ds.episode_starts[part]))
    assert np.all(ds.behavior_probs[random_rows] == np.float32(1 / 3))
    rest = slice(int(ds.episode_starts[part]), None)
    medium, expert = ({float(np.float32(p)) for p in (1 - eps + eps / 3, eps / 3)}
                      for eps in (env.medium_epsilon, suite.EXPERT_EPSILON))
    seen = set(np.unique(ds.behavior_probs[rest]).tolist())
    assert seen <= medium | expert and seen & medium and seen & expert
    assert len(np.unique(ds.observations[ds.episode_starts], axis=0)) == ds.num_episodes


def test_time_limits_are_timeouts_and_failures_terminals():
    ds = full("cartpole-narrow-v0")
    assert np.all(ds.episode_lengths == 500)
    last = ds.episode_ends - 1
    assert np.all(ds.timeouts[last]) and not ds.terminals.any()
    assert ds.timeouts.sum() == ds.num_episodes
    for name in ("cartpole-random-v0", "acrobot-random-v0", "acrobot-expert-v0"):
        ds = small(name)
        last = ds.episode_ends - 1
        cut = ds.episode_lengths == 500
        assert np.all(ds.timeouts[last] == cut) and np.all(ds.terminals[last] == ~cut), name
        assert ds.terminals.sum() + ds.timeouts.sum() == ds.num_episodes
    # Acrobot's reward is -1 per step until the swing-up, which ends the episode with 0
    expert = small("acrobot-expert-v0")
    assert np.all(expert.rewards[expert.terminals] == 0)


def test_experts_act_the_same_on_one_observation_and_a_batch():
    rng = np.random.default_rng(0)
    for expert, dim in ((cartpole_expert, 4), (acrobot_expert, 6)):
        obs = rng.normal(size=(64, dim)).astype(np.float32)
        assert np.array_equal(expert(obs), [int(expert(o)) for o in obs])
    with pytest.raises(ValueError, match="epsilon"):
        EpsilonGreedy(cartpole_expert, 2, 1.5)


def test_concatenate_keeps_episodes_and_refuses_other_spaces(tiny_discrete, tiny_continuous):
    one = Dataset.concatenate([tiny_discrete], metadata=tiny_discrete.metadata, origin="one")
    assert_identical(one, tiny_discrete)  # its last, unfinished episode may stay the last
    a = suite.generate("cartpole-expert-v0", steps=600)
    b = suite.generate("cartpole-random-v0", steps=100)
    ab = Dataset.concatenate([a, b], origin="ab")
    assert ab.num_episodes == a.num_episodes + b.num_episodes
    assert np.array_equal(ab.next_observations, np.concatenate([a.next_observations,
                                                                b.next_observations]))
    assert np.array_equal(ab.behavior_probs, np.concatenate([a.behavior_probs, b.behavior_probs]))
    with pytest.raises(DatasetError, match="continues|neither terminal nor timeout"):
        Dataset.concatenate([tiny_discrete, tiny_discrete])  # the unfinished episode in the middle
    with pytest.raises(DatasetError, match="cannot concatenate"):
        Dataset.concatenate([a, tiny_continuous])


# ---------------------------------------------------------------------- cache and loading


def test_cache_dir_honours_tether_data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("TETHER_DATA_DIR", str(tmp_path / "mine"))
    assert suite.cache_dir() == tmp_path / "mine"
    assert suite.cache_path("cartpole-expert-v0") == tmp_path / "mine" / "cartpole-expert-v0.parquet"
    monkeypatch.delenv("TETHER_DATA_DIR")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert suite.cache_dir() == tmp_path / "home" / ".cache" / "tether" / "datasets"


def test_load_by_name_generates_once_then_reads_the_cache(data_dir, monkeypatch):
    name = "cartpole-narrow-v0"
    calls = []
    monkeypatch.setattr(suite, "generate", lambda n, steps=None: calls.append(n) or full(n))
    first = tether.load(name)
    assert calls == [name] and (data_dir / f"{name}.parquet").is_file()
    assert [p.name for p in data_dir.iterdir()] == [f"{name}.parquet"]  # no temporary left
    second = tether.load(name)
    assert calls == [name]  # a cache hit
    assert_identical(first, second)
    assert second.origin == name and fingerprint(second) == suite.get(name).digest


@pytest.mark.parametrize("damage", ["other data", "not parquet"])
def test_a_damaged_cache_is_regenerated(data_dir, caplog, monkeypatch, damage):
    name = "cartpole-narrow-v0"
    path = suite.cache_path(name)
    path.parent.mkdir(parents=True)
    if damage == "other data":
        small("cartpole-expert-v0").save(path)
    else:
        path.write_bytes(b"PAR1 garbage")
    # the regeneration is the session's own generation of the full set (test_full_size_set_matches_
    # the_registry checks it), not a third one of 100 000 steps: load must ask for it, at full size
    calls = []
    monkeypatch.setattr(suite, "generate", lambda n, steps=None: calls.append((n, steps)) or full(n))
    with caplog.at_level(logging.WARNING, logger="tether.envs.suite"):
        ds = tether.load(name)
    assert calls == [(name, None)]
    assert "regenerating" in caplog.text and "nothing is lost" in caplog.text
    assert fingerprint(ds) == suite.get(name).digest
    assert fingerprint(tether.load(path)) == suite.get(name).digest  # the file was overwritten


def test_another_platforms_generation_is_kept_and_trusted_by_its_own_digest(data_dir, monkeypatch,
                                                                           caplog):
    # as on a machine whose floating point differs from the reference: the registry's digest
    # never matches, so the set is generated once, tagged with its own digests, then read back
    name = "cartpole-narrow-v0"
    calls = []
    monkeypatch.setitem(suite.REGISTRY, name, replace(suite.get(name), digest="0" * 64))
    monkeypatch.setattr(suite, "_warned", set())
    monkeypatch.setattr(suite, "generate",
                        lambda n, steps=None: calls.append(n) or full(n))
    with caplog.at_level(logging.WARNING, logger="tether.envs.suite"):
        first = tether.load(name)
        second = tether.load(name)
    assert calls == [name] and caplog.text.count("differs from the registry's digest") == 1
    assert second.metadata["generated_here"]["platform"] == suite.platform_tag()
    assert_identical(first, second)
    # a damaged file fails its own digest and is regenerated
    damaged = replace(second, rewards=second.rewards + 1)
    damaged.save(suite.cache_path(name))
    tether.load(name)
    assert calls == [name, name]


def test_files_still_load_by_path_and_unknown_names_show_close_ones(tmp_path):
    path = tmp_path / "small.npz"
    suite.generate("acrobot-expert-v0", steps=200).save(path)
    assert tether.load(path).num_steps >= 200 and tether.load(str(path)).discrete
    with pytest.raises(DatasetError) as err:
        tether.load("cartpole-expret-v0")
    msg = str(err.value)
    assert msg.startswith("no such file or dataset name 'cartpole-expret-v0'; did you mean cartpole-expert-v0")
    assert "acrobot-random-v0" not in msg and "`tether dataset list`" in msg  # close names only
    with pytest.raises(DatasetError) as err:
        tether.load("zzzz")
    assert "did you mean" not in str(err.value) and "`tether dataset list`" in str(err.value)
    with pytest.raises(DatasetError, match="no such file: .*missing.parquet$"):
        tether.load(tmp_path / "missing.parquet")
    with pytest.raises(DatasetError, match=f"{tmp_path} is a folder, not a dataset file"):
        tether.load(tmp_path)


def test_an_unwritable_cache_says_what_to_set(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("TETHER_DATA_DIR", str(blocker / "datasets"))
    monkeypatch.setattr(suite, "generate", lambda n, steps=None: full(n))
    with pytest.raises(DatasetError, match="cannot cache cartpole-narrow-v0 .*TETHER_DATA_DIR"):
        tether.load("cartpole-narrow-v0")


# ---------------------------------------------------------------------- the command line


def test_dataset_list_shows_every_name_and_generates_nothing(data_dir):
    data_dir.mkdir()
    full("cartpole-narrow-v0").save(suite.cache_path("cartpole-narrow-v0"))
    proc = tether_cli("dataset", "list")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    for name in NAMES:
        row = next(line for line in lines if line.split()[:1] == [name])
        e = suite.get(name)
        assert f"{e.steps:,}" in row and f"{e.episodes:,}" in row
        assert f"{e.return_mean:.1f} ± {e.return_std:.1f}" in row
        assert row.split()[-1] == ("yes" if name == "cartpole-narrow-v0" else "no")
    assert str(data_dir) in proc.stdout
    assert [p.name for p in data_dir.iterdir()] == ["cartpole-narrow-v0.parquet"]


def test_dataset_info_and_validate_take_names(data_dir):
    data_dir.mkdir()
    full("cartpole-narrow-v0").save(suite.cache_path("cartpole-narrow-v0"))
    proc = tether_cli("dataset", "info", "cartpole-narrow-v0", "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["steps"] == 100_000 and info["episodes"] == 200 and info["timeouts"] == 200
    assert info["metadata"]["level"] == "narrow" and info["metadata"]["epsilon"] == 0.005
    table = tether_cli("dataset", "info", "cartpole-narrow-v0")
    assert table.returncode == 0 and "cartpole-narrow-v0" in table.stdout
    assert tether_cli("dataset", "validate", "cartpole-narrow-v0").returncode == 0
    bad = tether_cli("dataset", "validate", "cartpole-narow-v0")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert "did you mean cartpole-narrow-v0" in bad.stderr and "acrobot" not in bad.stderr


def test_a_discrete_space_for_every_set():
    for name in NAMES:
        ds = small(name)  # generated once per session at SMALL steps, the space as at any size
        assert ds.action_space == Discrete(suite.get(name).env.n_actions)
