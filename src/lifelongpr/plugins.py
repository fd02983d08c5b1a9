"""Backbones and methods from other packages: ``register_model`` / ``register_strategy`` and the
entry-point groups ``lifelongpr.models`` and ``lifelongpr.strategies``.

A package installed beside lifelongpr declares in its ``pyproject.toml``::

    [project.entry-points."lifelongpr.strategies"]
    l2ft = "my_package.l2ft"                  # a module whose import registers (decorators), or
    # l2ft = "my_package.l2ft:L2FineTune"     # a class, registered under the entry point's name

and ``lifelongpr run --method l2ft`` finds it. Entry points are read the first time a name is
looked up that the package does not ship (or when all names are listed), so ``import lifelongpr``
and runs of the built-in methods never import a plugin.

A plugin that fails to import, registers something that is not a backbone / strategy, or takes a
name that is already taken raises :class:`~lifelongpr.errors.PluginError`, one line naming the
distribution it came from.
"""

from __future__ import annotations

from importlib import metadata
from typing import Callable, TypeVar

from .errors import PluginError

MODEL_GROUP = "lifelongpr.models"
STRATEGY_GROUP = "lifelongpr.strategies"
_GROUPS = {"model": MODEL_GROUP, "strategy": STRATEGY_GROUP}

T = TypeVar("T", bound=type)

# kind -> {name: (class, where it came from)}
_registered: dict[str, dict[str, tuple[type, str]]] = {"model": {}, "strategy": {}}
_loaded_groups: set[str] = set()
# the distribution whose entry point is being loaded (named by registrations made meanwhile)
_loading_from: str | None = None


def _origin() -> str:
    if _loading_from is not None:
        return f"distribution {_loading_from!r}"
    return "the running program"


# kind -> the names lifelongpr ships: each registry declares its own when it is imported
# (lifelongpr.models.registry, lifelongpr.strategies), so this module imports neither of them
_shipped: dict[str, tuple[str, ...]] = {"model": (), "strategy": ()}


def declare_shipped(kind: str, names) -> None:
    """Called by a registry of ``kind`` at import: names a plugin may not take."""
    _shipped[kind] = tuple(names)


def _builtin_names(kind: str) -> tuple[str, ...]:
    _base_class(kind)  # imports the kind's package, and with it the registry that declares them
    return _shipped[kind]


def _base_class(kind: str) -> type:
    if kind == "model":
        from .models.base import Backbone

        return Backbone
    from .strategies.base import Strategy

    return Strategy


def _register(kind: str, name: str, cls) -> None:
    base = _base_class(kind)
    what = "backbone" if kind == "model" else "strategy"
    if not isinstance(name, str) or not name or name != name.strip():
        raise PluginError(f"{_origin()}: register_{kind}({name!r}): the name must be a non-empty string")
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise PluginError(f"{_origin()}: register_{kind}({name!r}) decorates "
                          f"{getattr(cls, '__name__', cls)!r}, which is not a {base.__module__}."
                          f"{base.__name__} subclass")
    if name in _builtin_names(kind):
        raise PluginError(f"{_origin()}: registers {what} {name!r}, a name lifelongpr ships")
    held = _registered[kind].get(name)
    if held is not None:
        if held[0] is cls:  # the same class seen twice (decorator and entry point): nothing new
            return
        raise PluginError(f"{_origin()}: registers {what} {name!r}, already registered by {held[1]}")
    own = getattr(cls, "name", "")
    if own not in ("", "base", name):
        raise PluginError(f"{_origin()}: {cls.__name__}.name is {own!r} but it registers as {name!r}")
    cls.name = name
    _registered[kind][name] = (cls, _origin())


def register_model(name: str) -> Callable[[T], T]:
    """Class decorator: make a :class:`~lifelongpr.models.base.Backbone` subclass available as
    ``create_model(name)`` and ``--backbone name``."""
    def decorate(cls: T) -> T:
        _register("model", name, cls)
        return cls
    return decorate


def register_strategy(name: str) -> Callable[[T], T]:
    """Class decorator: make a :class:`~lifelongpr.strategies.base.Strategy` subclass available as
    ``--method name`` (its settings come from ``--config`` / ``--set method.<key>=...``)."""
    def decorate(cls: T) -> T:
        _register("strategy", name, cls)
        return cls
    return decorate


def _distribution_name(entry_point) -> str:
    dist = getattr(entry_point, "dist", None)
    return getattr(dist, "name", None) or f"<unknown distribution of {entry_point.value}>"


def load_entry_points(kind: str) -> None:
    """Import every entry point of ``kind``'s group once per process."""
    global _loading_from
    group = _GROUPS[kind]
    if group in _loaded_groups:
        return
    _loaded_groups.add(group)
    for entry_point in metadata.entry_points(group=group):
        dist = _distribution_name(entry_point)
        _loading_from = dist
        try:
            try:
                loaded = entry_point.load()
            except PluginError:
                raise
            except Exception as exc:  # a broken plugin must name itself, whatever it raised
                detail = " ".join(str(exc).split()) or type(exc).__name__
                raise PluginError(f"distribution {dist!r}: entry point {group} {entry_point.name} = "
                                  f"{entry_point.value} failed to import: {detail}") from exc
            if isinstance(loaded, type):
                _register(kind, entry_point.name, loaded)
        finally:
            _loading_from = None


def registered(kind: str, name: str) -> type | None:
    """The class registered as ``name`` (entry points are read first), or None."""
    if name not in _registered[kind]:
        load_entry_points(kind)
    held = _registered[kind].get(name)
    return None if held is None else held[0]


def registered_names(kind: str) -> list[str]:
    """Names registered by plugins (and by the running program), entry points read first."""
    load_entry_points(kind)
    return sorted(_registered[kind])


def forget_plugins() -> None:
    """Drop every registration and read the entry points again on the next lookup (tests)."""
    for table in _registered.values():
        table.clear()
    _loaded_groups.clear()
