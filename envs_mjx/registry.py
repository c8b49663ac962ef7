"""The environment registry: `register(name, factory, config)`, `make(name, **overrides)`.

Task modules register their environments when imported (`envs_mjx/__init__.py` imports them):

    register("point_reach", PointReach, PointReachConfig())
    env = make("point_reach", success_radius=0.05)   # a field override of the default config

`ALL_TASKS` is a live, ordered view of the registered names, so a test over every environment
sees tasks registered after it was imported.
"""

import dataclasses
import difflib
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from envs_mjx.env import Env


class UnknownEnvError(KeyError):
    """An environment name (or config field) that is not registered; the message suggests the
    closest. Same shape as `vla3d_jax.configs.UnknownConfigError`."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


@dataclasses.dataclass(frozen=True)
class _Entry:
    factory: Callable[..., Env]  # factory(config) with a config, else factory(**overrides)
    config: Any  # the default frozen dataclass config, or None


_REGISTRY: dict[str, _Entry] = {}


def register(name: str, factory: Callable[..., Env], config: Any = None) -> None:
    """Register `factory` under `name`.

    With `config` (a frozen dataclass instance), `make(name, **overrides)` calls
    `factory(dataclasses.replace(config, **overrides))`; without, `factory(**overrides)`.
    """
    if name in _REGISTRY:
        raise ValueError(f"environment {name!r} is already registered")
    if config is not None:
        frozen = dataclasses.is_dataclass(config) and config.__dataclass_params__.frozen
        if isinstance(config, type) or not frozen:
            raise TypeError(f"environment {name!r}: config must be a frozen dataclass instance")
    _REGISTRY[name] = _Entry(factory, config)


def _closest(name: str, choices: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, choices, n=3, cutoff=0.4)
    return f" Did you mean {' or '.join(map(repr, close))}?" if close else ""


def make(name: str, **overrides: Any) -> Env:
    """A new environment registered as `name`, with config fields overridden by `overrides`."""
    if name not in _REGISTRY:
        names = list(_REGISTRY)
        raise UnknownEnvError(
            f"unknown environment {name!r}.{_closest(name, names)} "
            f"Registered: {', '.join(names) or 'none'}."
        )
    entry = _REGISTRY[name]
    if entry.config is None:
        return entry.factory(**overrides)
    fields = [f.name for f in dataclasses.fields(entry.config) if f.init]
    for key in overrides:
        if key not in fields:
            raise UnknownEnvError(
                f"environment {name!r} ({type(entry.config).__name__}) has no config field "
                f"{key!r}.{_closest(key, fields)} Fields: {', '.join(fields)}."
            )
    return entry.factory(dataclasses.replace(entry.config, **overrides))


def default_config(name: str) -> Any:
    """The default config registered with `name` (None for a factory without one)."""
    if name not in _REGISTRY:
        make(name)  # raises with the suggestion
    return _REGISTRY[name].config


class _Names(Sequence[str]):
    """Registered names in registration order, read at each use (a live view)."""

    def __getitem__(self, index):  # type: ignore[override]
        return tuple(_REGISTRY)[index]

    def __len__(self) -> int:
        return len(_REGISTRY)

    def __iter__(self) -> Iterator[str]:
        return iter(tuple(_REGISTRY))

    def __contains__(self, name: object) -> bool:
        return name in _REGISTRY

    def __repr__(self) -> str:
        return f"ALL_TASKS{tuple(_REGISTRY)!r}"


ALL_TASKS: Sequence[str] = _Names()
