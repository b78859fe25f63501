"""Property-based tests of the option domains (Hypothesis): for every option of every algorithm,
a value inside its declared domain builds a config holding that value, and a value outside gets a
ConfigError naming the algorithm and the option, never another exception. Each example draws
every option of a config at once (and, for the invalid case, spoils one). A few seconds in the
fast tier (FAST examples per algorithm and case); the slow tier draws SLOW."""

from __future__ import annotations

import dataclasses
import math
import string

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from helpers import every_algorithm
from tether.algos import domains
from tether.errors import ConfigError

FAST, SLOW = 30, 1_000
PROFILE = dict(deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
ALGORITHMS = every_algorithm()
WORDS = st.text(string.ascii_letters, min_size=1, max_size=8)


def valid(domain) -> st.SearchStrategy:
    """(value as given, value as the config holds it) inside `domain`."""
    if isinstance(domain, domains.Maybe):
        return st.one_of(st.sampled_from([None, "none", "null"]).map(lambda v: (v, None)), valid(domain.inner))
    if isinstance(domain, domains.Real):
        finite = st.floats(None if math.isinf(domain.low) else domain.low,
                           None if math.isinf(domain.high) else domain.high,
                           exclude_min=domain.low_open and math.isfinite(domain.low),
                           exclude_max=domain.high_open and math.isfinite(domain.high),
                           allow_nan=False, allow_infinity=False)
        return st.one_of(finite.map(lambda x: (x, x)), finite.map(lambda x: (repr(x), x)))  # strings too
    if isinstance(domain, domains.Int):
        n = st.integers(domain.low, domain.low + 10**6)
        return st.one_of(n.map(lambda i: (i, i)), n.map(lambda i: (float(i), i)), n.map(lambda i: (str(i), i)))
    if isinstance(domain, domains.Flag):
        return st.one_of(st.booleans().map(lambda b: (b, b)),
                         st.sampled_from(["true", "false", "True", "FALSE"]).map(lambda w: (w, w.lower() == "true")))
    if isinstance(domain, domains.Choice):
        return st.sampled_from(domain.values).map(lambda v: (v, v))
    if isinstance(domain, domains.Widths):
        return st.lists(st.integers(1, 4096), min_size=1, max_size=4).map(lambda w: (w, tuple(w)))
    raise AssertionError(domain)


def invalid(domain) -> st.SearchStrategy:
    """Values outside `domain`: just past a bound, NaN and infinities, and the wrong kinds."""
    wrong_kind = st.one_of(st.lists(st.integers(), min_size=2, max_size=3), st.dictionaries(WORDS, st.integers()))
    if isinstance(domain, domains.Maybe):
        return invalid(domain.inner).filter(lambda v: not (isinstance(v, str) and v.lower() in ("none", "null")))
    if isinstance(domain, domains.Real):
        outside = [st.sampled_from([math.nan, math.inf, -math.inf, True, False]), WORDS, wrong_kind]
        if math.isfinite(domain.low):
            outside.append(st.floats(max_value=domain.low, exclude_max=not domain.low_open, allow_nan=False))
        if math.isfinite(domain.high):
            outside.append(st.floats(min_value=domain.high, exclude_min=not domain.high_open, allow_nan=False))
        return st.one_of(outside)
    if isinstance(domain, domains.Int):
        fraction = st.floats(allow_nan=True).filter(lambda x: not (math.isfinite(x) and x.is_integer()))
        return st.one_of(st.integers(max_value=domain.low - 1), fraction, st.sampled_from([True, False]), WORDS,
                         wrong_kind)
    if isinstance(domain, domains.Flag):
        return st.one_of(st.integers().filter(lambda i: i not in (0, 1)), st.floats(),
                         WORDS.filter(lambda w: w.lower() not in ("true", "false")), wrong_kind)
    if isinstance(domain, domains.Choice):
        return st.one_of(WORDS.filter(lambda w: w not in domain.values), st.integers(), st.none())
    if isinstance(domain, domains.Widths):
        bad_width = st.one_of(st.integers(max_value=0), st.floats().filter(lambda x: not x.is_integer()
                                                                           if math.isfinite(x) else True), WORDS)
        return st.one_of(st.just([]), st.lists(st.integers(1, 64)).flatmap(
            lambda good: bad_width.map(lambda b: [*good, b])), bad_width, st.none())
    raise AssertionError(domain)


def _options(algo) -> list[str]:
    return [f.name for f in dataclasses.fields(algo.config)]


def every_option_valid(algo) -> st.SearchStrategy:
    """{option: (value as given, value as held)} for every option of `algo` at once."""
    return st.fixed_dictionaries({o: valid(domains.of(algo.name, o)) for o in _options(algo)})


def one_option_invalid(algo) -> st.SearchStrategy:
    """(option, a value outside its domain) for one option of `algo`."""
    return st.sampled_from(_options(algo)).flatmap(
        lambda o: invalid(domains.of(algo.name, o)).map(lambda v: (o, v)))


def check_valid(algo, pairs: dict) -> None:
    """Every option in its domain: the config holds each value (a rule on two options together,
    EDAC's num_critics ≥ 2 when eta > 0, is the one way such a set is refused)."""
    held = {o: p[1] for o, p in pairs.items()}
    candidate = dataclasses.replace(algo.config(), **held)
    broken = [r for r in domains.RULES.get(algo.name, ()) if not r.holds(candidate)]
    if broken:
        with pytest.raises(ConfigError, match=f"^{algo.name} option {broken[0].text[:20]}"):
            algo.make_config({o: p[0] for o, p in pairs.items()})
        return
    cfg = algo.make_config({o: p[0] for o, p in pairs.items()})
    assert cfg == candidate
    assert all(type(getattr(cfg, o)) is type(v) for o, v in held.items())


def check_invalid(algo, pairs: dict, bad: tuple) -> None:
    """One option outside its domain among valid ones: a one-line ConfigError naming it."""
    option, value = bad
    try:
        algo.make_config({**{o: p[0] for o, p in pairs.items()}, option: value})
    except ConfigError as e:
        message = str(e)
        assert message.startswith(f"{algo.name} option {option} must be "), message
        assert "\n" not in message
    else:
        raise AssertionError(f"{algo.name} took {option}={value!r}")


IDS = [f"{a.name}-{a.action_kind}" for a in ALGORITHMS]


@pytest.mark.parametrize("algo", ALGORITHMS, ids=IDS)
def test_values_in_their_domains_are_the_configs(algo):
    settings(max_examples=FAST, **PROFILE)(given(every_option_valid(algo))(
        lambda pairs: check_valid(algo, pairs)))()


@pytest.mark.parametrize("algo", ALGORITHMS, ids=IDS)
def test_a_value_outside_its_domain_is_a_config_error_naming_the_option(algo):
    settings(max_examples=FAST, **PROFILE)(given(every_option_valid(algo), one_option_invalid(algo))(
        lambda pairs, bad: check_invalid(algo, pairs, bad)))()


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGORITHMS, ids=IDS)
def test_domains_at_length(algo):
    settings(max_examples=SLOW, **PROFILE)(given(every_option_valid(algo))(
        lambda pairs: check_valid(algo, pairs)))()
    settings(max_examples=SLOW, **PROFILE)(given(every_option_valid(algo), one_option_invalid(algo))(
        lambda pairs, bad: check_invalid(algo, pairs, bad)))()
