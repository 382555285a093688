"""params.yaml: resolve (Config defaults ← preset ← ``--set``), validate through each stage Config, load, write.

The resolved file is what every DVC stage lists under ``params``; it is written only when its text changes, so
DVC sees real changes only. The preset it came from and the ``--set`` overrides applied since are kept as
header comments (Configs forbid unknown keys, so there is no ``preset:`` key):

    # preset: smoke
    # set: train.epochs=2
"""

from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Any

import yaml

from pipeline.presets import DEFAULT_PRESET
from pipeline.registry import config_class, get_presets, sections
from stages.base import ConfigError

PARAMS_FILE = "params.yaml"

__all__ = ["PARAMS_FILE", "defaults", "parse_set", "apply_overrides", "apply_sets", "validate", "resolve_params",
           "known_structure", "merge_sets", "load_params", "dump_params", "write_params", "read_header",
           "diff_params"]


def defaults() -> dict[str, dict[str, Any]]:
    """Every section's defaults from its Config (``Config().model_dump(mode='json')``), in registry order."""
    return {section: _config_defaults(section, config_class(section)) for section in sections()}


def _config_defaults(section: str, cfg) -> dict[str, Any]:
    from pydantic import ValidationError

    try:
        return cfg().model_dump(mode="json")
    except ValidationError as exc:
        raise ConfigError(f"params section '{section}': {cfg.__name__}() has fields without defaults "
                          f"({exc.error_count()} errors); every Config field needs a default") from None


def parse_set(item: str) -> tuple[list[str], Any]:
    """``'section.key=value'`` → (['section', 'key'], value); the value is parsed with yaml.safe_load, so
    ``3``, ``0.5``, ``true``, ``[1, 2]`` and ``null`` have their types; anything else stays a string."""
    path, sep, raw = item.partition("=")
    keys = [k.strip() for k in path.strip().split(".")]
    if not sep or len(keys) < 2 or not all(keys):
        raise ConfigError(f"--set {item!r}: expected section.key=value (e.g. train.epochs=3)")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        value = raw
    return keys, value


def _set_path(params: dict, keys: list[str], value: Any, origin: str, known: dict) -> None:
    """Set ``params[k0][k1]... = value``, checking each key against ``known`` (the defaults' structure; an
    empty mapping, i.e. a free-form dict field, accepts any key below it)."""
    section = keys[0]
    if section not in known:
        raise ConfigError(f"{origin}: unknown section '{section}'; valid sections: {', '.join(known)}")
    if not isinstance(params.get(section), dict):
        params[section] = {}
    node, ref = params[section], known[section]
    for depth, key in enumerate(keys[1:], start=1):
        where = ".".join(keys[:depth])
        if ref is not None:
            if not isinstance(ref, dict):
                raise ConfigError(f"{origin}: '{where}' is not a mapping, cannot set '{'.'.join(keys)}'")
            if not ref and depth > 1:  # a free-form mapping field: any key
                ref = None
            elif key not in ref:
                raise ConfigError(f"{origin}: unknown key '{'.'.join(keys[:depth + 1])}'; valid keys in "
                                  f"'{where}': {', '.join(ref) or '(none)'}")
            else:
                ref = ref[key]
        if depth == len(keys) - 1:
            node[key] = value
        else:
            if not isinstance(node.get(key), dict):
                node[key] = {}
            node = node[key]


def known_structure() -> dict[str, dict]:
    """{section: its defaults} for checking override keys."""
    return defaults()


def _flatten(tree: dict, prefix: tuple[str, ...] = ()) -> list[tuple[list[str], Any]]:
    items = []
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            items.extend(_flatten(value, prefix + (key,)))
        else:
            items.append((list(prefix + (key,)), value))
    return items


def apply_overrides(params: dict, overrides: dict, origin: str, known: dict | None = None) -> dict:
    """Deep-merge ``{section: {key: value}}`` over a copy of ``params``; unknown sections/keys are errors."""
    out = copy.deepcopy(params)
    known = params if known is None else known
    for keys, value in _flatten(overrides):
        if len(keys) == 1:  # an empty section ({}) in a preset: nothing to override
            if keys[0] not in known:
                raise ConfigError(f"{origin}: unknown section '{keys[0]}'; valid sections: {', '.join(known)}")
            continue
        _set_path(out, keys, copy.deepcopy(value), origin, known)
    return out


def apply_sets(params: dict, sets: list[str] | tuple[str, ...], known: dict | None = None) -> dict:
    """Apply ``--set section.key=value`` items in order over a copy of ``params``."""
    out = copy.deepcopy(params)
    known = params if known is None else known
    for item in sets:
        keys, value = parse_set(item)
        _set_path(out, keys, value, f"--set {item}", known)
    return out


def validate(params: dict) -> dict[str, dict[str, Any]]:
    """Validate every section through its Config; return the normalised params (all sections, defaults filled,
    registry order). A wrong type fails with the key, the value and what is allowed."""
    if not isinstance(params, dict):
        raise ConfigError(f"params must be a mapping of sections, got {type(params).__name__}")
    valid = sections()
    unknown = [s for s in params if s not in valid]
    if unknown:
        raise ConfigError(f"unknown params section(s) {unknown}; valid sections: {', '.join(valid)}")
    out: dict[str, dict[str, Any]] = {}
    for section in valid:
        value = params.get(section) or {}
        if not isinstance(value, dict):
            raise ConfigError(f"params section '{section}' must be a mapping, got {value!r}")
        out[section] = config_class(section).from_params({section: value}).model_dump(mode="json")
    return out


def resolve_params(preset: str | None = DEFAULT_PRESET, sets: list[str] | tuple[str, ...] = ()
                   ) -> dict[str, dict[str, Any]]:
    """Config defaults ← ``PRESETS[preset]`` ← ``--set`` items, validated."""
    preset = preset or DEFAULT_PRESET
    presets = get_presets()
    if preset not in presets:
        raise ConfigError(f"unknown preset '{preset}'; presets: {', '.join(presets)}")
    known = known_structure()
    base = copy.deepcopy(known)
    params = apply_overrides(base, presets[preset], f"preset '{preset}'", known=known)
    params = apply_sets(params, sets, known=known)
    return validate(params)


# ---------------------------------------------------------------------------------------------- the file


def load_params(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: missing; create it with `pipeline init DIR` or `pipeline params --write`")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections, got {type(data).__name__}")
    return data


_HEADER = ("# params.yaml: the stage Configs' defaults <- a preset <- `--set` overrides, written by `pipeline`.\n"
           "# Edit values here or with `pipeline run --set section.key=value`; `pipeline run --preset NAME`\n"
           "# rebuilds the file from a preset. Each DVC stage tracks `base` and its own section(s);\n"
           "# none tracks `executor`, which changes where objects are computed, not what.\n")


def dump_params(params: dict, preset: str | None = None, sets: list[str] | tuple[str, ...] = ()) -> str:
    lines = [_HEADER]
    if preset:
        lines.append(f"# preset: {preset}\n")
    for item in sets:
        lines.append(f"# set: {item}\n")
    body = yaml.dump(params, Dumper=_Dumper, sort_keys=False, default_flow_style=False, allow_unicode=True,
                     width=100)
    return "".join(lines) + body


class _Dumper(yaml.SafeDumper):
    """Block-style mappings; lists of scalars on one line (``azimuth_deg: [0.0, 360.0]``)."""


def _represent_list(dumper: yaml.SafeDumper, data: list):
    flow = all(not isinstance(v, (dict, list, tuple)) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_Dumper.add_representer(list, _represent_list)
_Dumper.add_representer(tuple, _represent_list)


def write_params(path: str | Path, params: dict, preset: str | None = None,
                 sets: list[str] | tuple[str, ...] = ()) -> bool:
    """Write params.yaml if its text would change; return whether it was written."""
    from schemas.io import atomic_write_text

    path = Path(path)
    text = dump_params(params, preset, sets)
    if path.is_file() and path.read_text() == text:
        return False
    atomic_write_text(path, text)
    return True


_PRESET_RE = re.compile(r"^# preset: (\S+)\s*$", re.M)
_SET_RE = re.compile(r"^# set: (.+?)\s*$", re.M)


def read_header(path: str | Path) -> tuple[str | None, list[str]]:
    """(preset, sets) recorded in a params.yaml's header comments."""
    path = Path(path)
    if not path.is_file():
        return None, []
    text = path.read_text()
    match = _PRESET_RE.search(text)
    return (match.group(1) if match else None), _SET_RE.findall(text)


def merge_sets(previous: list[str], new: list[str] | tuple[str, ...]) -> list[str]:
    """The ``--set`` history to record: a later item for the same key replaces the earlier one."""
    out: dict[str, str] = {}
    for item in [*previous, *new]:
        out.pop(item.partition("=")[0].strip(), None)
        out[item.partition("=")[0].strip()] = item
    return list(out.values())


def diff_params(old: dict, new: dict) -> list[str]:
    """Human-readable changes between two params trees: ``train.epochs: 2 -> 3``."""
    a = {".".join(k): v for k, v in _flatten(old or {})}
    b = {".".join(k): v for k, v in _flatten(new or {})}
    changes = []
    for key in [*a, *(k for k in b if k not in a)]:
        if key not in b:
            changes.append(f"{key}: removed")
        elif key not in a:
            changes.append(f"{key}: {b[key]!r} (new)")
        elif a[key] != b[key]:
            changes.append(f"{key}: {a[key]!r} -> {b[key]!r}")
    return changes
