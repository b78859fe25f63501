"""The gate at the end of each stage of a run's staged fine-tune (tether.online.staged): before
a seed's newly learned policy goes on to the next stage, it must beat the policy the seed started
the stage with, by evidence.

Both are evaluated by FQE (tether.ope.fqe_continuous, or tether.ope.fqe for discrete actions) on
all data gathered so far: the log and every seed's online episodes. The evidence is the paired
gain, candidate minus incumbent, on the full fit and on each of the FQE refits on resampled
episodes (both policies refit on the same resamples), with FQE's own t interval of the refits'
spread. The candidate is deployed only when the interval's lower end is above 0; otherwise the
seed goes on with the incumbent.
"""

from __future__ import annotations

from collections.abc import Callable

from tether.data.dataset import Dataset
from tether.domains import argument
from tether.errors import ConfigError
from tether.ope import fqe, fqe_continuous
from tether.ope.core import DEFAULT_CONFIDENCE, run_policies

GATE_FQE_STEPS = 5_000  # FQE's updates per gate: a quarter of `tether ope`'s 20 000, every stage


def stage_gate(*, steps: int = GATE_FQE_STEPS, bootstrap: int = fqe.FQE_BOOTSTRAP,
               confidence: float = DEFAULT_CONFIDENCE, seed: int = 0, config: dict | None = None) -> Callable:
    """The gate, as staged's `gate(candidate, incumbent, log, online) -> one decision per seed`:
    each seed's candidate (the Run `candidate`'s state) against its incumbent (`incumbent`'s), by
    FQE with `steps` updates and `bootstrap` refits (`config`: FQE's options, as `tether ope
    --fqe-set`), on the log and `online`, each seed's online data so far."""
    steps, bootstrap, confidence = (argument(k, v) for k, v in (("fqe_steps", steps), ("fqe_bootstrap", bootstrap),
                                                                 ("confidence", confidence)))
    if bootstrap is None or bootstrap < 2:
        raise ConfigError(f"the stage gate's interval needs at least 2 FQE refits, got fqe_bootstrap={bootstrap}")

    def gate(candidate, incumbent, log: Dataset, online: list[Dataset]) -> list[dict]:
        data = gathered_data(log, online)
        policies = run_policies(candidate, dataset=data) + run_policies(incumbent, dataset=data)
        fitter = fqe.fit if data.discrete else fqe_continuous.fit
        fitted = fitter(policies, data, gamma=getattr(candidate.config, "gamma", None), steps=steps,
                        bootstrap=bootstrap, seed=seed, config=config)
        n, out = len(candidate.seeds), []
        for i in range(n):
            new, old = fitted.values(i), fitted.values(n + i)
            lower, upper = fqe.refit_interval(new - old, confidence)
            out.append({"method": "fqe", "candidate": float(new[0]), "incumbent": float(old[0]),
                        "gain": float(new[0] - old[0]), "gain_lower": lower, "gain_upper": upper,
                        "deploy": lower is not None and lower > 0})
        return out

    return gate


def gathered_data(log: Dataset, online: list[Dataset]) -> Dataset:
    """The log and every seed's online data as one Dataset (the online parts first: each ends its
    episodes, where the log's last one may be cut)."""
    return Dataset.concatenate([*online, log], metadata=dict(log.metadata), origin=f"{log.origin} and its online data")

