"""The Algorithm protocol: what the training engine needs from every algorithm, and nothing more."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tether.data.spaces import ActionSpace, Box, Discrete

Metrics = dict[str, jax.Array]


class Batch(NamedTuple):
    """A minibatch of transitions, sampled on the device by the engine."""

    observations: jax.Array  # [B, obs_dim]
    actions: jax.Array  # [B] int32 or [B, act_dim] float32
    rewards: jax.Array  # [B]
    next_observations: jax.Array  # [B, obs_dim]
    terminals: jax.Array  # [B] float32: 1.0 where the episode really ended (no bootstrap)
    # The logged action at the next observation (ReBRAC's critic penalty), by index like the next
    # observation, and 1.0 where there is one: an episode's last step has none (see
    # train.DeviceData.sample). None where the source logs no next actions (online replay).
    # An update that never reads them costs nothing: the gathers are dead code inside jit.
    next_actions: jax.Array | None = None  # [B] int32 or [B, act_dim] float32
    has_next_action: jax.Array | None = None  # [B] float32
    # The discounted return the logging policy went on to get from the row (Dataset.returns_to_go:
    # Cal-QL's reference value), −inf where it is not known yet (an online episode still running).
    # Sampled only for an algorithm that reads it (Algorithm.mc_returns), else None.
    mc_returns: jax.Array | None = None  # [B] float32


@dataclass(frozen=True)
class Spec:
    """What an algorithm may know about the data before it sees a batch."""

    obs_dim: int
    action_space: ActionSpace
    # Observation statistics of the dataset, set by the engine only for a config with
    # normalize_observations = True; `normalize` is the identity without them. They are part of
    # the run's config.json ("spec"), so act/evaluation on a loaded run applies the same ones.
    obs_mean: tuple[float, ...] | None = None
    obs_std: tuple[float, ...] | None = None  # the dataset's std plus OBS_STD_EPS
    # The factor on every reward the update sees, set by the engine only for a config with
    # normalize_rewards = True (IQL's locomotion setting, `reward_scale` below). Q values are then
    # learned in scaled units; an algorithm reports them and answers q_at in the data's units.
    reward_scale: float = 1.0

    @property
    def num_actions(self) -> int:
        assert isinstance(self.action_space, Discrete)
        return self.action_space.n

    @property
    def act_dim(self) -> int:
        assert isinstance(self.action_space, Box)
        return self.action_space.dim

    def to_dict(self) -> dict:
        d = {"obs_dim": self.obs_dim, "action_space": self.action_space.to_dict()}
        if self.obs_mean is not None:
            d.update(obs_mean=list(self.obs_mean), obs_std=list(self.obs_std))
        if self.reward_scale != 1.0:
            d["reward_scale"] = self.reward_scale
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Spec:
        from tether.data.spaces import space_from_dict
        from tether.domains import COUNT, POSITIVE, Real

        def check(domain, key, value):  # ValueError naming the key: RunConfig.from_dict names the file
            try:
                return domain.parse(value)
            except (TypeError, ValueError, OverflowError):
                raise ValueError(f"{key} must be {domain.text}, got {value!r}") from None

        obs_dim = check(COUNT, "obs_dim", d["obs_dim"])
        stats = []
        for key in ("obs_mean", "obs_std"):
            values = d.get(key)
            if values is not None:
                if not isinstance(values, list) or len(values) != obs_dim:
                    raise ValueError(f"{key} must be a list of obs_dim = {obs_dim} numbers, got {values!r}")
                values = tuple(check(POSITIVE if key == "obs_std" else Real(), key, x) for x in values)
            stats.append(values)
        return cls(obs_dim, space_from_dict(d["action_space"]), *stats,
                   check(POSITIVE, "reward_scale", d.get("reward_scale", 1.0)))

    def normalize(self, obs: jax.Array) -> jax.Array:
        """(obs − mean) / std with the dataset's statistics, or obs unchanged without them."""
        if self.obs_mean is None:
            return obs
        return (obs - jnp.asarray(self.obs_mean, jnp.float32)) / jnp.asarray(self.obs_std, jnp.float32)


OBS_STD_EPS = 1e-3  # added to each std, as TD3+BC does (Fujimoto & Gu 2021, Eq. 5)


def observation_stats(observations) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The per-dimension mean and std (+ OBS_STD_EPS) of a dataset's observations, for Spec."""
    import numpy as np

    obs = np.asarray(observations, np.float64)
    return normalizer(obs.mean(0), obs.std(0))


def normalizer(mean, std) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Spec's (obs_mean, obs_std) from per-dimension statistics however they were gathered (a
    streamed dataset's come block by block): the std gets OBS_STD_EPS."""
    return tuple(float(m) for m in mean), tuple(float(x) + OBS_STD_EPS for x in std)


def reward_scale(dataset) -> float:
    """1000 / (max − min episode return): IQL's reward normalisation for locomotion (Kostrikov et
    al. 2021, Appendix B), which puts every dataset's returns on one range of 1000."""
    from tether.errors import ConfigError

    returns = dataset.episode_returns
    spread = float(returns.max() - returns.min())
    if not spread > 0:
        raise ConfigError(f"normalize_rewards: every episode of {dataset.origin} has the same return "
                          f"({float(returns[0]):g}), so there is no range to scale; set normalize_rewards=false")
    return 1000.0 / spread


SQUASHES = ("clip", "tanh")
POLICY_RULES = ("argmax", "constrained_argmax", "support_argmax", "tanh_box")


@dataclass(frozen=True)
class PolicyGraph:
    """A greedy policy as plain arrays and one of a few fixed rules: what `tether export` writes.

    x = (obs − obs_mean) / obs_std when a normaliser is given (obs_std already holds any ε), else
    obs. Each net is an MLP on x: (kernel [in, out], bias [out]) pairs with ReLU between them, and
    its output is one of the exported outputs, under its name. Rules:
      argmax:             action = argmax_a nets[score](x)
      constrained_argmax: action = argmax of nets[score](x) over the actions a with
                          softmax(nets[behavior](x))_a / max_a' softmax(...)_a' > threshold
      support_argmax:     action = argmax of nets[score](x) over the actions a with
                          softmax(nets[behavior](x))_a >= threshold, or argmax_a nets[behavior](x)
                          where no action has that much
      tanh_box:           (continuous) u = tanh(nets[score](x)[:, :act_dim]), action =
                          clip(low + (u + 1) (high − low) / 2, low, high)
    Names the export checks against the JAX policy: "q_values" equals the algorithm's q_values,
    and softmax("logits") its action_probs.
    """

    nets: dict[str, list[tuple[np.ndarray, np.ndarray]]]
    rule: str
    score: str
    behavior: str | None = None
    threshold: float | None = None
    obs_mean: np.ndarray | None = None
    obs_std: np.ndarray | None = None
    action_low: np.ndarray | None = None  # tanh_box: the action space's bounds
    action_high: np.ndarray | None = None

    def __post_init__(self):
        assert self.rule in POLICY_RULES, self.rule
        assert self.score in self.nets
        assert self.behavior in self.nets if self.rule in ("constrained_argmax", "support_argmax") else True
        assert self.action_low is not None if self.rule == "tanh_box" else True

    @property
    def continuous(self) -> bool:
        return self.rule == "tanh_box"

    @property
    def act_dim(self) -> int:
        return len(self.action_low)

    def with_normalizer(self, mean, std) -> PolicyGraph:
        return dataclasses.replace(self, obs_mean=np.asarray(mean, np.float32),
                                   obs_std=np.asarray(std, np.float32))


@dataclass(frozen=True)
class Algorithm:
    """One algorithm file's public face.

    The functions an algorithm file gives see what the engine prepared (`prepare`): observations
    normalised with the spec's statistics, continuous actions in [−1, 1] (`to_unit`), rewards
    times the spec's reward_scale. They answer in the same terms: unit actions, Q in the learned
    (scaled) units. Every caller uses the methods below instead (`step`, `greedy`, `q`, ...),
    which take and give the data's own units, so no algorithm file normalises or maps anything.

    init(key, spec, cfg) -> state: a pytree of every parameter, optimiser state and counter.
    update(state, batch, cfg, spec) -> (state, metrics): one gradient step on a prepared batch,
    pure, jit-able; metrics in the data's reward units.
    act(state, x, cfg, spec) -> actions: the evaluation policy (unit actions when continuous).
    action_probs(state, x, cfg, spec) -> [B, n] (discrete, optional): the policy's distribution,
    for exact evaluation on tabular problems and for off-policy evaluation.
    q_values(state, x, cfg, spec) -> [B, n] (discrete, optional): the learned Q.
    q_at(state, x, unit_actions, cfg, spec) -> [B] (continuous, optional): the learned Q at the
    given actions, as the algorithm's backup uses it.
    export_graph(state, cfg, spec) -> PolicyGraph (optional): one seed's `act` as plain arrays.
    explore(state, x, key, cfg, spec) -> unit actions (continuous, optional): a sample from the
    algorithm's own stochastic policy, how it acts while collecting data online (SAC).
    action_dist(state, x, cfg, spec) -> (loc, scale) [B, d] (continuous, optional): that
    stochastic policy as a Gaussian N(loc, scale²) in unit actions, mapped into [−1, 1] by
    `squash`: "clip" (IQL, AWAC, Gaussian BC: a = clip(loc + scale·ε)) or "tanh" (SAC, CQL, SAC-N,
    EDAC: a = tanh(loc + scale·ε)); scale 0 where the configured actor is deterministic. What
    off-policy evaluation weighs by its density (`tether ope --stochastic`).
    An optional function left out (None) is a capability the algorithm does not have; the
    properties `values`, `stochastic`, `explores` and `exportable` say which it has.
    """

    name: str
    config: type
    action_kind: str  # "discrete" or "continuous" ("any" for the OPE models the engine trains)
    init: Callable[[jax.Array, Spec, Any], Any]
    update: Callable[[Any, Batch, Any, Spec], tuple[Any, Metrics]]
    act: Callable[[Any, jax.Array, Any, Spec], jax.Array]
    action_probs: Callable[[Any, jax.Array, Any, Spec], jax.Array] | None = None
    q_values: Callable[[Any, jax.Array, Any, Spec], jax.Array] | None = None
    q_at: Callable[[Any, jax.Array, jax.Array, Any, Spec], jax.Array] | None = None
    summary: str = ""
    export_graph: Callable[[Any, Any, Spec], PolicyGraph] | None = None
    explore: Callable[[Any, jax.Array, jax.Array, Any, Spec], jax.Array] | None = None
    action_dist: Callable[[Any, jax.Array, Any, Spec], tuple[jax.Array, jax.Array]] | None = None
    squash: str = "clip"  # how action_dist's Gaussian maps into [−1, 1]: SQUASHES
    mc_returns: bool = False  # its batches carry Batch.mc_returns (at its config's gamma)

    def __post_init__(self):
        assert self.squash in SQUASHES, self.squash
        if self.action_kind == "discrete":  # each kind's capabilities are its own
            assert self.q_at is None and self.explore is None and self.action_dist is None, self.name
        if self.action_kind == "continuous":
            assert self.action_probs is None and self.q_values is None, self.name

    # -- capabilities -----------------------------------------------------------------------

    @property
    def values(self) -> bool:
        """Has a learned Q: q_values (discrete) or q_at (continuous)."""
        return self.q_values is not None or self.q_at is not None

    @property
    def stochastic(self) -> bool:
        """Has a distribution over actions: action_probs (discrete) or action_dist (continuous)."""
        return self.action_probs is not None or self.action_dist is not None

    @property
    def explores(self) -> bool:
        """Has its own sampler for collecting data online (continuous)."""
        return self.explore is not None

    @property
    def exportable(self) -> bool:
        return self.export_graph is not None

    # -- the face in the data's own units ----------------------------------------------------

    def step(self, state, batch: Batch, cfg, spec: Spec):
        """One update on a batch as the data holds it."""
        return self.update(state, prepare(batch, spec), cfg, spec)

    def greedy(self, state, obs: jax.Array, cfg, spec: Spec) -> jax.Array:
        """The evaluation policy's actions, in the action space's own units."""
        actions = self.act(state, spec.normalize(obs), cfg, spec)
        return actions if self.action_kind == "discrete" else from_unit(actions, spec.action_space)

    def probabilities(self, state, obs: jax.Array, cfg, spec: Spec) -> jax.Array:
        return self.action_probs(state, spec.normalize(obs), cfg, spec)

    def q_table(self, state, obs: jax.Array, cfg, spec: Spec) -> jax.Array:
        """Q of every action [B, n], in the data's reward units."""
        return self.q_values(state, spec.normalize(obs), cfg, spec) / spec.reward_scale

    def q(self, state, obs: jax.Array, actions: jax.Array, cfg, spec: Spec) -> jax.Array:
        """Q at the given actions [B] (the space's own units), in the data's reward units."""
        unit = to_unit(actions, spec.action_space)
        return self.q_at(state, spec.normalize(obs), unit, cfg, spec) / spec.reward_scale

    def sample(self, state, obs: jax.Array, key: jax.Array, cfg, spec: Spec) -> jax.Array:
        """A draw from the exploring policy, in the action space's own units."""
        return from_unit(self.explore(state, spec.normalize(obs), key, cfg, spec), spec.action_space)

    def distribution(self, state, obs: jax.Array, cfg, spec: Spec) -> tuple[jax.Array, jax.Array]:
        """(loc, scale) of the stochastic actor, in unit actions before `squash`."""
        return self.action_dist(state, spec.normalize(obs), cfg, spec)

    def make_config(self, overrides: dict | None = None):
        """The config with overrides applied, each checked against its declared domain
        (tether.algos.domains) first; unknown keys are refused by name."""
        from tether.algos import domains
        from tether.errors import ConfigError

        overrides = dict(overrides or {})
        names = [f.name for f in dataclasses.fields(self.config)]
        unknown = sorted(set(overrides) - set(names))
        if unknown:
            raise ConfigError(
                f"{self.name} has no option {', '.join(unknown)}; its options are {', '.join(names)}"
            )
        typed = {key: domains.parse(self.name, key, value) for key, value in overrides.items()}
        cfg = self.config(**typed)
        domains.check_rules(self.name, cfg)
        return cfg

    def checked(self, cfg):
        """A config built directly (`IQLConfig(expectile=0.8)`), every field checked as make_config
        checks an override."""
        return self.make_config({f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)})


def masked_max(q: jax.Array, mask: jax.Array) -> jax.Array:
    """max over the last axis of q where mask is True (mask must have at least one True)."""
    return jnp.max(jnp.where(mask, q, -jnp.inf), axis=-1)


def ood_q(q: jax.Array, actions: jax.Array) -> jax.Array:
    """Per row, the largest Q over the actions the row's logged action is not (discrete)."""
    others = jnp.arange(q.shape[-1])[None, :] != actions[:, None]
    return masked_max(q, others)


def advantage_weights(scaled_adv: jax.Array, max_weight: float) -> tuple[jax.Array, Metrics]:
    """w = min(exp(β A), max_weight), the weights of an advantage-weighted regression (IQL,
    AWAC), and how many rows they leave: weight_ess is the effective sample size
    (Σw)² / (n Σw²) as a fraction of the batch (1: plain cloning; 1/n: one row decides),
    weight_clipped the fraction at the clip."""
    weight = jnp.minimum(jnp.exp(scaled_adv), max_weight)
    ess = weight.sum() ** 2 / (weight.size * (weight**2).sum())
    return weight, {"weight_ess": ess, "weight_clipped": (weight >= max_weight).mean()}


def polyak(target, online, tau: float):
    """target ← (1 − τ) target + τ online, leaf by leaf."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def take(q: jax.Array, actions: jax.Array) -> jax.Array:
    """q[i, actions[i]] for each row i."""
    return jnp.take_along_axis(q, actions[:, None], axis=-1)[:, 0]


def tanh_actor_graph(params, spec: Spec) -> PolicyGraph:
    """The export of a continuous actor whose mode is tanh of the first act_dim outputs of its
    MLP (deterministic, Gaussian with tanh mean, or tanh-Gaussian), with the run's normaliser."""
    from tether.algos.nets import mlp_layers

    graph = PolicyGraph({"actor": mlp_layers({"params": params["params"]["MLP_0"]})}, rule="tanh_box",
                        score="actor", action_low=np.asarray(spec.action_space.low, np.float32),
                        action_high=np.asarray(spec.action_space.high, np.float32))
    if spec.obs_mean is not None:
        graph = graph.with_normalizer(spec.obs_mean, spec.obs_std)
    return graph


def to_unit(actions: jax.Array, space: Box) -> jax.Array:
    """Box actions mapped affinely to [−1, 1] per dimension: continuous algorithms learn there,
    so the papers' noise scales, random-action ranges and tanh policies apply to any bounds."""
    low, high = jnp.asarray(space.low, jnp.float32), jnp.asarray(space.high, jnp.float32)
    return 2.0 * (actions - low) / (high - low) - 1.0


def from_unit(unit: jax.Array, space: Box) -> jax.Array:
    """The inverse of to_unit, clipped into the bounds."""
    low, high = jnp.asarray(space.low, jnp.float32), jnp.asarray(space.high, jnp.float32)
    return jnp.clip(low + (unit + 1.0) * 0.5 * (high - low), low, high)


def prepare(batch: Batch, spec: Spec) -> Batch:
    """The batch as an algorithm's update sees it: normalised observations, continuous actions in
    [−1, 1], rewards times the spec's reward_scale. Without statistics, with discrete actions
    and at a reward_scale of 1 each of these is the identity (× 1.0 is exact). Monte-Carlo
    returns, where the batch has them, are scaled as the rewards are."""
    actions, nxt = batch.actions, batch.next_actions
    if isinstance(spec.action_space, Box):
        actions = to_unit(actions, spec.action_space)
        nxt = None if nxt is None else to_unit(nxt, spec.action_space)
    return batch._replace(
        rewards=batch.rewards * spec.reward_scale,
        mc_returns=None if batch.mc_returns is None else batch.mc_returns * spec.reward_scale,
        observations=spec.normalize(batch.observations),
        next_observations=spec.normalize(batch.next_observations),
        actions=actions,
        next_actions=nxt,
    )
