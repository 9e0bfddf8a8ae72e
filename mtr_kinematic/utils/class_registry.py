"""Name -> class registries in MTR's style (a plain ``dict`` looked up by ``config.NAME``).

Upstream MTR keeps its registries as module-level ``__all__`` dicts; :class:`Registry` is a ``dict``
subclass so it can stand in for one, but it rejects a second, different class under a name that is
already taken, and its lookup error lists the names that are registered.
"""

from __future__ import annotations

from typing import Any, Callable, TypeVar

T = TypeVar("T")


class Registry(dict):
    """A ``dict`` from names to classes that refuses duplicate names.

    Args:
        kind: what is registered (``"motion decoder"``), used in error messages.
    """

    def __init__(self, kind: str, initial: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.kind = kind
        for name, obj in (initial or {}).items():
            self.register(obj, name)

    def register(self, obj: T, name: str | None = None) -> T:
        """Add ``obj`` under ``name`` (default ``obj.__name__``) and return it.

        Registering the very same object twice is a no-op (idempotent imports); a different object
        under a taken name raises ``KeyError``.
        """
        key = name or obj.__name__
        if key in self and self[key] is not obj:
            raise KeyError(
                f"{self.kind} registry: the name {key!r} is already registered to "
                f"{self[key]!r}; choose another NAME or unregister the old one first"
            )
        dict.__setitem__(self, key, obj)
        return obj

    def __setitem__(self, key: str, obj: Any) -> None:
        self.register(obj, key)

    def decorator(self, name: str | None = None) -> Callable[[T], T]:
        """``@registry.decorator()`` registers a class under its own name (or ``name``)."""

        def wrap(obj: T) -> T:
            return self.register(obj, name)

        return wrap

    def get_checked(self, name: str, field: str = "NAME") -> Any:
        """Return the entry for ``name`` or raise a ``KeyError`` that lists the allowed names."""
        if name not in self:
            raise KeyError(f"unknown {self.kind} {field}={name!r}; allowed values: {sorted(self)}")
        return self[name]
