"""Name -> intrinsic-reward factory. A new method is one file plus one ``@register`` line.

Every module in this package is imported on first use, so a file that calls
``register`` at import time is found without editing any list.

A method may have aliases (``register(..., aliases=(...))``): other names for the same entry,
accepted everywhere a name is (``make``, ``check_name``, a config's ``method``) but not listed by
``names()``. The no-bonus method is ``ppo`` (plain PPO online) with the alias ``sac+bc`` (plain
SAC+BC: what an offline suite calls it; ``ppo`` keeps working there too).
"""

from __future__ import annotations

import difflib
import importlib
import pkgutil
from collections.abc import Callable
from typing import Any

from cvm_bench.agents.intrinsic.base import IntrinsicReward
from cvm_bench.agents.types import EnvSpec

_REGISTRY: dict[str, tuple[Callable[..., IntrinsicReward], dict[str, Any], str]] = {}
_ALIASES: dict[str, str] = {}  # alias -> registered name
_LOADED = False
NO_BONUS = "ppo"
"""The registered name of the zero bonus (the plain learner); its aliases mean the same."""


def register(name: str, description: str = "", aliases: tuple[str, ...] = (), **defaults: Any):
    """Class decorator: ``@register("cvm", beta=0.01)`` registers ``cls(spec, **defaults, **cfg)``.

    Stack several decorators to register variants (ablations) of one class. ``aliases``: other
    names of this entry (not listed by ``names()``).
    """

    def deco(cls):
        if name in _REGISTRY and _REGISTRY[name][0] is not cls:
            raise ValueError(f"intrinsic reward {name!r} registered twice")
        for alias in aliases:
            if _ALIASES.get(alias, name) != name or alias in _REGISTRY:
                raise ValueError(f"intrinsic reward alias {alias!r} registered twice")
            _ALIASES[alias] = name
        _REGISTRY[name] = (cls, dict(defaults), description or (cls.__doc__ or "").strip().split("\n")[0])
        return cls

    return deco


def _load_all() -> None:
    global _LOADED
    if _LOADED:
        return
    import cvm_bench.agents.intrinsic as pkg

    for info in pkgutil.iter_modules(pkg.__path__):
        if info.name not in {"base", "registry", "normalize", "mixture", "covariance", "encoders"}:
            importlib.import_module(f"{pkg.__name__}.{info.name}")
    _LOADED = True


def names(aliases: bool = False) -> list[str]:
    """All registered method names, sorted (``aliases``: and every alias)."""
    _load_all()
    return sorted([*_REGISTRY, *(_ALIASES if aliases else ())])


def canonical(name: str) -> str:
    """The registered name of ``name`` (itself, or what the alias names); ValueError when unknown."""
    check_name(name)
    return _ALIASES.get(name, name)


def method_class(name: str) -> type:
    """The class registered under ``name`` (for signature checks, without building it)."""
    return _REGISTRY[canonical(name)][0]


def describe(name: str) -> dict[str, Any]:
    """The defaults and one-line description of a registered method (or alias)."""
    _, defaults, desc = _REGISTRY[canonical(name)]
    return {"name": name, "description": desc, "defaults": dict(defaults)}


def check_name(name: str) -> None:
    """Raise ValueError naming the valid methods and the closest one when ``name`` is unknown."""
    _load_all()
    if name not in _REGISTRY and name not in _ALIASES:
        valid = names(aliases=True)
        close = difflib.get_close_matches(name, valid, n=1)
        if name.lower() in {"none", "plain", "plain-ppo"}:
            close = ["ppo"]  # plain PPO has one name
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown method {name!r}.{hint} Valid names: {', '.join(valid)}")


DOMAINS = ("navigation", "manipulation")


def check_spec(spec: Any) -> None:
    """ValueError naming what is wrong unless ``spec`` is an EnvSpec with non-empty spaces."""
    if not isinstance(spec, EnvSpec):
        raise ValueError(f"spec must be a cvm_bench.agents.types.EnvSpec, got {type(spec).__name__}: {spec!r:.200}")
    if not spec.obs_shapes:
        raise ValueError("spec.obs_shapes is empty: the observation space has no key (valid keys: state, rgb, depth)")
    for key, shape in spec.obs_shapes.items():
        if len(shape) == 0 or any(int(s) < 1 for s in shape):
            raise ValueError(f"spec.obs_shapes[{key!r}] = {tuple(shape)} is an empty observation space")
    if spec.num_actions is not None:
        if int(spec.num_actions) < 1:
            raise ValueError(f"spec.num_actions = {spec.num_actions} is an empty discrete action space (need >= 1)")
    elif any(int(s) < 1 for s in spec.action_shape):
        raise ValueError(f"spec.action_shape = {tuple(spec.action_shape)} is an empty continuous action space")
    if int(spec.num_envs) < 1:
        raise ValueError(f"spec.num_envs must be >= 1, got {spec.num_envs}")
    if spec.domain not in DOMAINS:
        raise ValueError(f"spec.domain must be one of {DOMAINS}, got {spec.domain!r}")


def make(name: str, spec: EnvSpec, **cfg: Any) -> IntrinsicReward:
    """Build method ``name`` for the env batch ``spec``; ``cfg`` overrides the registered defaults.

    Raises ValueError for an unknown name (naming the valid ones) and for a ``spec`` that is
    not an :class:`EnvSpec` or has an empty observation or action space (``check_spec``).
    """
    check_spec(spec)
    cls, defaults, _ = _REGISTRY[canonical(name)]
    module = cls(spec, **{**defaults, **cfg})
    module.name = name
    return module
