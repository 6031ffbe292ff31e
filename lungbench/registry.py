"""The method registry: built-in methods (one module each in ``lungbench.methods``) and
third-party ones registered under the ``lungbench.methods`` entry-point group::

    [project.entry-points."lungbench.methods"]
    my_method = "my_package.my_module:MyMethod"
"""
from __future__ import annotations

import importlib
import pkgutil
from importlib.metadata import entry_points

from .errors import UserError, unknown_name
from .method import Method

_METHODS: dict[str, type[Method]] = {}
_LOADED = False


def register(cls: type[Method]) -> type[Method]:
    """Class decorator: make ``cls`` available by ``cls.name``."""
    if not cls.name:
        raise ValueError(f"{cls.__name__} needs a non-empty `name` to be registered")
    _METHODS[cls.name] = cls
    return cls


def _load() -> None:
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    from . import methods as builtin

    for info in pkgutil.iter_modules(builtin.__path__):
        if not info.name.startswith("_"):
            importlib.import_module(f"{builtin.__name__}.{info.name}")
    for ep in entry_points(group="lungbench.methods"):
        try:
            cls = ep.load()
        except Exception as exc:  # a broken plugin must not take the built-ins down
            raise UserError(f"could not load plugin method {ep.name!r} ({ep.value}): {exc}") from exc
        if not (isinstance(cls, type) and issubclass(cls, Method)):
            raise UserError(f"plugin {ep.name!r} ({ep.value}) is not a lungbench Method subclass")
        if not cls.name:
            cls.name = ep.name
        _METHODS.setdefault(cls.name, cls)


def available() -> dict[str, type[Method]]:
    """All registered methods by name."""
    _load()
    return dict(sorted(_METHODS.items()))


def get(name: str) -> type[Method]:
    """The method class called ``name``; an unknown name lists the valid ones."""
    methods = available()
    if name not in methods:
        raise unknown_name("method", name, methods)
    return methods[name]


def create(name: str, **params) -> Method:
    return get(name)(**params)
