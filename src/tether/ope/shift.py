"""State-distribution shift: where would the policy take the system, and has the data been there?

The overlap check (behavior.overlap, continuous_overlap) asks whether the policy's actions at the
*logged* states are ones the behaviour takes. A policy can pass it and still lead the system,
step by step, into states the data never visits, where every Q̂ (FQE's, the model term of DR) is
extrapolation. This check predicts that drift:

1. a one-step model of the dynamics and of termination is fitted on the logged transitions, on
   the engine: an MLP of normalised observations and one-hot or unit actions gives s' − s (least
   squares on the steps that continue), and a second MLP of (s, a, s') the probability that the
   step ends the episode (cross-entropy);
2. from up to STARTS logged initial states, the policy acts in that model for H steps (H = the
   effective horizon 1/(1 − γ), at most MAX_HORIZON and the longest logged episode), and each
   predicted episode ends at a step with the model's probability of it ending there;
3. every predicted state is "off the data" when its distance to the nearest logged observation
   (normalised units) exceeds the 99th percentile of the same distance for held-out logged
   observations: logged states themselves are off the data 1 % of the time.

Model error alone also moves predicted states off the data, so the same model is driven by a
control with no shift of its own: the nearest-neighbour clone of the behaviour, which at each
predicted state takes the logged action of the nearest logged state. The policy is flagged when
its share of off-data states (over the predicted episodes still running) is well above both the
control's and FLAG_SHARE.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tether.algos.core import Algorithm, Batch, Metrics, Spec
from tether.algos.nets import MLP
from tether.data.dataset import Dataset
from tether.ope.core import OPEError, effective_horizon
from tether.progress import Progress

STEPS = 20_000  # the model's updates: at 3 000 the line test's episodes ended 2 to 3 steps late
STARTS = 256  # logged initial states the rollouts begin from, at most
MAX_HORIZON = 100
REFERENCE = 20_000  # logged observations the nearest-neighbour distances are measured to, at most
HELD_OUT = 2_000  # other logged observations that set the threshold
QUANTILE = 0.99
FLAG_SHARE = 0.05  # below this share of off-data states nothing is flagged
TIE = 1e-6  # a held-out quantile distance at or below this: the observations repeat (float32 noise)
MIN_STEPS = 100  # below this the check refuses: too few steps to fit a model and hold out
FLAG_RATIO = 2.0  # ... nor when the policy's share is under this multiple of the control's


@dataclass(frozen=True)
class DynamicsConfig:  # a deterministic one-step model: least squares on Δs (MOPO's members without their variance) and a termination logit
    learning_rate: float = 1e-3
    hidden: tuple[int, ...] = (64, 64)


class DynamicsState(NamedTuple):
    params: dict
    opt_state: optax.OptState


def _features(actions: jax.Array, spec: Spec) -> jax.Array:
    if spec.action_space.kind == "discrete":
        return jax.nn.one_hot(actions, spec.num_actions)
    return actions  # unit actions: fit() hands the engine its data so


def _nets(spec: Spec, cfg: DynamicsConfig) -> tuple[MLP, MLP]:
    # two networks, so that fitting termination leaves the fit of the dynamics as it would be alone
    return MLP(cfg.hidden, spec.obs_dim), MLP(cfg.hidden, 1)


def _width(spec: Spec) -> int:
    return spec.num_actions if spec.action_space.kind == "discrete" else spec.act_dim


def init(key: jax.Array, spec: Spec, cfg: DynamicsConfig) -> DynamicsState:
    delta, end = _nets(spec, cfg)
    params = {"delta": delta.init(key, jnp.zeros((1, spec.obs_dim + _width(spec)))),
              "end": end.init(jax.random.fold_in(key, 1), jnp.zeros((1, 2 * spec.obs_dim + _width(spec))))}
    return DynamicsState(params, optax.adam(cfg.learning_rate).init(params))


def _end_logit(params, x: jax.Array, next_obs: jax.Array, cfg: DynamicsConfig, spec: Spec) -> jax.Array:
    # on (s, a, s'): where an episode ends is mostly a fact about the state it reaches (a fall, a
    # discharge), and s' shows a boundary the logged data reaches only from one side of s
    return _nets(spec, cfg)[1].apply(params["end"], jnp.concatenate([x, next_obs], -1))[..., 0]


def predict(params, obs: jax.Array, actions: jax.Array, cfg: DynamicsConfig, spec: Spec) -> tuple[jax.Array, jax.Array]:
    """(the next normalised observation obs + f(obs, a), the logit of the step ending the episode)."""
    x = jnp.concatenate([obs, _features(actions, spec)], -1)
    nxt = obs + _nets(spec, cfg)[0].apply(params["delta"], x)
    return nxt, _end_logit(params, x, nxt, cfg, spec)


def update(state: DynamicsState, batch: Batch, cfg: DynamicsConfig, spec: Spec) -> tuple[DynamicsState, Metrics]:
    live = 1.0 - batch.terminals  # a terminal step's next observation need not follow the dynamics

    def loss_fn(params):
        x = jnp.concatenate([batch.observations, _features(batch.actions, spec)], -1)
        nxt = batch.observations + _nets(spec, cfg)[0].apply(params["delta"], x)
        mse = jnp.sum(live * jnp.sum((nxt - batch.next_observations) ** 2, -1)) / jnp.maximum(jnp.sum(live), 1.0)
        logit = _end_logit(params, x, batch.next_observations, cfg, spec)
        bce = optax.sigmoid_binary_cross_entropy(logit, batch.terminals).mean()
        return mse + bce, (mse, bce)

    (loss, (mse, bce)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = optax.adam(cfg.learning_rate).update(grads, state.opt_state, state.params)
    return DynamicsState(optax.apply_updates(state.params, updates), opt_state), {"loss": mse, "end_loss": bce}


def _no_act(state, obs, cfg, spec):
    return jnp.zeros(obs.shape[:-1], jnp.int32)  # a model of the dynamics has no policy


DYNAMICS = Algorithm(name="dynamics", config=DynamicsConfig, action_kind="any", init=init, update=update,
                     act=_no_act, summary="one-step dynamics model (state-shift check)")


@dataclass
class DynamicsModel:
    """The fitted model, on observations normalised by the dataset's statistics."""

    params: dict
    config: DynamicsConfig
    spec: Spec
    normalize: object  # obs -> normalised obs
    mean: np.ndarray
    std: np.ndarray
    loss: float  # the last chunk's mean squared one-step error, normalised units

    def step(self, obs_n: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(next normalised observations, the probability that each episode ends at this step)."""
        nxt, logit = _predict_jit(self.config, self.spec)(self.params, jnp.asarray(obs_n, jnp.float32),
                                                          jnp.asarray(actions))
        return np.asarray(nxt, np.float64), np.asarray(jax.nn.sigmoid(logit), np.float64)

    def raw(self, obs_n: np.ndarray) -> np.ndarray:
        return (obs_n * self.std + self.mean).astype(np.float32)


_PREDICT: dict = {}


def _predict_jit(cfg: DynamicsConfig, spec: Spec):
    if (cfg, spec) not in _PREDICT:
        _PREDICT[(cfg, spec)] = jax.jit(lambda p, o, a: predict(p, o, a, cfg, spec))
    return _PREDICT[(cfg, spec)]


def fit_dynamics(dataset: Dataset, steps: int = STEPS, seed: int = 0, hidden=(64, 64)) -> DynamicsModel:
    from tether.algos.core import observation_stats
    from tether.engine import DeviceData
    from tether.ope import continuous as c

    space = dataset.action_space
    spec = Spec(dataset.obs_dim, space)  # observations are normalised here, so runners are shared
    mean, std = (np.asarray(x, np.float64) for x in observation_stats(dataset.observations))
    normalize = c.normalizer(dataset)
    base = DeviceData.from_dataset(dataset)
    data = base._replace(observations=jnp.asarray(normalize(np.asarray(base.observations))))
    if not dataset.discrete:
        data = data._replace(actions=jnp.asarray(c.to_unit(dataset.actions, space), jnp.float32))
    cfg = DynamicsConfig(hidden=tuple(hidden))
    key = jax.random.PRNGKey(seed + 7_919)
    states = jax.jit(jax.vmap(lambda k: init(k, spec, cfg)))(key[None])
    carry = (states, jax.random.fold_in(key, 1)[None])
    run = c.runner(DYNAMICS, cfg, spec, 256)
    done, loss = 0, float("nan")
    with Progress("dynamics model (state shift)", steps) as advance:
        while done < steps:
            n = min(1000, steps - done)
            carry, metrics = run(carry, data, n)
            done += n
            loss = float(metrics["loss"][0])
            advance(n)
    params = jax.tree.map(lambda x: x[0], carry[0].params)
    return DynamicsModel(params, cfg, spec, normalize, mean, std, loss)


class Neighbours:
    """Nearest logged observation (normalised, Euclidean) of any batch of points."""

    def __init__(self, points: np.ndarray):
        self.points = jnp.asarray(points, jnp.float32)
        self.sq = jnp.sum(self.points**2, -1)
        self._fn = jax.jit(self._nearest)

    def _nearest(self, x):
        d2 = jnp.sum(x**2, -1)[:, None] - 2.0 * x @ self.points.T + self.sq[None, :]
        i = jnp.argmin(d2, -1)
        # the distance itself from the difference: the expanded form cancels in float32, and a
        # repeated observation would read as ~1e-3 away rather than 0
        return jnp.linalg.norm(x - self.points[i], axis=-1), i

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out_d, out_i = [], []
        for k in range(0, len(x), 2048):
            d, i = self._fn(jnp.asarray(x[k:k + 2048], jnp.float32))
            out_d.append(np.asarray(d, np.float64))
            out_i.append(np.asarray(i))
        return np.concatenate(out_d), np.concatenate(out_i)


@dataclass
class ShiftCheck:
    """The fitted model and the reference set, shared by every policy of one evaluation."""

    dataset: Dataset
    model: DynamicsModel
    neighbours: Neighbours
    reference_rows: np.ndarray  # the logged rows behind `neighbours`
    threshold: float  # QUANTILE of held-out logged observations' nearest-neighbour distance
    starts: np.ndarray  # [K] logged rows the rollouts begin from
    horizon: int
    seed: int

    def rollout(self, choose) -> np.ndarray:
        """[H, K] distance to the data of each predicted state, with actions choose(obs_n, raw obs);
        NaN once the model has ended that episode (the state a step ends in is not counted, as a
        real episode's last observation is not)."""
        from tether.ope import continuous as c

        ds = self.dataset
        obs_n = self.model.normalize(ds.observations[self.starts]).astype(np.float64)
        alive = np.ones(len(obs_n), bool)
        ends = np.random.default_rng(self.seed + 31_337)  # the same draws for the policy and the control
        out = []
        for _ in range(self.horizon):
            actions = choose(obs_n, self.model.raw(obs_n))  # in the dataset's own units
            obs_n, p_end = self.model.step(obs_n, actions if ds.discrete else c.to_unit(actions, ds.action_space))
            obs_n = np.clip(np.nan_to_num(obs_n, nan=1e6), -1e6, 1e6)  # a model run away is far off the data
            alive &= ends.random(len(obs_n)) >= p_end
            out.append(np.where(alive, self.neighbours(obs_n)[0], np.nan))
        return np.stack(out)

    def control(self) -> np.ndarray:
        """The behaviour's nearest-neighbour clone: the logged action of the nearest logged state."""
        actions = self.dataset.actions[self.reference_rows]
        return self.rollout(lambda obs_n, raw: actions[self.neighbours(obs_n)[1]])

    def report(self, policy, control: np.ndarray) -> dict:
        from tether.ope.selection import draw_actions

        rng = np.random.default_rng(self.seed + 65_537)
        dist = self.rollout(lambda obs_n, raw: draw_actions(policy, raw, rng))
        share, by_step, live = off_data(dist, self.threshold)
        share_control, by_step_control, live_control = off_data(control, self.threshold)
        return {"checked": True, "horizon": self.horizon, "starts": int(len(self.starts)),
                "threshold": self.threshold, "model_loss": self.model.loss,
                "off_data": share, "off_data_control": share_control,
                "off_data_by_step": by_step, "off_data_control_by_step": by_step_control,
                "running_by_step": live, "running_control_by_step": live_control,
                "flagged": bool(share > FLAG_SHARE and share > FLAG_RATIO * share_control)}


def off_data(dist: np.ndarray, threshold: float) -> tuple[float, list[float], list[int]]:
    """(share of the running predicted states off the data, the same per step (0 where none
    runs), how many run per step) of distances [H, K] with NaN for ended episodes."""
    running = ~np.isnan(dist)
    off = running & (np.nan_to_num(dist, nan=0.0) > threshold)
    counts = running.sum(axis=1)
    by_step = [float(o / n) if n else 0.0 for o, n in zip(off.sum(axis=1), counts, strict=True)]
    return float(off.sum() / max(int(running.sum()), 1)), by_step, [int(n) for n in counts]


def prepare_check(dataset: Dataset, gamma: float, *, seed: int = 0, steps: int = STEPS,
                  hidden=(64, 64)) -> ShiftCheck:
    from tether.ope import continuous as c

    n = dataset.num_steps
    if n < MIN_STEPS:
        raise OPEError(f"the state-shift check needs at least {MIN_STEPS} logged steps to fit a dynamics model "
                       f"and hold some out; {dataset.origin} has {n}")
    horizon = min(MAX_HORIZON, effective_horizon(gamma, int(dataset.episode_lengths.max())))
    rng = np.random.default_rng(seed + 104_729)
    rows = rng.permutation(n)
    held = rows[:min(HELD_OUT, n // 10)]
    ref = np.sort(rows[len(held):len(held) + REFERENCE])
    normalize = c.normalizer(dataset)  # as the model's
    neighbours = Neighbours(normalize(dataset.observations[ref]))
    threshold = float(np.quantile(neighbours(normalize(dataset.observations[held]))[0], QUANTILE))
    if threshold <= TIE:
        raise OPEError(f"the state-shift check cannot measure distance to the data of {dataset.origin}: "
                       f"{100 * QUANTILE:g}% of held-out logged observations repeat logged ones exactly "
                       "(tabular states?), so any model error reads as off the data; drop --state-shift "
                       "(the overlap check covers tabular states)")
    model = fit_dynamics(dataset, steps, seed, hidden)
    starts = dataset.episode_starts
    if len(starts) > STARTS:
        starts = np.sort(rng.choice(starts, STARTS, replace=False))
    return ShiftCheck(dataset, model, neighbours, ref, threshold, starts, horizon, seed)


def warning(report: dict) -> str | None:
    """The one-line warning of a flagged policy, or None."""
    if not report.get("flagged"):
        return None
    return (f"state shift: in a dynamics model fitted on the data, {100 * report['off_data']:.0f}% of the "
            f"states the policy reaches within {report['horizon']} steps lie farther from every logged "
            f"state than {100 * QUANTILE:g}% of held-out logged states do (the behaviour's "
            f"nearest-neighbour clone in the same model: {100 * report['off_data_control']:.0f}%); "
            "values there are extrapolation")
