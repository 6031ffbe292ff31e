"""Configuration files: TOML, validated on load. Unknown keys are errors listing the valid ones."""
from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

from lungbench.core.errors import ConfigError


def read_toml(path) -> dict:
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{path}: no such config file")
    try:
        with open(p, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def builtin_config(name: str) -> dict:
    """The shipped ``configs/<name>.toml``."""
    ref = resources.files("lungbench.configs") / f"{name}.toml"
    if not ref.is_file():
        raise ConfigError(f"no built-in config {name!r}")
    with ref.open("rb") as fh:
        return tomllib.load(fh)


def check_keys(table: dict, valid, where: str) -> None:
    unknown = set(table) - set(valid)
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(sorted(unknown))}; valid keys: {', '.join(sorted(valid))}"
        )


def validated(table: dict, defaults: dict, where: str, smoke: bool = False) -> dict:
    """``defaults`` updated by ``table`` (and by its ``[smoke]`` table when ``smoke``).

    Every key must be one of ``defaults``; a value must have the default's type (ints are
    accepted for floats, and lists for lists).
    """
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: must be a table of keys, got {type(table).__name__}")
    check_keys(table, set(defaults) | {"smoke"}, where)
    smoke_table = table.get("smoke", {})
    if not isinstance(smoke_table, dict):
        raise ConfigError(f"{where}: [smoke] must be a table of keys, got {type(smoke_table).__name__} {smoke_table!r}")
    check_keys(smoke_table, defaults, f"{where} [smoke]")
    merged = dict(defaults)
    for source in (table, smoke_table if smoke else {}):
        for key, value in source.items():
            if key == "smoke":
                continue
            default = defaults[key]
            ok = isinstance(value, type(default)) or (isinstance(default, float) and isinstance(value, int))
            if default is not None and not ok:
                raise ConfigError(
                    f"{where}: {key} must be {type(default).__name__}, got {type(value).__name__} {value!r}"
                )
            _check_items(value, default, f"{where}: {key}")
            merged[key] = value
    return merged


def _check_items(value, default, where: str) -> None:
    """A list whose default holds items of one plain type (ints, floats, strings) must hold that
    type too (ints are accepted for floats): ``sizes = [255, "4k"]`` is refused on load."""
    if not (isinstance(value, list) and isinstance(default, list) and default):
        return
    kinds = {type(item) for item in default}
    if len(kinds) != 1 or (kind := kinds.pop()) not in (int, float, str):
        return
    for item in value:
        ok = isinstance(item, kind) and not isinstance(item, bool) or (kind is float and type(item) is int)
        if not ok:
            raise ConfigError(f"{where} must be a list of {kind.__name__}s, got {type(item).__name__} {item!r} in {value!r}")


def parse_value(text: str):
    """A ``--set`` value: TOML (``3``, ``1e-3``, ``true``, ``"a"``, ``[1, 2]``, ``{ name = "sine" }``),
    else the text itself as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def user_tables(config_path=None, sets=()) -> dict:
    """The user's config: ``{experiment: {key: value}}`` from a TOML file of ``[experiment]``
    tables (``--config``), then each ``experiment.key=value`` of ``sets`` (``--set``) on top.
    Key names are checked later, against each experiment's own keys."""
    tables: dict = {}
    if config_path:
        data = read_toml(config_path)
        for name, table in data.items():
            if not isinstance(table, dict):
                raise ConfigError(f"{config_path}: {name} = {table!r} is not under an experiment; write the keys "
                                  f"in a table named after the experiment, e.g. [stiffness] then mesh = \"phantom:255\"")
            tables[name] = dict(table)
    for item in sets or ():
        target, sep, value = item.partition("=")
        name, dot, key = target.strip().partition(".")
        if not sep or not dot or not name or not key:
            raise ConfigError(f"--set expects experiment.key=value (e.g. stiffness.mesh=phantom:255), got {item!r}")
        tables.setdefault(name, {})[key.strip()] = parse_value(value.strip())
    return tables
