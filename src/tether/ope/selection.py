"""Policy selection: rank policies by an estimate and, where an environment can be run, compare
the ranking with the true returns (rank correlation and regret@k, as in Fu et al. 2021,
"Benchmarks for Deep Off-Policy Evaluation", Sec. 5)."""

from __future__ import annotations

import numpy as np

from tether.ope.core import OPEError, Policy
from tether.progress import Progress


def ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (ties share the mean of their positions), 0-based."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind="mergesort")
    r = np.empty(len(x))
    r[order] = np.arange(len(x))
    for v in np.unique(x):
        tie = x == v
        r[tie] = r[tie].mean()
    return r


def spearman(estimated, true) -> float | None:
    """Spearman's rank correlation; None when either side has no spread (it is undefined)."""
    a, b = ranks(estimated), ranks(true)
    if len(a) < 2 or a.std() == 0 or b.std() == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def regret_at_k(estimated, true, k: int) -> float:
    """max true − max true among the k policies the estimate ranks highest (0: the best is in the top k)."""
    est, tru = np.asarray(estimated, np.float64), np.asarray(true, np.float64)
    top = np.argsort(-est, kind="mergesort")[: max(1, int(k))]
    return float(tru.max() - tru[top].max())


def compare(names: list[str], estimated: list[float | None], true: list[float], k: int = 3) -> dict:
    """Selection quality of one estimator; unsupported estimates rank last."""
    est = np.array([-np.inf if e is None else e for e in estimated], np.float64)
    tru = np.asarray(true, np.float64)
    finite = np.where(np.isfinite(est), est, np.nanmin(np.where(np.isfinite(est), est, np.nan)) - 1
                      if np.isfinite(est).any() else 0.0)
    spread = float(tru.max() - tru.min())
    k = min(k, len(names))
    out = {"policies": len(names), "spearman": spearman(finite, tru), f"regret@{k}": regret_at_k(finite, tru, k),
           "regret@1": regret_at_k(finite, tru, 1), "true_spread": spread,
           "ranking": [names[i] for i in np.argsort(-finite, kind="mergesort")]}
    if spread > 0:
        out["normalized_regret@1"] = out["regret@1"] / spread
    return out


def draw_actions(policy: Policy, observations: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action per observation as the policy acts (and FQE evaluates it): a draw from its
    action_probs, or for continuous actions its deterministic action or a sample of its Gaussian,
    in the action space's units."""
    from tether.ope import continuous as c

    space = policy.action_space
    if space.kind == "continuous":
        mean_u, std_u = c.fqe_action_stats(policy, observations)
        return c.from_unit(c.sample_unit(mean_u, std_u, 1, rng, c.squash_of(policy))[:, 0], space)
    pr = policy.action_probs(observations)
    u = rng.random((len(observations), 1))
    return np.minimum((u >= np.cumsum(pr, axis=1)).sum(axis=1), pr.shape[1] - 1)


def rollout_values(policies: list[Policy], env_id: str, *, episodes: int = 20, gamma: float,
                   seed: int = 1_000_000, max_steps: int = 100_000, action_seed: int | None = None) -> list[dict]:
    """True values by rollouts: each policy's actions drawn from its action_probs (greedy
    policies are one-hot), env seeds seed, seed + 1, ... the same for every policy. Continuous
    policies act as FQE evaluates them: a deterministic policy (a run's act) by its own action,
    a Gaussian policy by samples. action_seed (default: seed) seeds the actions' draws, so the
    same initial states can be replayed with fresh action noise."""
    from tether.data.spaces import space_from_gymnasium
    from tether.rollouts import make_vector_env

    n_p = len(policies)
    env = make_vector_env(env_id, n_p * episodes)
    rng = np.random.default_rng(seed if action_seed is None else action_seed)
    try:
        space = space_from_gymnasium(env.single_action_space)
        for p in policies:
            if p.action_space != space:
                raise OPEError(f"{env_id}'s action space {space.to_dict()} differs from the policy's")
        obs, _ = env.reset(seed=[seed + e for _ in range(n_p) for e in range(episodes)])
        disc = np.zeros(n_p * episodes)
        undisc = np.zeros(n_p * episodes)
        t = np.zeros(n_p * episodes)
        done = np.zeros(n_p * episodes, bool)
        with Progress(f"true values by rollouts in {env_id}", n_p * episodes, unit="episodes") as advance:
            for _ in range(max_steps):
                o = np.asarray(obs, np.float32).reshape(n_p, episodes, -1)
                a = np.concatenate([draw_actions(p, o[i], rng) for i, p in enumerate(policies)])
                obs, r, term, trunc, _ = env.step(a.astype(np.float32) if space.kind == "continuous"
                                                  else a.astype(np.int64))
                live = ~done
                disc += np.where(live, gamma ** t * r, 0.0)
                undisc += np.where(live, r, 0.0)
                t += live
                done |= term | trunc
                advance(int((done & live).sum()))
                if done.all():
                    break
            else:
                raise OPEError(f"{env_id}: episodes did not end within {max_steps} steps")
    finally:
        env.close()
    d, u = disc.reshape(n_p, episodes), undisc.reshape(n_p, episodes)
    return [{"discounted": float(d[i].mean()), "discounted_std": float(d[i].std()),
             "return": float(u[i].mean()), "return_std": float(u[i].std()), "episodes": episodes}
            for i in range(n_p)]
