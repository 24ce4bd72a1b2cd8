"""One typed registry per axis: config class -> builder."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    def __init__(self, axis: str) -> None:
        self.axis = axis
        self._builders: dict[type, Callable[..., T]] = {}

    def register(self, config_type: type, builder: Callable[..., T]) -> None:
        self._builders[config_type] = builder

    def build(self, cfg: Any, *args: Any, **kwargs: Any) -> T:
        builder = self._builders.get(type(cfg))
        if builder is None:
            known = ", ".join(sorted(c.__name__ for c in self._builders))
            raise TypeError(f"no {self.axis} registered for {type(cfg).__name__} (known: {known})")
        return builder(cfg, *args, **kwargs)

    def config_types(self) -> list[type]:
        return list(self._builders)
