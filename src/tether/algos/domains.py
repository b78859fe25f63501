"""The domain of every algorithm option: the values each config field may take, declared once here
and checked by `Algorithm.make_config` before any work, so `--set`, a TOML `[set]` table,
`tether.algos.IQL(...)`, a dict and a config dataclass all get one error naming the option, the
value and the domain (`iql option expectile must be a number in (0, 1), got 2.0`).

An option name means one thing in every algorithm that has it (SHARED: `gamma`, `tau`, `hidden`,
the learning rates, ...); a name of one paper's own (`expectile`, `alpha`) is declared under the
algorithm's name in OWN, which is looked at first. tests/test_option_domains.py fails for a field
of any config, the off-policy evaluation models' included, that has no domain here. The kinds of
domain (Real, Int, ...) and the constants shared with the public functions' arguments live in
tether.domains.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from tether.algos.nets import INITS, LOG_STD_MAX, LOG_STD_MIN
from tether.domains import (  # the domain kinds and shared constants, kept importable from here
    COUNT,
    DISCOUNT,
    FLAG,
    POLYAK,
    POSITIVE,
    RATE,
    SHARE,
    WEIGHT,
    WIDTHS,
    Choice,
    Domain,
    Int,
    Maybe,
    Real,
)
from tether.domains import Flag as Flag
from tether.domains import Widths as Widths
from tether.errors import ConfigError


@dataclass(frozen=True)
class Rule:
    """A condition on several options together; `text` says it, the options' values follow."""

    options: tuple[str, ...]
    holds: Callable[[object], bool]
    text: str


SHARED: dict[str, Domain] = {
    "gamma": DISCOUNT,
    "tau": POLYAK,
    "learning_rate": RATE,
    "actor_learning_rate": RATE,
    "critic_learning_rate": RATE,
    "alpha_learning_rate": RATE,
    "log_alpha_prime_learning_rate": RATE,
    "hidden": WIDTHS,
    "vae_hidden": WIDTHS,
    "normalize_observations": FLAG,
    "normalize_rewards": FLAG,
    "critic_layer_norm": FLAG,
    "target_update_period": COUNT,  # updates between target copies
    "huber_delta": POSITIVE,  # 0 would make the TD loss flat
    "expectile": Real(0.0, 1.0, low_open=True, high_open=True),  # 0 and 1 are min and max, not expectiles
    "beta": WEIGHT,  # inverse temperature: 0 is plain cloning
    "max_weight": POSITIVE,  # the clip on exp(βA)
    "num_critics": COUNT,
    "num_samples": COUNT,
    "init_alpha": POSITIVE,  # its log is learned
    "target_entropy": Maybe(Real()),
    "policy_noise": WEIGHT,  # σ of the target smoothing, unit actions
    "noise_clip": WEIGHT,
    "policy_freq": COUNT,
}

_CQL = {
    "alpha": WEIGHT,
    "cql_alpha": WEIGHT,
    "temperature": POSITIVE,  # divides Q in the logsumexp
    "importance_sample": FLAG,
    "lagrange": FLAG,
    "target_action_gap": Real(),
    "bc_steps": Int(0),
}

OWN: dict[str, dict[str, Domain]] = {
    "awac": {"awac_lambda": POSITIVE},  # divides the advantage
    "bc": {"policy": Choice(("deterministic", "gaussian"))},  # continuous bc's POLICIES
    "bcq": {
        "threshold": Real(0.0, 1.0, high_open=True),  # the ratio to the likeliest action is ≤ 1: 1 allows none
        "logit_penalty": WEIGHT,
        "phi": WEIGHT,  # 0: the VAE's candidates unperturbed
        "lmbda": SHARE,
        "latent_clip": POSITIVE,
    },
    "cql": _CQL,
    "calql": _CQL,  # Cal-QL has CQL's options
    "edac": {"eta": WEIGHT},
    "iql": {
        "actor_log_std_init": Real(LOG_STD_MIN, LOG_STD_MAX),  # the actor clips its log std there
        "weight_init": Choice(tuple(INITS)),
    },
    "rebrac": {"actor_bc_coef": WEIGHT, "critic_bc_coef": WEIGHT, "normalize_q": FLAG},
    "sacn": {"eta": WEIGHT},
    "spibb": {"min_prob": SHARE},  # 0: nothing bootstrapped (double DQN); 1: the target copies π̂_b
    "td3bc": {"alpha": WEIGHT},  # 0: the actor clones the data
}

_PAIRS = Rule(("num_critics", "eta"), lambda c: c.eta == 0 or c.num_critics >= 2,
              "num_critics must be at least 2 when eta > 0 (the diversity term compares pairs of critics)")
RULES: dict[str, tuple[Rule, ...]] = {"sacn": (_PAIRS,), "edac": (_PAIRS,)}


def of(algo: str, option: str) -> Domain:
    """The declared domain of `algo`'s option; a field without one is a bug of its declaration."""
    found = OWN.get(algo, {}).get(option) or SHARED.get(option)
    if found is None:
        raise LookupError(f"{algo} option {option} has no declared domain (declare it in tether.algos.domains)")
    return found


def parse(algo: str, option: str, value):
    """`value` as `algo`'s config holds it, or a ConfigError naming the option, value and domain."""
    domain = of(algo, option)
    try:
        return domain.parse(value)
    except (TypeError, ValueError, KeyError, OverflowError):
        raise ConfigError(f"{algo} option {option} must be {domain.text}, got {value!r}") from None


def check_rules(algo: str, cfg) -> None:
    """The conditions on several of `algo`'s options together."""
    for rule in RULES.get(algo, ()):
        if not rule.holds(cfg):
            values = ", ".join(f"{o}={getattr(cfg, o)!r}" for o in rule.options)
            raise ConfigError(f"{algo} option {rule.text}, got {values}")
