"""Dataset.validate() and Dataset.from_transitions: each refusal names field, row and origin."""

from dataclasses import replace

import numpy as np
import pytest

from tether.data import Box, Dataset, DatasetError, Discrete

# ---------------------------------------------------------------- validate()


def test_valid_datasets_pass(tiny_discrete, tiny_continuous):
    assert tiny_discrete.validate() is tiny_discrete
    assert tiny_continuous.validate() is tiny_continuous


def test_nan_in_observations_names_field_first_row_and_origin(tiny_discrete):
    tiny_discrete.observations[4, 1] = np.nan
    tiny_discrete.observations[6, 0] = np.nan
    with pytest.raises(
        DatasetError,
        match=r"^observations has 2 rows with NaN values \(first at row 4\) in tiny\.parquet$",
    ):
        tiny_discrete.validate()


def test_nan_in_rewards(tiny_discrete):
    tiny_discrete.rewards[3] = np.nan
    with pytest.raises(
        DatasetError,
        match=r"^rewards has 1 rows with NaN values \(first at row 3\) in tiny\.parquet$",
    ):
        tiny_discrete.validate()


def test_inf_in_rewards(tiny_discrete):
    tiny_discrete.rewards[5] = -np.inf
    with pytest.raises(
        DatasetError, match=r"^rewards has 1 rows with infinite values \(first at row 5\)"
    ):
        tiny_discrete.validate()


def test_inf_in_observations(tiny_discrete):
    tiny_discrete.observations[2, 0] = np.inf
    with pytest.raises(
        DatasetError, match=r"^observations has 1 rows with infinite values \(first at row 2\)"
    ):
        tiny_discrete.validate()


def test_inf_in_final_observations(tiny_discrete):
    tiny_discrete.final_observations[1, 1] = np.inf
    with pytest.raises(
        DatasetError,
        match=r"^final_observations has 1 rows with infinite values \(first at row 1\)",
    ):
        tiny_discrete.validate()


def test_nan_in_continuous_actions(tiny_continuous):
    tiny_continuous.actions[3, 1] = np.nan
    with pytest.raises(
        DatasetError, match=r"^actions has 1 rows with NaN values \(first at row 3\) in tiny\.npz$"
    ):
        tiny_continuous.validate()


@pytest.mark.parametrize("field", ["actions", "rewards", "terminals", "timeouts", "behavior_probs"])
def test_mismatched_lengths(tiny_discrete, field):
    setattr(tiny_discrete, field, getattr(tiny_discrete, field)[:6])
    with pytest.raises(
        DatasetError, match=rf"^{field} has 6 rows but observations has 7 in tiny\.parquet$"
    ):
        tiny_discrete.validate()


def test_float64_observations_constructed_directly(tiny_discrete):
    ds = replace(tiny_discrete, observations=tiny_discrete.observations.astype(np.float64))
    with pytest.raises(
        DatasetError, match=r"^observations must be float32, got float64 in tiny\.parquet$"
    ):
        ds.validate()


def test_float_actions_for_a_discrete_space(tiny_discrete):
    ds = replace(tiny_discrete, actions=tiny_discrete.actions.astype(np.float32))
    with pytest.raises(
        DatasetError, match=r"^actions must be int64 for a discrete action space, got float32"
    ):
        ds.validate()


def test_one_dimensional_observations(tiny_discrete):
    ds = replace(tiny_discrete, observations=tiny_discrete.observations[:, 0].copy())
    with pytest.raises(
        DatasetError, match=r"^observations must have 2 dimension\(s\), got shape \(7,\)"
    ):
        ds.validate()


def test_box_actions_with_wrong_width(tiny_continuous):
    ds = replace(tiny_continuous, action_space=Box(low=(-1.0,) * 3, high=(2.0,) * 3))
    with pytest.raises(DatasetError, match=r"^actions have 2 columns but the action space has 3"):
        ds.validate()


@pytest.mark.parametrize(("row", "value"), [(5, 3), (1, -1)])
def test_discrete_action_out_of_range(tiny_discrete, row, value):
    tiny_discrete.actions[row] = value
    with pytest.raises(
        DatasetError, match=rf"^actions has 1 values outside 0\.\.2 \(first at row {row}: {value}\)"
    ):
        tiny_discrete.validate()


def test_continuous_action_out_of_bounds(tiny_continuous):
    tiny_continuous.actions[3] = [0.0, 2.5]
    tiny_continuous.actions[4] = [-1.5, 0.0]
    with pytest.raises(
        DatasetError,
        match=r"^actions has 2 rows outside the action space bounds "
        r"\(first at row 3: \[0\.0, 2\.5\], "
        r"low \[-1\.0, -1\.0\], high \[1\.0, 2\.0\]\) in tiny\.npz$",
    ):
        tiny_continuous.validate()


def test_actions_exactly_on_the_bounds_are_inside(tiny_continuous):
    tiny_continuous.actions[:] = [[-1.0, -1.0], [1.0, 2.0], [1.0, -1.0], [-1.0, 2.0], [0.0, 0.0]]
    tiny_continuous.validate()


def test_empty_dataset():
    ds = Dataset(
        observations=np.zeros((0, 2), np.float32),
        actions=np.zeros(0, np.int64),
        rewards=np.zeros(0, np.float32),
        terminals=np.zeros(0, bool),
        timeouts=np.zeros(0, bool),
        episode_starts=np.zeros(0, np.int64),
        final_observations=np.zeros((0, 2), np.float32),
        action_space=Discrete(2),
        origin="empty.npz",
    )
    with pytest.raises(DatasetError, match=r"^the dataset is empty \(0 steps\) in empty\.npz$"):
        ds.validate()


def test_episode_of_zero_steps(tiny_discrete):
    ds = replace(
        tiny_discrete,
        episode_starts=np.array([0, 3, 3, 5], np.int64),
        final_observations=np.zeros((4, 2), np.float32),
    )
    with pytest.raises(
        DatasetError, match=r"^episode 1 has zero steps \(it starts at row 3\) in tiny\.parquet$"
    ):
        ds.validate()


def test_episode_starts_must_begin_at_row_0(tiny_discrete):
    ds = replace(tiny_discrete, episode_starts=np.array([1, 3, 5], np.int64))
    with pytest.raises(DatasetError, match=r"^episode_starts must begin with row 0"):
        ds.validate()


def test_final_observations_one_row_per_episode(tiny_discrete):
    ds = replace(tiny_discrete, final_observations=tiny_discrete.final_observations[:2])
    with pytest.raises(
        DatasetError,
        match=r"^final_observations has shape \(2, 2\), expected \(3, 2\): one row per episode",
    ):
        ds.validate()


def test_non_final_episode_ending_with_neither_terminal_nor_timeout(tiny_discrete):
    tiny_discrete.terminals[2] = False
    with pytest.raises(
        DatasetError,
        match=r"^episode 0 ends at row 2 with neither terminal nor timeout set, "
        r"and it is not the last episode of the log in tiny\.parquet$",
    ):
        tiny_discrete.validate()


def test_terminal_set_mid_episode(tiny_discrete):
    tiny_discrete.terminals[1] = True
    with pytest.raises(
        DatasetError,
        match=r"^terminals\[1\] is set but episode 0 continues to row 2 in tiny\.parquet$",
    ):
        tiny_discrete.validate()


def test_timeout_set_mid_episode(tiny_discrete):
    tiny_discrete.timeouts[5] = True
    with pytest.raises(
        DatasetError, match=r"^timeouts\[5\] is set but episode 2 continues to row 6"
    ):
        tiny_discrete.validate()


def test_behavior_prob_of_zero(tiny_discrete):
    tiny_discrete.behavior_probs[2] = 0.0
    with pytest.raises(
        DatasetError,
        match=r"^behavior_probs has 1 values not in \(0, 1\] \(first at row 2: 0\.0\); "
        r"a logged action cannot have probability 0 in tiny\.parquet$",
    ):
        tiny_discrete.validate()


def test_behavior_prob_above_one_is_refused_only_for_discrete(tiny_discrete, tiny_continuous):
    tiny_discrete.behavior_probs[6] = 1.5
    with pytest.raises(
        DatasetError, match=r"^behavior_probs has 1 values not in \(0, 1\] \(first at row 6: 1\.5\)"
    ):
        tiny_discrete.validate()
    # For a Box these are densities, which may exceed 1.
    replace(tiny_continuous, behavior_probs=np.full(5, 3.0, np.float32)).validate()


# ---------------------------------------------------------------- from_transitions


def test_from_transitions_builds_episodes_and_next_index(tiny_discrete):
    ds = tiny_discrete
    assert ds.num_steps == 7 and ds.num_episodes == 3 and ds.obs_dim == 2
    assert ds.episode_starts.dtype == np.int64
    assert ds.episode_starts.tolist() == [0, 3, 5]
    assert ds.episode_lengths.tolist() == [3, 2, 2]
    assert ds.episode_index.tolist() == [0, 0, 0, 1, 1, 2, 2]
    assert ds.final_observations.tolist() == [[100, 101], [102, 103], [104, 105]]
    # Rows 7, 8, 9 of concat(observations, final_observations) are the three final observations.
    assert ds.next_index.tolist() == [1, 2, 7, 4, 8, 6, 9]
    expected_next = np.concatenate([ds.observations[1:], [[0, 0]]])
    expected_next[[2, 4, 6]] = [[100, 101], [102, 103], [104, 105]]
    np.testing.assert_array_equal(ds.next_observations, expected_next)
    assert ds.episode_returns.tolist() == [3.0, -0.5, 3.0]
    assert ds.actions.dtype == np.int64 and ds.rewards.dtype == np.float32


def test_from_transitions_allows_an_unfinished_final_episode(tiny_discrete):
    assert not tiny_discrete.terminals[-1] and not tiny_discrete.timeouts[-1]
    assert tiny_discrete.episode_starts[-1] == 5


def test_from_transitions_keeps_timeouts_apart_from_terminals(tiny_discrete, tiny_continuous):
    assert tiny_discrete.terminals.tolist() == [False, False, True, False, False, False, False]
    assert tiny_discrete.timeouts.tolist() == [False, False, False, False, True, False, False]
    assert tiny_continuous.terminals.tolist() == [False, False, True, False, False]
    assert tiny_continuous.timeouts.tolist() == [False, False, False, False, True]


def test_from_transitions_ends_one_episode_when_terminal_and_timeout_coincide():
    ds = Dataset.from_transitions(
        np.zeros((2, 1)), [0, 0], [0, 0], np.zeros((2, 1)), [1, 0], [1, 1], Discrete(1)
    )
    assert ds.episode_starts.tolist() == [0, 1]
    assert ds.terminals.tolist() == [True, False] and ds.timeouts.tolist() == [True, True]


def _transitions(ds: Dataset) -> dict:
    return dict(
        observations=ds.observations,
        actions=ds.actions,
        rewards=ds.rewards,
        next_observations=ds.next_observations,
        terminals=ds.terminals,
        timeouts=ds.timeouts,
        action_space=ds.action_space,
        origin="log.npz",
    )


def test_from_transitions_refuses_inconsistent_next_observations(tiny_discrete):
    t = _transitions(tiny_discrete)
    t["next_observations"][3] = [9, 9]
    t["next_observations"][5] = [9, 9]
    with pytest.raises(
        DatasetError,
        match=r"^next_observations\[3\] differs from observations\[4\] although row 3 ends no "
        r"episode \(2 such rows\) in log\.npz$",
    ):
        Dataset.from_transitions(**t)


def test_from_transitions_reports_nan_observations_as_nan(tiny_discrete):
    t = _transitions(tiny_discrete)
    t["observations"][1, 0] = np.nan
    t["next_observations"][0, 0] = np.nan
    with pytest.raises(
        DatasetError,
        match=r"^observations has 1 rows with NaN values \(first at row 1\) in log\.npz$",
    ):
        Dataset.from_transitions(**t)


def test_from_transitions_refuses_mismatched_lengths(tiny_discrete):
    t = _transitions(tiny_discrete)
    t["timeouts"] = t["timeouts"][:5]
    with pytest.raises(
        DatasetError,
        match=r"^observations has 7 rows but next_observations has 7, terminals 7, timeouts 5",
    ):
        Dataset.from_transitions(**t)


def test_from_transitions_refuses_next_observations_of_another_shape(tiny_discrete):
    t = _transitions(tiny_discrete)
    t["next_observations"] = np.zeros((7, 3), np.float32)
    with pytest.raises(
        DatasetError, match=r"^next_observations has shape \(7, 3\) but observations has \(7, 2\)"
    ):
        Dataset.from_transitions(**t)


def test_from_transitions_casts_integer_and_float64_input(tiny_continuous):
    t = _transitions(tiny_continuous)
    t["observations"] = t["observations"].astype(np.float64)
    t["next_observations"] = t["next_observations"].astype(np.float64)
    t["actions"] = t["actions"].astype(np.float64)
    ds = Dataset.from_transitions(**t)
    assert ds.observations.dtype == np.float32 and ds.actions.dtype == np.float32
    np.testing.assert_array_equal(ds.final_observations, tiny_continuous.final_observations)


def test_from_transitions_of_nothing_is_empty():
    with pytest.raises(DatasetError, match=r"^the dataset is empty \(0 steps\) in dataset$"):
        Dataset.from_transitions(np.zeros((0, 2)), [], [], np.zeros((0, 2)), [], [], Discrete(2))
