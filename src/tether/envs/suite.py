"""Benchmark datasets generated here from their names (CartPole-v1 and Acrobot-v1 at five levels),
bit-identical on every run, and cached as Parquet so each is generated once.

Every seed (environment resets and the policy's Generator) is derived from the dataset's name, and
the registry records what a generation produces (steps, episodes, behaviour return, SHA-256), so
`tether dataset list` needs no generation and a cached file can be checked against its name.
tether.load(NAME) reaches `load_named` through tether.data.registry, where the package face plugs it in.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from tether.data.dataset import Dataset, fingerprint, load_file
from tether.data.registry import close_names
from tether.envs.behavior import EpsilonGreedy, Expert, acrobot_expert, cartpole_expert
from tether.envs.collect import rollouts, seed_of
from tether.errors import DatasetError

log = logging.getLogger(__name__)

GAMMA = 0.99
STEPS = 100_000  # per set: whole episodes until the step count reaches it
REFERENCE_EPISODES = 100  # episodes behind each reference return
LEVELS = ("random", "medium", "expert", "mixed", "narrow")
EXPERT_EPSILON = 0.05  # every action still appears now and then
NARROW_EPSILON = 0.005  # the low-coverage set: non-expert actions are rare
MIXED_PARTS = ("random", "medium", "expert")  # a third of the steps each


@dataclass(frozen=True)
class Env:
    key: str  # the name's prefix
    env_id: str
    n_actions: int
    expert: Expert
    expert_rule: str  # how the expert decides, for descriptions
    medium_epsilon: float  # tuned so the medium return is about halfway from random to expert
    # mean return over REFERENCE_EPISODES of uniform actions and of the pure expert (ε = 0), from
    # env seeds derived from "<key>-reference-v0"; normalized scores are 100·(R − random)/(expert − random)
    random_return: float
    expert_return: float

    def policy(self, epsilon: float) -> EpsilonGreedy:
        return EpsilonGreedy(self.expert, self.n_actions, epsilon)

    def epsilon(self, level: str) -> float:
        return {"random": 1.0, "medium": self.medium_epsilon, "expert": EXPERT_EPSILON,
                "narrow": NARROW_EPSILON}[level]

    def normalized_score(self, returns):
        """100 for the expert's reference return, 0 for uniform random actions'."""
        return 100.0 * (np.asarray(returns) - self.random_return) / (
            self.expert_return - self.random_return)

    # -------------------------------------------------------------- what a family provides

    levels = LEVELS

    def generate(self, name: str, level: str, steps: int | None, seed_of) -> Dataset:
        target = STEPS if steps is None else steps
        if level == "mixed":
            # each part has its own label, so its env seeds differ from every other part's and set's
            share = math.ceil(target / len(MIXED_PARTS))
            parts = [rollouts(self.env_id, self.policy(self.epsilon(lv)), steps=share,
                              seed=seed_of(f"{name}/{lv}"), label=f"generating {name} ({lv} part)")
                     for lv in MIXED_PARTS]
            return Dataset.concatenate(parts, origin=name)
        return rollouts(self.env_id, self.policy(self.epsilon(level)), steps=target, seed=seed_of(name),
                        label=f"generating {name}")

    def describe_level(self, level: str) -> str:
        if level == "mixed":
            return (f"the union of {', '.join(MIXED_PARTS)} episodes, a third of the steps each "
                    f"(ε = 1, {self.medium_epsilon}, {EXPERT_EPSILON}; behavior_probs are those of "
                    f"the policy that logged each episode)")
        if level == "random":
            return "uniformly random actions (ε = 1)"
        why = {"medium": ", chosen so the return is about halfway from random to expert",
               "expert": "", "narrow": ": low coverage, the other actions are rare"}[level]
        return (f"the scripted expert ({self.expert_rule}) with probability 1 − ε, else a uniformly "
                f"random action, ε = {self.epsilon(level)}{why}")

    def behaviour_label(self, level: str) -> str:
        levels = MIXED_PARTS if level == "mixed" else (level,)
        return "ε " + " / ".join(f"{self.epsilon(lv):g}" for lv in levels)

    def extra_metadata(self, level: str) -> dict:
        meta = {"epsilon": None if level == "mixed" else self.epsilon(level)}
        if level == "mixed":
            meta["parts"] = [{"level": lv, "epsilon": self.epsilon(lv)} for lv in MIXED_PARTS]
        return meta


ENVS = {
    "cartpole": Env("cartpole", "CartPole-v1", 2, cartpole_expert,
                    "push the cart towards the pole's fall, θ + 0.5·θ̇ > 0",
                    medium_epsilon=0.37, random_return=23.8, expert_return=500.0),
    "acrobot": Env("acrobot", "Acrobot-v1", 3, acrobot_expert,
                   "energy pumping, torque sign of θ̇2 − 0.3·θ̇1",
                   medium_epsilon=0.77, random_return=-495.33, expert_return=-82.68),
}


@dataclass(frozen=True)
class Entry:
    """One named dataset and what its generation produced (checked by tests/test_suite.py)."""

    name: str
    env: Env
    level: str
    steps: int
    episodes: int
    return_mean: float  # undiscounted behaviour return over the set's episodes
    return_std: float
    digest: str  # tether.data.dataset.fingerprint of the generated set
    probs_digest: str  # SHA-256 of its behavior_probs (the fingerprint leaves them out)

    @property
    def epsilon(self) -> float | None:
        """ε of an ε-greedy behaviour policy; None for mixed (its parts each have their own) and
        for the continuous sets (their behaviour is SAC's own sampling)."""
        return self.env.extra_metadata(self.level).get("epsilon")

    @property
    def description(self) -> str:
        return describe(self.name, self.steps, self.episodes, self.return_mean, self.return_std)

    def metadata(self) -> dict:
        return _metadata(self.name, self.return_mean, self.return_std, self.episodes,
                         self.steps)


# Filled from a real generation (benchmarks/suite.py prints these rows); tests compare them with
# a fresh one: name -> steps, episodes, return mean, return std, fingerprint, behavior_probs SHA-256
_RECORDED: dict[str, tuple[int, int, float, float, str, str]] = {
    "cartpole-random-v0": (100006, 4542, 22.01805372082783, 11.590629610115796,
        "88965b8907ed0ab3b64616badd5490a82e5a39789b7c3e472c6be5cdba118b4b",
        "9caf7e981f163ed48d4946de2df402a74a821808c6f181f0dbe84320f51d4e26"),
    "cartpole-medium-v0": (100225, 401, 249.93765586034914, 127.63554177688742,
        "22aed5968fa150cbf0316bf86aff367a66c127236f431fca247b6b2695a1971b",
        "b875e38949f21b2175102919a9f37951868efc017e2774a87cdbc94f32a471b4"),
    "cartpole-expert-v0": (100056, 203, 492.88669950738915, 30.11524613377552,
        "d4d09a3bb463766e57b6e99d70bae415fa0e4ec7244ce8813ff21ec9fb8941bf",
        "f164bd5031470363ce5bc4b2825dc8dcfd4a117a00d6bd02484614cce4bcac1b"),
    "cartpole-mixed-v0": (100322, 1705, 58.83988269794722, 115.57034720999343,
        "1e0beb41e3a195b7714c9ac8adc6f0a6d352f30f3d1e7ef0884da098d76026b5",
        "579cbaace860aecd8d8ea80873da007f806814bad86cde2023b835c878281cf1"),
    "cartpole-narrow-v0": (100000, 200, 500.0, 0.0,
        "329a0300bbd0e4d29d77cf53a57b91cc2200d9a12a911b0f7e850133f918109c",
        "9d56946283f75e2f856cfaaf0f85e15efed56505aaac329b44d0528f94a49431"),
    "acrobot-random-v0": (100266, 201, -498.81592039800995, 11.494361380949032,
        "90696da50bf3329309b2e6dda1bc588812a1281f51123dd8731d8f43e00f9a2c",
        "2f435b22437a4364555de2ecb9ea585fb4362c207e4701f788837e232d102553"),
    "acrobot-medium-v0": (100244, 354, -282.183615819209, 69.70286137671101,
        "1d972e705aaa272f4932ade8ff4d47d027a215b0736e8be86c52a69c7af89b0a",
        "d5fbe400428060df92692045e245e30f73bcad2f8ca2e209ef40c4659f316d52"),
    "acrobot-expert-v0": (100022, 1091, -90.68285976168653, 38.13724395180816,
        "91a1fcabe9783feb1b0a8be6b60d2f4a58270fbdc69edecbf406d8f5bdd52643",
        "cb28e967aef5afc94450081f6f42fbb641ae0a1f77b8d4e28e3d12ee2af18206"),
    "acrobot-mixed-v0": (100290, 548, -182.13686131386862, 146.81763313841984,
        "91878c3d1fd62e1c50eba6c45b1cf772b0c098560ca6fc43348e033293cb3740",
        "9859f91dc891210dc76b069ca7e4c87678bdbba3021538e4977a964f331e853f"),
    "acrobot-narrow-v0": (100039, 1202, -82.22712146422629, 26.7728939436269,
        "4341dc926ef4ea219380df8f7bdda518e3c4b325b585877753bfa4cd8b7c0598",
        "6237ea9ed1a95c7ed83decdae00969b5230388b0ba368cec3d75399151309f0f"),
    "pendulum-random-v0": (20000, 100, -1253.447684737267, 296.7233256582397,
        "5609dd5fe37955e03729160b725cbe08716d9269ea37c8a7320576923785600f",
        "none"),
    "pendulum-medium-v0": (20000, 100, -959.0375937256659, 159.2958073594141,
        "6ac63816d6282c27875b476c72bf0474cc2b3ee490c3df7c555ef7e87a20408d",
        "none"),
    "pendulum-medium-replay-v0": (1991, 10, -1322.5291722252964, 269.7789342593465,
        "2d3cd8f3d0df3a486623d4536a253ef2110d3e7f07469561cf71bbdc3ac91be5",
        "none"),
    "pendulum-expert-v0": (20000, 100, -154.9538604600262, 88.56251456838774,
        "f61b6592344891acff8301adfcecb74410a02b470f5a7e0deedaf593972135aa",
        "none"),
    "pendulum-medium-expert-v0": (40000, 200, -556.9957270928461, 422.1929643422352,
        "bb662534f3ae40daf07eafb3d85fc6ae4c7799e74e44a0b3a46aa5e8fe4d83f5",
        "none"),
    "halfcheetah-random-v0": (1000000, 1000, -280.3281364415338, 77.45734919210737,
        "4d6e3505f3a4255f30d87c70d5056cafb0706169af690495c4f8ac336efb95a4",
        "none"),
    "halfcheetah-medium-v0": (1000000, 1000, 1009.0045360650018, 351.27947857372453,
        "1637f9f0e424738ed9ab52a169ae146f09e22565e876ea5e84e574f3f7979a19",
        "none"),
    "halfcheetah-medium-replay-v0": (39961, 40, 52.32651883345697, 418.6009593296058,
        "2353066e94db9733c10ffdd3cf808d27da49cbbedfc4f275da75e32dae3f2fe0",
        "none"),
    "halfcheetah-expert-v0": (1000000, 1000, 4354.399724369526, 515.4411209137397,
        "30ac08c212260f662de12093d287e141f402d326541727ed73e2d512f1e11a23",
        "none"),
    "halfcheetah-medium-expert-v0": (2000000, 2000, 2681.702130217264, 1729.8715709788064,
        "67df756b6295570aaea884424268bcfab837840da143808b902e04241137edfb",
        "none"),
    "walker2d-random-v0": (1000019, 47337, 1.6290244413818995, 5.938586648885376,
        "5ec7b8143ef456a08e8c9a3384aa96593f6d9a928e5a5302b314bac20f3860d0",
        "none"),
    "walker2d-medium-v0": (1000061, 4027, 365.3247797561831, 197.68318806641724,
        "b37fd41b7e40758991bb3124856aa8effad872cf66c111ee35808457655fc4e4",
        "none"),
    "walker2d-medium-replay-v0": (19702, 299, 55.90158965118329, 125.86648360010756,
        "f9bb40f94879f232f66fb52d9bdc9599b8dc6004767e95a524db1c18a3f25dc8",
        "none"),
    "walker2d-expert-v0": (1000233, 3013, 735.9447801802608, 335.31415622976937,
        "b2de5da0415bb7fa723a931dc1fa39d875adbe9a8c1982d75bb96c538dcb1fd2",
        "none"),
    "walker2d-medium-expert-v0": (2000294, 7040, 523.9438225513175, 322.64772113982974,
        "111784b10915c6f81bc9252db350246b563dbb68a3a9de0a41478f8ff7d75021",
        "none"),
    "hopper-random-v0": (1000019, 44892, 17.572718713965926, 17.45118411211991,
        "b32001efae0521c99379979d331745211b6c4a06e8ba6004bdecf91bc7169c6c",
        "none"),
    "hopper-medium-v0": (1000013, 8673, 284.7811189054151, 8.64732192747075,
        "9f5c415c9acaad6f532d597d89e503bd3721866aa6c1e587a63a2c2c3394da50",
        "none"),
    "hopper-medium-replay-v0": (39450, 551, 147.62389134469475, 118.09137367406602,
        "834f31f1f5d265988299145f424986a21dae4b407233fc922be7c9ee3e388728",
        "none"),
    "hopper-expert-v0": (1000497, 3491, 761.6673535347138, 347.65781720070805,
        "f5f986dfd49cf575a852b78b17a88e1e577170b9333f3776ae6edb020c6e9a14",
        "none"),
    "hopper-medium-expert-v0": (2000510, 12164, 421.6448023229489, 285.0928074660687,
        "dc90d4b91a2a61464bc3111a62b0931e7ee78d6cac438ae2f045c2a381981c1b",
        "none"),
    # ICU-Sepsis (tether.envs.sepsis): returns are survival (1) or death (0)
    "icu-sepsis-v0": (186366, 20000, 0.7763, 0.4167233014843303,
        "fe1f83a5fe0f7208d982df3857bb2901b71a73995488677272f3a65c2cef533e",
        "74ad587aefdb692ac8b9238007d148081873dcfe7bd65b5875c8a3262ce1708e"),
    "icu-sepsis-small-v0": (17807, 2000, 0.778, 0.4155911452377204,
        "ee4052f0f6adab660d222494f995877119358016e777e4f05808d64e6faf971b",
        "d165b416f9c59eb4f431a425ce9883ff193791f33ca59e75b4fcbc4f5c0eb7fd"),
    "icu-sepsis-sharp-v0": (183417, 20000, 0.78055, 0.41387401162672677,
        "67bcc66a739c53b331a57d7e70093e55774274b6f494ae60b32f942999e664b7",
        "def97bc2af6bb43275b973402e76addb4c948744928e3ec07b4ec414b3e9fa51"),
}


def _entries() -> dict[str, Entry]:
    from tether.envs.continuous import CONTROL
    from tether.envs.sepsis import NAMES, SETS

    named = [(f"{key}-{level}-v0", env, level) for key, env in {**ENVS, **CONTROL}.items()
             for level in env.levels]
    named += [(name, SETS, level) for name, level in NAMES.items()]  # icu-sepsis-v0, ...
    return {name: Entry(name, env, level, *_RECORDED.get(name, (0, 0, math.nan, math.nan, "", "")))
            for name, env, level in named}


REGISTRY: dict[str, Entry] = _entries()


def names() -> list[str]:
    return list(REGISTRY)


def get(name: str) -> Entry:
    try:
        return REGISTRY[name]
    except KeyError:
        raise DatasetError(f"no dataset named {name!r}{close_names(name, REGISTRY)}") from None


# ---------------------------------------------------------------------- generation


def generate(name: str, steps: int | None = None) -> Dataset:
    """The dataset `name`, generated now. `steps` overrides the size (tests use small sets)."""
    entry = get(name)
    ds = replace(entry.env.generate(name, entry.level, steps, seed_of), origin=name)
    returns = ds.episode_returns
    return replace(ds, metadata=_metadata(name, float(returns.mean()), float(returns.std()),
                                          ds.num_episodes, ds.num_steps))


def reference_returns(key: str) -> tuple[float, float]:
    """(uniform random, pure expert) mean returns over REFERENCE_EPISODES, as Env records them."""
    env = ENVS[key]
    seed = seed_of(f"{key}-reference-v0")
    return tuple(
        float(rollouts(env.env_id, env.policy(eps), episodes=REFERENCE_EPISODES,
                       seed=seed).episode_returns.mean())
        for eps in (1.0, 0.0)
    )


def reference(env_id: str) -> tuple[float, float] | None:
    """(random, expert) reference returns of a suite environment, or None if it has none."""
    from tether.envs.continuous import CONTROL
    from tether.envs.sepsis import SETS

    for env in (*ENVS.values(), *CONTROL.values(), SETS):
        if env.env_id == env_id and np.isfinite(env.random_return) and np.isfinite(env.expert_return):
            return env.random_return, env.expert_return
    return None


def normalized_score(env_id: str, returns) -> np.ndarray | None:
    """100·(R − random)/(expert − random) with the suite's reference returns for env_id (100: the
    suite's expert, 0: uniformly random actions), or None for an environment outside the suite."""
    ref = reference(env_id)
    if ref is None:
        return None
    low, high = ref
    return 100.0 * (np.asarray(returns, np.float64) - low) / (high - low)


def describe(name: str, steps: int, episodes: int, mean: float, std: float) -> str:
    entry = get(name)
    env = entry.env
    return (f"{env.env_id} {entry.level}: {env.describe_level(entry.level)}. {steps:,} steps, "
            f"{episodes:,} episodes; behaviour return {mean:.1f} ± {std:.1f} (reference returns: "
            f"random {env.random_return}, expert {env.expert_return})")


def _metadata(name: str, mean: float, std: float, episodes: int, steps: int) -> dict:
    entry = get(name)
    env = entry.env
    meta = {
        "source": "tether.envs.suite",
        "name": name,
        "env_id": env.env_id,
        "gamma": GAMMA,
        "level": entry.level,
        **env.extra_metadata(entry.level),  # ICU-Sepsis's replaces gamma (1: the paper's)
        "behavior_return": {"mean": mean, "std": std, "episodes": episodes},
        "reference_returns": {"random": env.random_return, "expert": env.expert_return},
        "description": describe(name, steps, episodes, mean, std),
    }
    return meta


def probs_digest(ds: Dataset) -> str:
    """SHA-256 of the logged behaviour probabilities; "none" for a set that logs none (the
    continuous sets)."""
    if ds.behavior_probs is None:
        return "none"
    return hashlib.sha256(np.ascontiguousarray(ds.behavior_probs).tobytes()).hexdigest()


def digests(ds: Dataset) -> tuple[str, str]:
    """(fingerprint, behavior_probs SHA-256): what the registry records of a set."""
    return fingerprint(ds), probs_digest(ds)


# ---------------------------------------------------------------------- cache


def cache_dir() -> Path:
    """$TETHER_DATA_DIR if set, else ~/.cache/tether/datasets."""
    env = os.environ.get("TETHER_DATA_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "tether" / "datasets"


def cache_path(name: str) -> Path:
    return cache_dir() / f"{get(name).name}.parquet"


def load_named(name: str) -> Dataset:
    """The named dataset: from the cache when its digests match the registry, else generated
    and cached (atomically)."""
    entry = get(name)
    reference = (entry.digest, entry.probs_digest)
    path = cache_path(name)
    if path.is_file():
        try:
            cached = load_file(path)
        except DatasetError as e:
            reason = str(e)
        else:
            found = digests(cached)
            if found == reference:
                # metadata is not data: take the registry's, so rewording needs no regeneration
                return replace(cached, metadata=entry.metadata(), origin=name)
            local = cached.metadata.get("generated_here", {})
            if (local.get("platform") == platform_tag() and local.get("reference") == entry.digest
                    and tuple(local.get("digests", ())) == found):
                _warn_not_reference(name)  # intact, and what this platform generates
                return replace(cached, origin=name)
            reason = "its contents differ from the registry's digest"
        log.warning("tether: the cached %s (%s) is not usable: %s; regenerating it from its name "
                    "(nothing is lost)", name, path, reason)
    ds = generate(name)
    found = digests(ds)
    if found != reference:
        _warn_not_reference(name)
        ds = ds.with_metadata(generated_here={"platform": platform_tag(), "digests": list(found),
                                              "reference": entry.digest})
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        ds.save(path)
    except (OSError, DatasetError) as e:
        raise DatasetError(f"cannot cache {name} in {path.parent} ({e}); set TETHER_DATA_DIR to a "
                           f"writable folder") from None
    return ds


# The registry's digests were recorded on x86-64 Linux (glibc 2.36, a CPU with AVX2 and FMA) with
# the pinned NumPy and gymnasium. CartPole's sets measured the same with NumPy's and glibc's SIMD
# paths turned off, but Acrobot's integrate sin/cos through libm and NumPy's float32 kernels, whose
# last bit differs without FMA (and may on other libms): the physics is chaotic enough that one
# bit changes later steps. Such a platform gets its own generation, checked against itself.
_warned: set[str] = set()


def _warn_not_reference(name: str) -> None:
    if name not in _warned:
        _warned.add(name)
        log.warning("tether: %s as generated on this platform differs from the registry's "
                    "digest (floating-point rounding of the simulator or the behaviour policy differs "
                    "from the reference platform's, x86-64 Linux with FMA and AVX-512); using this "
                    "platform's generation", name)


def _cpu_features() -> dict:
    features = getattr(getattr(np, "_core", None), "_multiarray_umath", None)
    return getattr(features, "__cpu_features__", {})


def on_reference_platform() -> bool:
    """Whether this machine computes like the one that recorded the registry's digests."""
    import platform

    features = _cpu_features()
    return (sys.platform == "linux" and platform.machine() in ("x86_64", "AMD64")
            and platform.libc_ver()[0] == "glibc" and bool(features.get("FMA3"))
            and bool(features.get("AVX2")))


def on_actor_reference_platform() -> bool:
    """Whether the continuous sets a SAC actor samples (medium, expert, medium-expert) come out as
    recorded: the NumPy actor's float32 kernels (its matmuls in OpenBLAS, exp and tanh in NumPy)
    take AVX-512 paths where the CPU has it, and the registry's digests were recorded on such a
    CPU. Without AVX-512 (an AMD EPYC with AVX2 and FMA; OpenBLAS's Haswell and Zen kernels gave
    the same other digest) the last bits differ and those sets are this platform's own."""
    return on_reference_platform() and bool(_cpu_features().get("AVX512_SKX"))


def platform_tag() -> str:
    """What the simulators' floating point depends on, to tell this platform's generations."""
    import platform

    import gymnasium

    fma = ("fma" if on_reference_platform() else "other") + ("-avx512" if on_actor_reference_platform() else "")
    return (f"{sys.platform} {platform.machine()} {'-'.join(platform.libc_ver())} {fma} "
            f"numpy {np.__version__} gymnasium {gymnasium.__version__}")


def is_cached(name: str) -> bool:
    return cache_path(name).is_file()
