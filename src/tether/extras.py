"""The optional extras (pip install 'tether[NAME]'): every use of one imports it through
`require`, so the core imports none of them and a missing one is one line naming the extra to
install, never a traceback."""

from __future__ import annotations

import importlib
from types import ModuleType

from tether.errors import ConfigError

# the extras in pyproject.toml and the modules each provides, for messages and tests
EXTRAS = {
    "mujoco": ("mujoco",),
    "sql": ("psycopg",),
    "minari": ("minari", "h5py"),
    "d4rl": ("h5py",),
    "onnx": ("onnx", "onnxruntime"),
    "ray": ("ray",),
}


def require(module: str, *, extra: str, feature: str) -> ModuleType:
    """`module`, imported now; ConfigError "FEATURE needs the EXTRA extra: pip install ..." if
    it is not installed."""
    assert module.split(".")[0] in EXTRAS[extra], (module, extra)
    try:
        return importlib.import_module(module)
    except ImportError as e:
        install = f"pip install 'tether[{extra}]'"
        missing = getattr(e, "name", None)
        if missing is not None and module.split(".")[0] == missing.split(".")[0]:
            raise ConfigError(f"{feature} needs the {extra} extra: {install}") from None
        # installed, but one of its own dependencies is not: say so rather than "install it"
        detail = " ".join(str(e).split())
        raise ConfigError(f"{feature} needs the {extra} extra, and importing {module} failed "
                          f"({detail}): {install}") from None


def installed(extra: str) -> bool:
    """Whether every module of `extra` can be imported (found, not imported)."""
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in EXTRAS[extra])


def require_env(env_id: str) -> None:
    """Before making a gymnasium environment: the MuJoCo ones need the mujoco extra."""
    import gymnasium as gym

    try:
        entry_point = str(gym.spec(env_id).entry_point)
    except gym.error.Error:
        return  # an unknown id: gym.make names it
    if entry_point.startswith("gymnasium.envs.mujoco"):
        require("mujoco", extra="mujoco", feature=f"the {env_id} environment (MuJoCo)")
