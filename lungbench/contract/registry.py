"""The method registry: built-in methods (one module each in ``lungbench.methods``, i.e. the
repository's ``methods/`` folder) and third-party ones registered under the
``lungbench.methods`` entry-point group::

    [project.entry-points."lungbench.methods"]
    my_method = "my_package.my_module:MyMethod"
"""
from __future__ import annotations

from lungbench.contract.method import Method
from lungbench.core.errors import UserError
from lungbench.core.registry import Registry


def _check_plugin(name: str, cls) -> type[Method]:
    if not (isinstance(cls, type) and issubclass(cls, Method)):
        raise UserError(f"plugin {name!r} is not a lungbench Method subclass")
    if not cls.name:
        cls.name = name
    return cls


METHODS: Registry[type[Method]] = Registry("method", package="lungbench.methods", group="lungbench.methods",
                                           check=_check_plugin)


def register(cls: type[Method]) -> type[Method]:
    """Class decorator: make ``cls`` available by ``cls.name``."""
    return METHODS.register(cls.name, cls)


def available() -> dict[str, type[Method]]:
    """All registered methods by name."""
    return METHODS.available()


def get(name: str) -> type[Method]:
    """The method class called ``name``; an unknown name lists the valid ones."""
    return METHODS.get(name)


def create(name: str, **params) -> Method:
    return get(name)(**params)
