"""Run a policy written by `tether export RUN --format numpy --out policy.npz` with NumPy alone.

This file imports nothing but NumPy and the standard library: copy it next to your code.

    from export_loader import Policy
    policy = Policy("policy.npz")
    out = policy(obs)        # obs [batch, obs_dim] (or one [obs_dim] row) -> dict of arrays
    out["action"]            # int64 [batch]: the greedy action, or float32 [batch, act_dim] (continuous)
    out["q_values"]          # float32 [batch, n] where the policy is value-based (dqn, cql, bcq, spibb)
    out["logits"]            # float32 [batch, n] where it is a categorical policy (bc, iql)
    out["probabilities"]     # float32 [batch, n] for a tabular policy (tether fit's spibb): act samples it
    policy.meta              # algorithm, seed, training step, rule, ...
"""

import json

import numpy as np


def nearest(x, table):
    """The row of `table` [S, d] nearest each row of x [B, d] (squared distance)."""
    return ((x[:, None, :] - table[None]) ** 2).sum(-1).argmin(-1)


class Policy:
    def __init__(self, path):
        with np.load(path, allow_pickle=False) as f:
            self.meta = json.loads(str(f["meta"]))
            self.arrays = {k: f[k] for k in f.files if k != "meta"}
        if self.meta.get("format") != "tether-policy" or self.meta.get("version") != 1:
            raise ValueError(f"{path} is not a tether policy export of version 1")

    def _net(self, name, x):
        layers = self.meta["nets"][name]
        for i in range(layers):  # Dense layers with ReLU between them, none after the last
            x = x @ self.arrays[f"{name}.{i}.kernel"] + self.arrays[f"{name}.{i}.bias"]
            if i < layers - 1:
                x = np.maximum(x, 0)
        return x

    def __call__(self, obs):
        x = np.asarray(obs, dtype=np.float32)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        if x.ndim != 2 or x.shape[1] != self.meta["obs_dim"]:
            raise ValueError(f"observations must be [batch, {self.meta['obs_dim']}], got {x.shape}")
        if self.meta["rule"] == "table":
            # a tabular policy (tether fit's SPIBB): the probabilities of the nearest listed
            # observation; it acts by sampling them, so there is no single greedy action
            out = {"probabilities": self.arrays["table.probabilities"][nearest(x, self.arrays["table.observations"])]}
            return {k: v[0] for k, v in out.items()} if single else out
        if "obs_mean" in self.arrays:  # the normalisation the policy was trained with
            x = (x - self.arrays["obs_mean"]) / self.arrays["obs_std"]
        out = {name: self._net(name, x) for name in self.meta["nets"]}
        score = out[self.meta["score"]]
        if self.meta["rule"] == "tanh_box":  # continuous: tanh of the mean, mapped onto the bounds
            low, high = self.arrays["action_low"], self.arrays["action_high"]
            unit = np.tanh(score[:, : len(low)])
            out["action"] = np.clip(low + (unit + 1) * 0.5 * (high - low), low, high).astype(np.float32)
            return {k: v[0] for k, v in out.items()} if single else out
        if self.meta["rule"] == "constrained_argmax":
            # BCQ: only actions whose behaviour probability is above threshold x the largest one
            g = out[self.meta["behavior"]]
            p = np.exp(g - g.max(-1, keepdims=True))
            p = p / p.sum(-1, keepdims=True)
            score = np.where(p / p.max(-1, keepdims=True) > self.meta["threshold"], score, -np.inf)
        if self.meta["rule"] == "support_argmax":
            # SPIBB: the best action by Q among those of behaviour probability >= threshold, or
            # the behaviour's likeliest where none has that much
            g = out[self.meta["behavior"]]
            p = np.exp(g - g.max(-1, keepdims=True))
            ok = p / p.sum(-1, keepdims=True) >= self.meta["threshold"]
            score = np.where(ok.any(-1, keepdims=True), np.where(ok, score, -np.inf), g)
        out["action"] = score.argmax(-1).astype(np.int64)
        return {k: v[0] for k, v in out.items()} if single else out

    def act(self, obs, rng=None):
        out = self(obs)
        if "action" in out:
            return out["action"]
        p = np.atleast_2d(out["probabilities"])  # a stochastic table: sample it
        u = (rng or np.random.default_rng()).random((len(p), 1))
        a = np.minimum((u > np.cumsum(p, axis=1)).sum(axis=1), p.shape[1] - 1).astype(np.int64)
        return a[0] if np.ndim(obs) == 1 else a
