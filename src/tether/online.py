"""Online training on the engine: an environment loop around the same algorithm update.

It shows the lesson's "off-policy is not offline" (the very DQN that diverges on a fixed dataset
stays bounded when its own ε-greedy exploration keeps correcting it), it trains the benchmark
suite's continuous behaviour policies with SAC, and it continues an offline run online
(`finetune_online`), with the logged data kept in a mixed replay. Each chunk acts for
`chunk_size` steps in one vectorised environment per seed, then runs `chunk_size` updates in one
`lax.scan` on a replay buffer that lives on the device.
"""

from __future__ import annotations

import dataclasses
import io
import json
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tether import algos
from tether.algos.core import Batch, Spec
from tether.atomic import atomic_write, remove_stale_temporaries
from tether.data.dataset import Dataset, returns_to_go
from tether.data.spaces import Discrete, space_from_gymnasium
from tether.domains import ROLLBACK_MARGIN_SHARE, argument
from tether.engine import (
    DeviceData,
    Run,
    RunConfig,
    Settings,
    chunk_runner,
    init_keys,
    init_states,
    metric_lines,
    per_seed,
)
from tether.errors import ConfigError, notice
from tether.progress import Progress
from tether.rollouts import Returns, evaluate, make_vector_env


class Replay(NamedTuple):
    """Per-seed replay buffers on the device: [seeds, capacity, ...]."""

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_observations: jax.Array
    terminals: jax.Array


class Filled(NamedTuple):
    """The first `size` rows of a seed's replay buffer, as the engine's chunk runner samples them;
    with `returns`, each row's Monte-Carlo return (ReturnsToGo) for an algorithm that reads it."""

    buffer: Replay
    size: jax.Array
    returns: jax.Array | None = None

    def sample(self, key: jax.Array, batch_size: int) -> Batch:
        idx = jax.random.randint(key, (batch_size,), 0, self.size)
        return Batch(*(x[idx] for x in self.buffer),
                     mc_returns=None if self.returns is None else self.returns[idx])


class ReturnsToGo:
    """Each online row's discounted return to the end of its episode, [seeds, capacity] on the
    host, written when the episode ends (Cal-QL's reference value for online rows, as for the
    logged ones). Until then, and on the steps spent resetting, a row holds −inf: no floor."""

    def __init__(self, seeds: int, capacity: int, gamma: float, first=0):
        self.values = np.full((seeds, capacity), -np.inf, np.float32)
        self.gamma = gamma
        # each seed's running episode's first row: `first`, past what a seed's replay already holds
        self.start = np.broadcast_to(np.asarray(first, np.int64), (seeds,)).copy()
        self.rewards: list[list[float]] = [[] for _ in range(seeds)]

    def step(self, row, rewards: np.ndarray, resetting: np.ndarray, ended: np.ndarray) -> None:
        """Buffer row `row` (one for all seeds, or one per seed) of every seed: its reward,
        whether it was a reset step (the next episode starts at the next row) and whether its
        transition ended the episode."""
        rows = np.broadcast_to(row, len(rewards))
        for i in range(len(rewards)):
            row = int(rows[i])
            if resetting[i]:
                self.start[i] = row + 1
                continue
            self.rewards[i].append(float(rewards[i]))
            if ended[i]:
                self.values[i, self.start[i]:row + 1] = returns_to_go(self.rewards[i], [0], self.gamma)
                self.rewards[i] = []


@partial(jax.tree_util.register_dataclass, data_fields=["offline", "online"], meta_fields=["offline_rows"])
@dataclass(frozen=True)
class Mixed:
    """The mixed replay of fine-tuning: `offline_rows` of each batch from the logged data (shared
    by the seeds), the rest from the seed's own online replay (Ball et al. 2023, RLPD: half and
    half). An online row has no logged next action (has_next_action 0)."""

    offline: DeviceData
    online: Filled
    offline_rows: int

    def sample(self, key: jax.Array, batch_size: int) -> Batch:
        k_off, k_on = jax.random.split(key)
        a = self.offline.sample(k_off, self.offline_rows)
        b = self.online.sample(k_on, batch_size - self.offline_rows)
        both = [jnp.concatenate([x, y]) for x, y in zip(a[:5], b[:5], strict=True)]
        returns = None if b.mc_returns is None else jnp.concatenate([a.mc_returns, b.mc_returns])
        return Batch(*both, next_actions=jnp.concatenate([a.next_actions, b.actions]),
                     has_next_action=jnp.concatenate([a.has_next_action, jnp.zeros_like(b.rewards)]),
                     mc_returns=returns)


def _insert(buffer: Replay, rows: Replay, at: jax.Array) -> Replay:
    return jax.tree.map(
        lambda b, r: jax.lax.dynamic_update_slice_in_dim(b, r, at, axis=0), buffer, rows)


class Chunk(NamedTuple):
    """What one chunk of online training saw, for `on_chunk` callers that keep more than the run
    (the benchmark suite keeps the replay buffer and actor snapshots of its behaviour policies)."""

    step: int  # environment steps per seed after this chunk
    state: object  # every seed's algorithm state after the chunk's updates
    rows: Replay  # host arrays [seeds, chunk, ...] of the chunk's transitions
    valid: np.ndarray  # [seeds, chunk] False on the steps spent resetting (not transitions)
    truncated: np.ndarray  # [seeds, chunk] the time limit cut the episode (not a termination)
    lines: list[dict]  # the metric lines written for the chunk
    finished: list[list[float]]  # per seed, the return of each episode that ended in the chunk


def train_online(
    env_id: str,
    algo: str = "dqn",
    config: dict | None = None,
    *,
    steps: int,
    seeds: int = 1,
    seed: int = 0,
    batch_size: int = 256,
    chunk_size: int = 500,
    learning_starts: int = 1000,
    epsilon_start: float = 1.0,
    epsilon_end: float = 0.05,
    epsilon_decay_steps: int = 10_000,
    progress: bool = True,
    on_chunk: Callable[[Chunk], None] | None = None,
    start: Run | None = None,
    offline: Dataset | None = None,
    offline_share: float = 0.5,
    salt: int = 0,
    gathered: list[Dataset] | None = None,
    reserve: int = 0,
) -> Run:
    """`steps` environment steps per seed, one update per step once `learning_starts` have passed.

    With `start`, an offline run goes on online: its algorithm, config, spec (normalisation,
    reward scale) and every seed's parameters, one environment per seed; it acts with its own
    policy from the first step (no random warm-up), and with `offline` each batch draws
    `offline_share` of its rows from that dataset (Mixed). `finetune_online` is this, named.

    Discrete algorithms act ε-greedily. A continuous algorithm acts with its own `explore`
    sample (SAC's tanh-Gaussian), after `learning_starts` steps of uniformly random actions.
    The run's metrics add `episode_return` (mean of the episodes finished in each chunk) and, for
    ε-greedy, `epsilon` to the algorithm's own. Time-limit truncations are stored as
    non-terminal: the update bootstraps from the observation the limit cut at. A `salt` other
    than 0 draws other environment resets and exploration for the same seeds (the stages of a
    fine-tune, each a call of its own). `gathered`, one Dataset per seed, is online data the
    seed collected before (a staged fine-tune's earlier stages): its replay starts with it, and the
    seed's environment starts afresh. `reserve` rows at least are allocated for the replay, so
    that calls with more data gathered each time (the stages) keep one shape and one compile.
    """
    if chunk_size < 2:
        raise ConfigError(f"chunk_size must be at least 2 for online training, got {chunk_size}")
    offline_share = argument("offline_share", offline_share)
    if offline is not None and not isinstance(offline, Dataset):
        raise ConfigError(f"the offline half of the replay must be a Dataset in memory (tether.load), got "
                          f"{type(offline).__name__}")
    if start is not None:
        algo, seeds, seed = start.algo.name, len(start.seeds), start.settings.seed
    env = make_vector_env(env_id, seeds)
    space = space_from_gymnasium(env.single_action_space)
    obs_dim = int(np.prod(env.single_observation_space.shape))
    given = ([("the run", start.spec.action_space, start.spec.obs_dim)] if start is not None else []) + (
        [("the log", offline.action_space, offline.obs_dim)] if offline is not None else [])
    for what, act, dim in given:
        if act != space or dim != obs_dim:
            env.close()
            raise ConfigError(f"{env_id} does not match {what}: its actions {space.to_dict()} and {obs_dim} "
                              f"observation values, {what}'s {act.to_dict()} and {dim}")
    try:
        algorithm = start.algo if start is not None else algos.get(algo, space.kind)
    except ConfigError:
        env.close()
        kinds = algos.kinds(algo)
        raise ConfigError(f"online training of {algo} needs a {' or '.join(kinds)} environment; "
                          f"{env_id} has {space.kind} actions") from None
    discrete = isinstance(space, Discrete)
    if not discrete and not algorithm.explores:
        env.close()
        raise ConfigError(f"{algo} has no exploring policy for online training; continuous "
                          f"algorithms that have one: "
                          f"{', '.join(n for n in algos.names('continuous') if algos.get(n, 'continuous').explores)}")
    spec = start.spec if start is not None else Spec(obs_dim, space)
    cfg = start.config if start is not None else algorithm.make_config(config)
    settings = Settings(int(steps), int(seeds), int(seed), int(batch_size), int(chunk_size))
    # a copy: the chunks donate their state, and the offline run keeps its own
    state = jax.tree.map(jnp.copy, start.state) if start is not None else init_states(algorithm, spec, cfg, settings)
    key = init_keys(settings)
    if salt:  # a stage's updates draw their batches from a stream of their own too
        key = jax.vmap(lambda k: jax.random.fold_in(k, salt))(key)
    before = np.array([d.num_steps for d in gathered] if gathered is not None else [0] * seeds, np.int64)
    if len(before) != seeds:
        raise ConfigError(f"gathered holds data for {len(before)} seeds, the run has {seeds}")
    capacity = max(int(reserve), int(before.max()) + -(-settings.steps // chunk_size) * chunk_size)
    act_shape, act_dtype = ((), np.int32) if discrete else ((space.dim,), np.float32)
    buffer = Replay(
        jnp.zeros((seeds, capacity, obs_dim), jnp.float32),
        jnp.zeros((seeds, capacity, *act_shape), act_dtype),
        jnp.zeros((seeds, capacity), jnp.float32),
        jnp.zeros((seeds, capacity, obs_dim), jnp.float32),
        jnp.zeros((seeds, capacity), jnp.float32),
    )
    if discrete:
        policy = per_seed(algorithm.greedy, cfg, spec)
    else:
        explore_base = jnp.stack([jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(s), 2), salt)
                                  if salt else jax.random.fold_in(jax.random.PRNGKey(s), 2)
                                  for s in range(seed, seed + seeds)])

        @jax.jit
        def sample(states, obs_rows, t):  # one action per seed, each from its own key stream
            return jax.vmap(lambda s, o, k: algorithm.sample(
                s, o[None], jax.random.fold_in(k, t), cfg, spec)[0])(states, obs_rows, explore_base)

        low, high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
    insert = jax.jit(jax.vmap(_insert), donate_argnums=0)  # at a row of each seed's own
    logged = DeviceData.from_dataset(offline) if offline is not None else None
    returns = ReturnsToGo(seeds, capacity, cfg.gamma, first=before) if algorithm.mc_returns else None
    if gathered is not None:
        buffer = insert(buffer, jax.tree.map(jnp.asarray, _replay_of(gathered, int(before.max()), act_dtype)),
                        jnp.zeros(seeds, jnp.int32))
        for i, d in enumerate(gathered if returns is not None else ()):  # an episode cut by its stage's
            returns.values[i, :d.num_steps] = d.returns_to_go(cfg.gamma)  # end is summed to the cut
    if returns is not None and logged is not None:
        logged = logged.with_returns(offline, cfg.gamma)
    offline_rows = round(offline_share * batch_size) if logged is not None else 0
    axis = Mixed(None, 0, offline_rows) if logged is not None else 0  # the log is shared by the seeds
    learn = chunk_runner(algorithm, cfg, spec, batch_size, data_axis=axis)
    rng = np.random.default_rng([seed, salt] if salt else seed)
    resets = ([seed * 1000 + i for i in range(seeds)] if not salt else
              [int(np.random.SeedSequence([seed, salt, i]).generate_state(1)[0]) for i in range(seeds)])
    obs, _ = env.reset(seed=resets)
    just_reset = np.zeros(seeds, dtype=bool)
    episode_return = np.zeros(seeds)
    size, done, metrics, run_state = before.copy(), 0, [], (state, key)
    try:
        with Progress(f"online {algorithm.name} ×{settings.seeds} seeds", settings.steps, enabled=progress) as advance:
            while done < settings.steps:
                rows = {k: [] for k in Replay._fields}
                valid, cut, finished = [], [], [[] for _ in range(seeds)]
                for t in range(chunk_size):
                    obs32 = np.asarray(obs, np.float32).reshape(seeds, obs_dim)
                    if discrete:
                        eps = _epsilon(done + t, epsilon_start, epsilon_end, epsilon_decay_steps)
                        greedy = np.asarray(policy(run_state[0], jnp.asarray(obs32[:, None])))[:, 0]
                        explore = rng.random(seeds) < eps
                        action = np.where(explore, rng.integers(0, space.n, seeds), greedy)
                    elif start is None and done + t < learning_starts:
                        action = rng.uniform(low, high, (seeds, space.dim)).astype(np.float32)
                    else:
                        action = np.asarray(sample(run_state[0], obs32, done + t))
                    nxt, reward, terminated, truncated, _ = env.step(action)
                    # after an episode ends the vector env spends one step resetting: not a transition
                    valid.append(~just_reset)
                    cut.append(truncated & ~terminated)
                    episode_return += np.where(just_reset, 0.0, reward)
                    for k, v in zip(Replay._fields, (obs32, action, reward,
                                                      np.asarray(nxt, np.float32).reshape(seeds, obs_dim),
                                                      terminated), strict=True):
                        rows[k].append(v)
                    ended = (terminated | truncated) & ~just_reset
                    if returns is not None:
                        returns.step(size + t, reward, just_reset, ended)
                    for i in np.flatnonzero(ended):
                        finished[i].append(episode_return[i])
                        episode_return[i] = 0.0
                    just_reset = ended
                    obs = nxt
                mask = np.stack(valid, axis=1)  # [seeds, chunk]
                chunk_rows = Replay(*(np.stack(rows[k], axis=1).astype(dtype) for k, dtype in zip(
                    Replay._fields, (np.float32, act_dtype, np.float32, np.float32, np.float32), strict=True)))
                # reset steps are kept in place but made harmless: copies of a real neighbour row
                stored = _fill_invalid(chunk_rows, mask)
                buffer = insert(buffer, jax.tree.map(jnp.asarray, stored), jnp.asarray(size, jnp.int32))
                size += chunk_size
                done += chunk_size
                if done >= learning_starts:
                    filled = Filled(buffer, jnp.asarray(size, jnp.int32),
                                    None if returns is None else jnp.asarray(returns.values))
                    data = Mixed(logged, filled, offline_rows) if logged is not None else filled
                    run_state, m = learn(run_state, data, chunk_size)
                    lines = metric_lines(m, done, settings)
                else:
                    lines = [{"step": done, "seed": s} for s in range(seed, seed + seeds)]
                for i, line in enumerate(lines):
                    if discrete:
                        line["epsilon"] = eps
                    line["episode_return"] = float(np.mean(finished[i])) if finished[i] else None
                metrics.extend(lines)
                if on_chunk is not None:
                    on_chunk(Chunk(done, run_state[0], chunk_rows, mask, np.stack(cut, axis=1), lines,
                                   [[float(r) for r in f] for f in finished]))
                advance(chunk_size)
    finally:
        env.close()
    return Run(algorithm, cfg, spec, settings, run_state[0], done, metrics, None,
               RunConfig(algorithm, cfg, settings, spec))


def _epsilon(t: int, start: float, end: float, decay: int) -> float:
    return end + (start - end) * max(0.0, 1.0 - t / max(decay, 1))


def _replay_of(per_seed: list[Dataset], rows: int, act_dtype) -> Replay:
    """Each seed's Dataset as replay rows [seeds, rows, ...], a shorter one padded with zeros
    (past its size, never sampled)."""
    out = []
    for field, dtype in zip(Replay._fields, (np.float32, act_dtype, np.float32, np.float32, np.float32), strict=True):
        arrays = [np.asarray(getattr(d, field), dtype) for d in per_seed]
        full = np.zeros((len(arrays), rows, *arrays[0].shape[1:]), dtype)
        for i, a in enumerate(arrays):
            full[i, :len(a)] = a
        out.append(full)
    return Replay(*out)


def episodes_of(chunks: list[Chunk], seed: int, space, metadata: dict | None = None) -> Dataset:
    """The transitions one seed collected in these chunks, as a Dataset: its reset steps left out,
    an episode cut by a time limit marked as a timeout, and so is its last one if the chunks end
    while it runs (a truncation too: it did not terminate, so the backup bootstraps there)."""
    valid = np.concatenate([c.valid[seed] for c in chunks])
    field = {k: np.concatenate([getattr(c.rows, k)[seed] for c in chunks])[valid] for k in Replay._fields}
    timeouts = np.concatenate([c.truncated[seed] for c in chunks])[valid]
    timeouts[-1] = not field["terminals"][-1]
    return Dataset.from_transitions(field["observations"], field["actions"], field["rewards"],
                                    field["next_observations"], field["terminals"], timeouts, space,
                                    metadata=metadata)


def _fill_invalid(rows: Replay, mask: np.ndarray) -> Replay:
    """Replace the reset steps (mask False) by the next valid row of the same seed."""
    out = []
    for arr in rows:
        arr = arr.copy()
        for i, j in zip(*np.nonzero(~mask), strict=True):
            k = j + 1 if j + 1 < mask.shape[1] else j - 1
            arr[i, j] = arr[i, k]
        out.append(arr)
    return Replay(*out)


def finetune_online(run: Run, env_id: str, *, steps: int, offline: Dataset | None = None,
                    offline_share: float = 0.5, batch_size: int = 256, chunk_size: int = 500,
                    epsilon: float = 0.0, progress: bool = True,
                    on_chunk: Callable[[Chunk], None] | None = None, salt: int = 0,
                    gathered: list[Dataset] | None = None, reserve: int = 0) -> Run:
    """An offline run continued online for `steps` environment steps per seed, every seed in its
    own environment: it acts with its policy (continuous: its own sampler; discrete: greedy, or
    ε-greedy with `epsilon`), collects one chunk, then updates once per step on batches that draw
    `offline_share` of their rows from `offline` (the data it was trained on, a mixed replay as in
    RLPD) and the rest from its own online episodes. Nothing is written; the result is a Run in
    memory whose metrics hold each chunk's `episode_return`. `gathered` and `reserve` are
    train_online's: online data each seed collected before, and the replay's rows at least."""
    if not isinstance(run, Run):
        raise ConfigError(f"finetune_online takes a Run (tether.train or tether.load_run), got {type(run).__name__}")
    epsilon = argument("epsilon", epsilon)
    if epsilon and not isinstance(run.spec.action_space, Discrete):
        raise ConfigError(f"epsilon applies to a run with discrete actions; this {run.algo.name} run's are "
                          "continuous (it explores with its own sampler)")
    return train_online(env_id, steps=steps, batch_size=batch_size, chunk_size=chunk_size,
                        learning_starts=chunk_size, epsilon_start=epsilon, epsilon_end=epsilon,
                        epsilon_decay_steps=1, progress=progress, on_chunk=on_chunk, start=run,
                        offline=offline, offline_share=offline_share, salt=salt, gathered=gathered,
                        reserve=reserve)


MIN_EPISODES = 2  # the rollback rule waits for this many episodes of a seed in a stage
STAGES_FILE = "finetune.json"  # a staged fine-tune's stages, in its run folder


class _Fell(Exception):
    """Raised from a stage's chunk hook: these seeds' realised return fell through their floor."""

    def __init__(self, seeds: list[int]):
        self.seeds = seeds


@dataclass(frozen=True)
class StageDone:
    """Where a staged fine-tune stands after a stage: what `staged` needs to go on from there."""

    stage: int  # the stages done
    state: object  # every seed's state after it
    step: int  # environment steps per seed acted so far
    record: dict  # the stages' record so far (finetune.json's)
    lines: list[dict]  # the metric lines of this stage
    collected: list[Dataset]  # per seed, the online data of this stage
    gathered: list[Dataset]  # per seed, all online data so far


@dataclass(frozen=True)
class Begun:
    """A stage a stopped fine-tune had begun: the chunks it acted (their data, finished returns and
    metric lines, steps counted from the stage's start), and every seed's state after the last one
    whose updates were kept (`staged` goes on from there, within the stage)."""

    stage: int
    chunks: list[Chunk]
    state: object


def _resalt(stage: int, chunk: int) -> int:
    """The salt of stage `stage`'s environments and exploration from its chunk `chunk` on: the stage's
    own number from its start, another for a stage resumed within (fresh resets after the stop)."""
    return stage if chunk == 0 else stage * 1_000_003 + chunk


def staged(run: Run, env_id: str, steps: int, log: Dataset, *, stages: int, margin: float | None = None,
           offline_share: float = 0.5, batch_size: int = 256, chunk_size: int = 500, progress: bool = True,
           on_stage: Callable[[StageDone], None] | None = None, after: StageDone | None = None,
           gate: Callable | None = None, on_chunk: Callable[[int, Chunk], None] | None = None,
           begun: Begun | None = None, epsilon: float = 0.0) -> tuple[Run, dict]:
    """`run` continued online for `steps` environment steps per seed, released in `stages` stages
    (whole chunks each), with the rollback rule: while a stage runs, once a seed has finished
    MIN_EPISODES episodes in it, a mean return of those below its floor minus `margin` stops the
    stage, and that seed's state (parameters and optimiser) goes back to the stage's start, the
    policy deployed before. The other seeds keep what they learned up to that chunk. A seed's
    floor is the lower end of the 95 % interval of the log's episode returns (the behaviour) in
    stage 1, then of its own realised returns in its last stage whose policy it went on with.
    `margin` (units of return) defaults to ROLLBACK_MARGIN_SHARE of the range of the log's returns.
    Each stage acts from resets of its own (finetune_online's salt); every seed's replay keeps
    all it collected online, in every stage, rolled back or not (data are data).

    With a `gate` (tether.ope.stages.stage_gate), each stage ends with it: a seed that was not
    rolled back goes on with what it learned only if the gate finds it better than the policy it
    started the stage with, on the log and all online data so far; otherwise it goes on from that
    start. `gate(candidate, incumbent, log, online) -> [{"deploy": bool, ...} per seed]`.

    `on_stage` is called after each stage with where it stands (StageDone); `after`, one such,
    goes on from there (finetune_run's resume): the same stages follow as without a stop.
    `on_chunk(stage, chunk)` is called after each chunk (its step counted from the stage's start),
    before the rollback rule looks at it; `begun` goes on within the stage after `after` from the
    chunks a stopped fine-tune acted in it: they count toward its steps, its realised returns and
    its online data, and the stage goes on from fresh resets. A discrete run acts ε-greedily with
    `epsilon` (finetune_online's).
    Returns the run, its metric lines numbered by step across the stages and marked with their
    stage (with `after`, those of the stages this call ran), and the record of all the stages
    (what finetune.json holds)."""
    from tether.data.summary import mean_interval

    chunks = int(steps) // chunk_size
    if stages > chunks:
        raise ConfigError(f"--budget {steps} is {chunks} chunks of {chunk_size} steps, fewer than the {stages} "
                          "stages: every stage needs at least one")
    sizes = np.diff(np.linspace(0, chunks, stages + 1).round().astype(int)) * chunk_size
    returns = log.episode_returns
    margin = ROLLBACK_MARGIN_SHARE * float(returns.max() - returns.min()) if margin is None else float(margin)
    behaviour = mean_interval(returns)
    n_seeds = len(run.seeds)
    record = {"stages": int(stages), "margin": margin, "min_episodes": MIN_EPISODES,
              "behavior": dict(zip(("mean", "lower", "upper"), map(_finite, behaviour), strict=True)), "rollbacks": 0,
              "gated": gate is not None, "gate_keeps": 0, "rows": []}  # the counts: of the rows
    state, metrics, done, gathered, first = run.state, [], 0, None, 1
    if after is not None:
        state, done, gathered, first = after.state, after.step, after.gathered, after.stage + 1
        record["rows"] = list(after.record["rows"])
    for k in range(first, stages + 1):
        floors = _floors(record["rows"], behaviour[1], run.seeds)
        seen, chunks_seen = [[] for _ in range(n_seeds)], []

        def add(chunk: Chunk, seen=seen, chunks_seen=chunks_seen) -> None:
            chunks_seen.append(chunk)
            for i, finished in enumerate(chunk.finished):
                seen[i].extend(finished)

        def check(seen=seen, floors=floors) -> None:
            fell = [i for i in range(n_seeds) if len(seen[i]) >= MIN_EPISODES and floors[i] is not None
                    and np.mean(seen[i]) < floors[i] - margin]
            if fell:
                raise _Fell(fell)

        def hook(chunk: Chunk, offset: int, k=k) -> None:
            chunk = chunk._replace(step=chunk.step + offset,
                                   lines=[{**line, "step": line["step"] + offset} for line in chunk.lines])
            add(chunk)
            if on_chunk is not None:
                on_chunk(k, chunk)
            check()

        fell: list[int] = []
        started, acting = state, state
        try:
            if begun is not None and begun.stage == k:
                for chunk in begun.chunks:
                    add(chunk)
                acting = begun.state
                check()
            acted = chunks_seen[-1].step if chunks_seen else 0
            if acted < sizes[k - 1]:
                so_far = gathered
                if chunks_seen:  # the stage's chunks before a stop are online data too
                    part = [episodes_of(chunks_seen, i, run.spec.action_space) for i in range(n_seeds)]
                    so_far = part if gathered is None else [Dataset.concatenate([g, c]) for g, c in
                                                            zip(gathered, part, strict=True)]
                finetune_online(dataclasses.replace(run, state=acting), env_id, steps=int(sizes[k - 1]) - acted,
                                offline=log, offline_share=offline_share, batch_size=batch_size,
                                chunk_size=chunk_size, progress=progress, on_chunk=partial(hook, offset=acted),
                                salt=_resalt(k, acted // chunk_size), gathered=so_far, reserve=int(steps),
                                epsilon=epsilon)
        except _Fell as stop:
            fell = stop.seeds
        last = chunks_seen[-1]
        state = _per_seed([i not in fell for i in range(n_seeds)], last.state, state)
        lines = [{**line, "step": line["step"] + done, "stage": k} for c in chunks_seen for line in c.lines]
        metrics += lines
        for i in range(n_seeds):
            mean, lower, upper = mean_interval(seen[i]) if seen[i] else (None, None, None)
            record["rows"].append({"stage": k, "seed": run.seeds[i], "steps": int(last.step), "episodes": len(seen[i]),
                                   "realised": mean, "realised_lower": _finite(lower),
                                   "realised_upper": _finite(upper),  # None: one episode gives no interval
                                   # None where no floor holds (a log of one episode has no interval)
                                   "floor": None if floors[i] is None else floors[i] - margin,
                                   "rolled_back": i in fell})
        done += last.step
        collected = [episodes_of(chunks_seen, i, run.spec.action_space, {"stage": k, "seed": run.seeds[i]})
                     for i in range(n_seeds)]
        gathered = collected if gathered is None else [Dataset.concatenate([g, c]) for g, c in
                                                        zip(gathered, collected, strict=True)]
        decisions = [None] * n_seeds
        if gate is not None and len(fell) < n_seeds:
            decisions = [None if i in fell else d for i, d in enumerate(gate(
                dataclasses.replace(run, state=state), dataclasses.replace(run, state=started), log, gathered))]
            deploy = [d is None or d["deploy"] for d in decisions]
            state = _per_seed(deploy, state, started)
        for row, decision in zip(record["rows"][-n_seeds:], decisions, strict=True):
            row["gate"] = decision
        record["rollbacks"] = sum(r["rolled_back"] for r in record["rows"])
        record["gate_keeps"] = sum(_gate_kept(r) for r in record["rows"])
        if on_stage is not None:
            on_stage(StageDone(k, state, done, record, lines, collected, gathered))
    settings = dataclasses.replace(run.settings, steps=int(done), chunk_size=chunk_size, batch_size=batch_size)
    return Run(run.algo, run.config, run.spec, settings, state, int(done), metrics), record


def _finite(x: float | None) -> float | None:
    """x for JSON: None where it is not a finite number (an interval's end one value does not give)."""
    return float(x) if x is not None and np.isfinite(x) else None


def _per_seed(take: list[bool], new, old):
    """Every seed's state from `new` where `take` is true, else from `old` (states [seeds, ...])."""
    take = np.asarray(take)
    return jax.tree.map(lambda a, b: jnp.where(take.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, old)


def _gate_kept(row: dict) -> bool:
    """A stage's row whose gate sent the seed back to the stage's start (the policy deployed before)."""
    return row.get("gate") is not None and not row["gate"]["deploy"]


def _floors(rows: list[dict], behaviour_lower: float, seeds: list[int]) -> list[float | None]:
    """Each seed's floor before the next stage, from the stages' rows so far: the behaviour's lower
    bound, replaced by the seed's realised lower bound after each stage whose policy it went on
    with (enough episodes, not rolled back, and not sent back to the stage's start by the gate: the
    floor is the deployed policy's)."""
    floors = {s: behaviour_lower if np.isfinite(behaviour_lower) else None for s in seeds}
    for row in rows:
        if not row["rolled_back"] and not _gate_kept(row) and row["episodes"] >= MIN_EPISODES:
            floors[row["seed"]] = row["realised_lower"]
    return [floors[s] for s in seeds]


ONLINE_DIR = "online"  # a staged fine-tune's online data, one Parquet file per stage and seed
EVAL_SEED = 0  # the start's and the result's greedy episodes: tether evaluate's own environment seeds


def _interval(values) -> dict:
    """Mean and normal 95 % interval of some returns, for JSON: None for an end two values do not give."""
    from tether.data.summary import mean_interval

    mean, lower, upper = mean_interval(values)
    return {"mean": mean, "lower": _finite(lower), "upper": _finite(upper)}


def run_summary(seeds: list[int], metrics: list[dict], online: list[tuple[int, float]],
                start: Returns | None = None, final: Returns | None = None,
                scratch: list[tuple[int, float]] | None = None) -> dict:
    """A fine-tuned run's report, per seed and on average over the seeds.

    `online`, per seed, is (episodes finished online, their summed return); `metrics` the
    run's metric lines with each chunk's `episode_return`; `start` and `final` the greedy
    returns of the offline start and of the result (tether.evaluate); `scratch`, as `online`, for
    the same algorithm trained online from scratch with the same steps.

    - **dip**: how far the mean of a chunk's finished online episodes fell below the start's mean
      return, at its lowest (0 where none did);
    - **regret against the start**: the start's mean return times the episodes finished online,
      less their return (negative: they earned more than the start would have);
    - **regret against scratch**: the same with the mean return of the episodes that learning
      from scratch finished in the same steps in place of the start's. (A sum over the steps
      would not do: where every step earns the same, as in CartPole, any two policies earn alike
      in the same steps, and differ only in how many episodes they fit in.)

    Each regret is None where no online episode finished (or none from scratch)."""
    rows = []
    for i, seed in enumerate(seeds):
        episodes, earned = online[i]
        chunks = [m["episode_return"] for m in metrics if m["seed"] == seed and m.get("episode_return") is not None]
        row = {"seed": seed, "online_episodes": int(episodes), "online_return": float(earned),
               "lowest_chunk": min(chunks) if chunks else None}
        for name, returns in (("start", start), ("final", final)):
            if returns is not None:
                row[name] = _interval(returns.returns[i])
                if returns.normalized is not None:
                    row[name]["normalized"] = float(returns.normalized[i])
        s = row["start"]["mean"] if start is not None else None
        row["dip"] = None if s is None or not chunks else max(0.0, s - min(chunks))
        row["regret_vs_start"] = None if s is None or not episodes else s * episodes - earned
        if scratch is not None:
            n, total = int(scratch[i][0]), float(scratch[i][1])
            row["scratch_episodes"], row["scratch_mean"] = n, total / n if n else None
            row["regret_vs_scratch"] = None if not n or not episodes else total / n * episodes - earned
        rows.append(row)

    def mean(key, sub=None):
        values = [r[key] if sub is None else r[key][sub] for r in rows if r.get(key) is not None]
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    return {"eval_episodes": None if start is None else int(start.returns.shape[1]), "eval_seed": EVAL_SEED,
            "seeds": rows, "mean": {"start": mean("start", "mean"), "final": mean("final", "mean"),
                                    "dip": mean("dip"), "regret_vs_start": mean("regret_vs_start"),
                                    "regret_vs_scratch": mean("regret_vs_scratch")}}


def stage_counts(rows: list[dict], seeds: list[int]) -> list[tuple[int, float]]:
    """Per seed, the episodes its stages finished online and their summed return, from a staged
    record's rows (run_summary's `online`)."""
    return [(sum(r["episodes"] for r in rows if r["seed"] == s),
             sum(r["realised"] * r["episodes"] for r in rows if r["seed"] == s and r["episodes"])) for s in seeds]


class Tally:
    """An on_chunk hook that counts each seed's finished episodes and sums their return
    (run_summary's `online`, in `counts`)."""

    def __init__(self, seeds: int):
        self.counts = [(0, 0.0)] * seeds

    def __call__(self, chunk: Chunk) -> None:
        self.counts = [(n + len(f), total + float(sum(f))) for (n, total), f in zip(self.counts, chunk.finished,
                                                                                   strict=True)]


def _from_scratch(run: Run, env_id: str, steps: int, batch_size: int, chunk_size: int,
                  progress: bool) -> list[tuple[int, float]]:
    """The same algorithm and config, trained online from scratch (no log, no parameters) for the
    same steps and seeds: per seed, the episodes it finished and their summed return."""
    tally = Tally(len(run.seeds))
    config = {f.name: getattr(run.config, f.name) for f in dataclasses.fields(run.config)}
    train_online(env_id, run.algo.name, config, steps=steps, seeds=len(run.seeds), seed=run.settings.seed,
                 batch_size=batch_size, chunk_size=chunk_size, progress=progress, on_chunk=tally)
    return tally.counts




def finetune_run(run_dir, env_id: str, steps: int, out, *, data=None, offline_share: float = 0.5,
                 batch_size: int | None = None, chunk_size: int = 500, stages: int = 1, margin: float | None = None,
                 resume: bool = False, gate: Callable | None = None, eval_episodes: int = 10,
                 scratch: bool = False, epsilon: float = 0.0, progress: bool = True,
                 on_stage: Callable[[StageDone], None] | None = None,
                 on_chunk: Callable[[int, Chunk], None] | None = None) -> Run:
    """`tether finetune RUN`: the run folder `run_dir` continued online (finetune_online) for
    `steps` environment steps per seed, with the dataset it was trained on (or `data`, a path
    or a Dataset) as the offline half of the replay; the result is a new run folder `out` (config.json, metrics.jsonl
    with each chunk's episode_return, params.msgpack) that evaluate, export and ope read.

    With `stages` above 1 the steps are released in stages under the rollback rule (`staged`).
    After each stage, before anything depends on it, `out` gets that stage's online data
    (online/stageKK-seedS.parquet, a Dataset per seed), finetune.json (each stage's realised return
    and rollback per seed), its metric lines and a checkpoint of every seed's state, and then
    `on_stage` is called. With a `gate` (tether.ope.stages.stage_gate) each stage ends with it, as
    in `staged`. Within a stage, each chunk's online data and then every seed's state after it
    are written as the chunk ends (online/stageKK-chunkSTEP.npz, online/stageKK-state.msgpack),
    then `on_chunk(stage, chunk)` is called; a stage's chunk files go when its own data file is
    written. A staged fine-tune stopped at any point keeps what it collected, and `resume` goes on
    with the same settings: after the last stage whose checkpoint was written it ends as the same
    run without a stop would; a stage stopped within goes on from its last chunk on disk, with
    fresh resets, its chunks so far kept (Begun).

    Before going online the start's greedy policy is scored over `eval_episodes` episodes per seed
    (environment seeds EVAL_SEED on, as `tether evaluate`), and so is the result; with `scratch`
    the same algorithm is also trained online from scratch for the same steps. finetune.json's
    `summary` (run_summary) then gives each seed's start and result, the dip, and the regrets
    against the start and against scratch. `eval_episodes` 0 scores nothing (no dip, no regret
    against the start). An unstaged fine-tune's online data are kept as stage 1's. A discrete run
    acts ε-greedily online with `epsilon` (0: greedily). Its updates draw batches of the run's own
    batch size unless `batch_size` says otherwise."""
    from tether.data.dataset import fingerprint, load_file
    from tether.data.registry import load_any
    from tether.engine import DatasetRef, RunFolder, load_run

    folder = RunFolder(out)
    stages = argument("stages", stages)
    if resume and stages == 1:
        raise ConfigError("resume applies to a staged fine-tune (its stages are its checkpoints): give 2 or more stages")
    if folder.exists() and not resume:
        raise ConfigError(f"{folder.path} already holds a run; choose another --out"
                          + (", or pass --resume to continue it" if stages > 1 else ""))
    run = load_run(run_dir)
    ref = run.record.dataset if run.record is not None else None
    if data is None and ref is not None and ref.stream:
        raise ConfigError(f"{run_dir} was trained on a streamed dataset; fine-tuning keeps its log in memory: "
                          f"give a log that fits with --data")
    source = data if data is not None else (ref.path if ref is not None else None)
    if source is None:
        raise ConfigError(f"{run_dir} does not record the path of the dataset it was trained on; give it with --data")
    log = source if isinstance(source, Dataset) else load_any(source)
    if data is None and ref.sha256 and fingerprint(log) != ref.sha256:
        raise ConfigError(f"{source} is not the dataset {run_dir} was trained on (its SHA-256 differs); "
                          f"give the log to use with --data")
    if stages == 1 and margin is not None:
        raise ConfigError("a rollback margin applies to a staged fine-tune: give 2 or more stages")
    if stages == 1 and gate is not None:
        raise ConfigError("the stage gate applies to a staged fine-tune: give 2 or more stages")
    margin = None if margin is None else argument("rollback_margin", margin)
    eval_episodes = argument("eval_episodes", eval_episodes)
    epsilon = argument("epsilon", epsilon)
    if epsilon and not isinstance(run.spec.action_space, Discrete):
        raise ConfigError(f"epsilon applies to a run with discrete actions; {run_dir}'s are continuous")
    batch_size = run.settings.batch_size if batch_size is None else argument("batch_size", batch_size)
    settings = Settings(int(steps), len(run.seeds), run.settings.seed, int(batch_size), int(chunk_size))
    record = RunConfig(run.algo, run.config, settings, run.spec,
                       DatasetRef.of(log, None if isinstance(source, Dataset) else str(source)))
    keys = init_keys(settings)
    saved = None  # the stopped fine-tune's record, checked before the folder is opened to go on
    if resume and (folder.path / STAGES_FILE).is_file():
        from tether.engine.folder import read_json

        saved = read_json(folder.path / STAGES_FILE, "staged fine-tune record")
        _same_stages(saved, folder.path, steps, stages, margin, gate is not None, epsilon, offline_share)
    start = evaluate(run, env_id, episodes=eval_episodes, seed=EVAL_SEED) if eval_episodes else None
    kept = False  # a staged fine-tune with a chunk on disk keeps its folder when stopped
    online_dir = folder.path / ONLINE_DIR
    ours = not online_dir.exists()  # online data this call writes, removed with the run if it is not kept
    try:
        with folder.lock():
            done, carry, _ = folder.start(record, (run.state, keys), resume=resume)
            kept = done > 0 or bool(_chunk_files(online_dir))
            if stages == 1:
                chunks, tally = [], Tally(len(run.seeds))

                def seen(chunk: Chunk) -> None:
                    chunks.append(chunk)
                    tally(chunk)

                tuned = finetune_online(run, env_id, steps=steps, offline=log, offline_share=offline_share,
                                        batch_size=batch_size, chunk_size=chunk_size, progress=progress,
                                        on_chunk=seen, epsilon=epsilon)
                _save_online(folder.path, 1, run.seeds, [episodes_of(chunks, i, run.spec.action_space, {
                    "stage": 1, "seed": s}) for i, s in enumerate(run.seeds)])
                doc = {"stages": 1, "budget": int(steps), "epsilon": epsilon, "offline_share": offline_share}
                online = tally.counts
            else:
                after = _stages_on_disk(saved, folder.path, done, carry[0], load_file) if done else None
                finished = after.stage if after is not None else 0
                remove_stale_temporaries(online_dir)  # what a kill left of a chunk's files
                for stale in _chunk_files(online_dir):  # of stages kept whole, or past a damaged checkpoint
                    if _stage_of(stale) != finished + 1:
                        stale.unlink()
                begun = _stage_begun(online_dir, finished + 1, carry[0])
                if begun is not None:
                    notice(f"{begun.chunks[-1].step:,} steps of stage {finished + 1} are on disk in {online_dir}: "
                           "kept, and the stage goes on from there")

                settings_kept = {"budget": int(steps), "requested_margin": margin, "epsilon": epsilon,
                                 "offline_share": offline_share}  # what a resume must give again

                def keep_chunk(k: int, chunk: Chunk) -> None:
                    nonlocal kept
                    if not kept:  # the first online data: the folder is a fine-tune to resume from here on
                        atomic_write(folder.path / STAGES_FILE, json.dumps(
                            {"stages": stages, "gated": gate is not None, **settings_kept, "rows": []},
                            indent=1).encode())
                        folder.write_checkpoint(0, (run.state, keys))
                    _save_chunk(online_dir, k, chunk)
                    kept = True
                    if on_chunk is not None:
                        on_chunk(k, chunk)

                def keep(stage: StageDone) -> None:
                    _save_online(folder.path, stage.stage, run.seeds, stage.collected)
                    atomic_write(folder.path / STAGES_FILE, json.dumps(
                        {**stage.record, **settings_kept}, indent=1).encode())
                    folder.append_metrics(stage.lines)
                    folder.write_checkpoint(stage.step, (stage.state, keys))  # the stage is done from here on
                    for part in _chunk_files(online_dir):
                        if _stage_of(part) <= stage.stage:
                            part.unlink()
                    if on_stage is not None:
                        on_stage(stage)

                tuned, doc = staged(run, env_id, steps, log, stages=stages, margin=margin, offline_share=offline_share,
                                    batch_size=batch_size, chunk_size=chunk_size, progress=progress,
                                    on_stage=keep, after=after, gate=gate, on_chunk=keep_chunk, begun=begun,
                                    epsilon=epsilon)
                tuned.metrics = folder.metrics()
                doc = {**doc, **settings_kept}
                online = stage_counts(doc["rows"], run.seeds)
            final = evaluate(tuned, env_id, episodes=eval_episodes, seed=EVAL_SEED) if eval_episodes else None
            # from scratch for the steps this run acted (a stage stopped by a rollback acts fewer)
            counts = _from_scratch(run, env_id, int(tuned.step), batch_size, chunk_size, progress) if scratch else None
            doc["summary"] = run_summary(run.seeds, tuned.metrics, online, start, final, counts)
            doc["from"], doc["env"] = str(run_dir), env_id
            atomic_write(folder.path / STAGES_FILE, json.dumps(doc, indent=1).encode())
            if stages == 1:
                folder.append_metrics(tuned.metrics)
            folder.write_params(tuned.step, (tuned.state, keys))
    except BaseException:  # nothing half-written: a stopped or refused fine-tune leaves no run behind,
        if not kept:  # unless a staged one has online data on disk, to resume
            if ours:
                shutil.rmtree(online_dir, ignore_errors=True)
                (folder.path / STAGES_FILE).unlink(missing_ok=True)
            folder.discard()
        raise
    tuned.path, tuned.record = folder.path, record
    return tuned


def _save_chunk(online_dir, stage: int, chunk: Chunk) -> None:
    """A stage's chunk as it ends, each file atomically: its transitions, reset and time-limit
    masks, finished returns and metric lines (stageKK-chunkSTEP.npz, STEP its last step counted
    from the stage's start), then every seed's state after its updates (stageKK-state.msgpack)."""
    from tether.engine.folder import serialize

    online_dir.mkdir(exist_ok=True)
    buffer = io.BytesIO()
    np.savez(buffer, **chunk.rows._asdict(), valid=chunk.valid, truncated=chunk.truncated,
             finished=np.array(json.dumps(chunk.finished)), lines=np.array(json.dumps(chunk.lines)))
    atomic_write(online_dir / f"stage{stage:02d}-chunk{chunk.step:010d}.npz", buffer.getvalue())
    atomic_write(online_dir / f"stage{stage:02d}-state.msgpack", serialize(chunk.step, chunk.state))


_CHUNK_FILE = re.compile(r"stage(\d+)-(chunk(\d+)\.npz|state\.msgpack)")


def _chunk_files(online_dir) -> list:
    """The chunk files on disk and their stages' state files, by stage, the chunks by step."""
    if not online_dir.is_dir():
        return []
    found = [f for f in online_dir.iterdir() if _CHUNK_FILE.fullmatch(f.name)]
    return sorted(found, key=lambda f: (_stage_of(f), f.name.endswith(".msgpack"), _chunk_step(f)))


def _stage_of(f) -> int:
    return int(_CHUNK_FILE.fullmatch(f.name).group(1))


def _chunk_step(f) -> int:
    step = _CHUNK_FILE.fullmatch(f.name).group(3)
    return -1 if step is None else int(step)


def _stage_begun(online_dir, stage: int, template) -> Begun | None:
    """The chunks stage `stage` of a stopped fine-tune acted (its chunk files, oldest first), the
    last one's episodes cut where the stop came (a truncation: they did not terminate), and the
    state after the last chunk whose updates were written (else the stage's start, `template`)."""
    from tether.engine.folder import read_state

    files = [f for f in _chunk_files(online_dir) if _stage_of(f) == stage and f.suffix == ".npz"]
    if not files:
        return None
    chunks = []
    for f in files:
        try:
            with np.load(f) as z:
                chunks.append(Chunk(_chunk_step(f), None, Replay(*(z[k] for k in Replay._fields)), z["valid"],
                                    z["truncated"].copy(), json.loads(str(z["lines"])), json.loads(str(z["finished"]))))
        except (OSError, ValueError, KeyError) as e:  # a zip that does not read, a field missing
            raise ConfigError(f"cannot resume from {f}: it does not read as a chunk of online data "
                              f"({type(e).__name__}); move it away to collect that chunk again") from None
    last = chunks[-1]
    last.truncated[:, -1] |= last.valid[:, -1] & (last.rows.terminals[:, -1] == 0)
    where = online_dir / f"stage{stage:02d}-state.msgpack"
    step, state = read_state(where, template) if where.is_file() else (0, template)
    if step != last.step:  # stopped between a chunk's data and its state: its updates are lost, not its data
        notice(f"the state after step {last.step:,} of stage {stage} was not written; it goes on from "
               + (f"the state after step {step:,}" if step else "the stage's start"))
    chunks[-1] = last._replace(state=state)
    return Begun(stage, chunks, state)


def _save_online(path, stage: int, seeds: list[int], parts: list[Dataset]) -> None:
    """A stage's online data, one Dataset per seed: ONLINE_DIR/stageKK-seedS.parquet, each atomically."""
    (path / ONLINE_DIR).mkdir(exist_ok=True)
    for seed, part in zip(seeds, parts, strict=True):
        part.save(path / ONLINE_DIR / f"stage{stage:02d}-seed{seed}.parquet")


def _same_stages(saved: dict, path, steps: int, stages: int, margin: float | None, gated: bool,
                 epsilon: float, offline_share: float) -> None:
    """A resume's budget, stages, margin, gate, ε and log share are those the stopped fine-tune
    ran with (a record from before ε and the share were kept: greedy, and the share unchecked)."""
    given = {"budget": int(steps), "stages": stages, "margin": margin, "gate": gated, "epsilon": epsilon,
             "offline-share": offline_share}
    had = {"budget": saved.get("budget"), "stages": saved.get("stages"), "margin": saved.get("requested_margin"),
           "gate": saved.get("gated", False), "epsilon": saved.get("epsilon", 0.0),
           "offline-share": saved.get("offline_share", offline_share)}

    def said(key, value):
        return ("the gate" if value else "--no-gate") if key == "gate" else f"--{key} {value}"

    if had != given:
        differ = [k for k in given if had[k] != given[k]]
        raise ConfigError(f"cannot resume {path}: it was run with " + ", ".join(said(k, had[k]) for k in differ)
                          + ", this command gives " + ", ".join(said(k, given[k]) for k in differ))


def _stages_on_disk(saved: dict | None, path, done: int, state, load_file) -> StageDone:
    """The stages a stopped fine-tune finished, up to its checkpoint at `done` steps: their rows of
    its record `saved`, its state and online data, for `staged` to go on after them."""
    if saved is None:
        raise ConfigError(f"cannot resume {path}: it has a checkpoint but no {STAGES_FILE}")
    acted, rows, finished = 0, [], 0
    for k in sorted({r["stage"] for r in saved["rows"]}):
        of_stage = [r for r in saved["rows"] if r["stage"] == k]
        if acted + of_stage[0]["steps"] > done:  # written after the last checkpoint: collected again
            break
        acted, rows, finished = acted + of_stage[0]["steps"], rows + of_stage, k
    if acted != done:
        raise ConfigError(f"cannot resume {path}: its checkpoint at step {done} is not the end of a stage in "
                          f"{STAGES_FILE}")
    seeds = [r["seed"] for r in rows if r["stage"] == 1]  # the run's order
    gathered = [Dataset.concatenate([load_file(path / ONLINE_DIR / f"stage{k:02d}-seed{s}.parquet")
                                     for k in range(1, finished + 1)]) for s in seeds]
    return StageDone(finished, state, done, {**saved, "rows": rows}, [], [], gathered)
