"""YAML configs merged over defaults in code, with errors that name the file and the key."""
import copy
import math
from pathlib import Path

import yaml


class ConfigError(ValueError):
    pass


def load_yaml(path):
    """A mapping from a YAML file; anything else is a ConfigError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"Config file {path} does not exist.")
    try:
        content = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML ({error}).") from error
    if not isinstance(content, dict):
        raise ConfigError(f"{path}: expected a mapping of config keys, got {type(content).__name__}.")
    return content


def merge(defaults, overrides, source="config", open_keys=()):
    """A deep copy of ``defaults`` with ``overrides`` merged in recursively.

    Unknown keys raise a ConfigError naming ``source`` and the dotted key, so a misspelt option
    fails loudly. Sections listed in ``open_keys`` (dotted paths) accept any keys.
    """
    return _merge(defaults, overrides or {}, source, "", set(open_keys))


def _merge(defaults, overrides, source, prefix, open_keys):
    merged = copy.deepcopy(defaults)
    for key, value in overrides.items():
        dotted = f"{prefix}{key}"
        if key not in merged and prefix.rstrip(".") not in open_keys:
            raise ConfigError(f"{source}: unknown config key '{dotted}'; expected one of: {', '.join(sorted(merged))}.")
        if isinstance(merged.get(key), dict) and isinstance(value, dict):
            merged[key] = _merge(merged[key], value, source, dotted + ".", open_keys)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def resolve_bases(path, _chain=()):
    """The YAML mapping of ``path`` with its ``base`` chain applied (``base``: a file relative to it).

    A config names at most one base; its keys override the base's recursively, so a run variant
    (an ablation, another dataset) states only what differs.
    """
    path = Path(path)
    chain = (*_chain, path.resolve())
    if path.resolve() in _chain:
        raise ConfigError(f"{_chain[0]}: its base chain loops ({' -> '.join(p.name for p in chain)}).")
    content = load_yaml(path)
    base = content.pop("base", None)
    if base is None:
        return content
    parent = resolve_bases(path.parent / base, chain)
    return deep_update(parent, content)


def deep_update(target, overrides):
    """Merge ``overrides`` into ``target`` recursively, in place, without validation; returns target."""
    for key, value in overrides.items():
        if isinstance(target.get(key), dict) and isinstance(value, dict):
            deep_update(target[key], value)
        else:
            target[key] = copy.deepcopy(value)
    return target


def load(config, defaults, open_keys=()):
    """A config (YAML path, with ``base`` inheritance, or dict) merged over ``defaults``."""
    if isinstance(config, dict):
        return merge(defaults, config, "config dict", open_keys)
    return merge(defaults, resolve_bases(config), str(config), open_keys)


ABSENT = "<absent>"


def _lookup(mapping, dotted):
    """The value at a dotted key of nested dicts, or ABSENT."""
    for key in dotted.split("."):
        if not isinstance(mapping, dict) or key not in mapping:
            return ABSENT
        mapping = mapping[key]
    return mapping


def differences(previous, current, prefix=""):
    """{dotted key: (previous value, current value)} of every leaf where two configs differ."""
    changed = {}
    for key in sorted(set(previous) | set(current), key=str):
        old, new = previous.get(key, ABSENT), current.get(key, ABSENT)
        if isinstance(old, dict) and isinstance(new, dict):
            changed.update(differences(old, new, f"{prefix}{key}."))
        elif old != new:
            changed[f"{prefix}{key}"] = (old, new)
    return changed


def check_unchanged(previous, current, source, ignore=(), defaults=None):
    """Refuse to mix a changed configuration into an existing output: a ConfigError naming ``source``
    and each changed key (dotted keys listed in ``ignore`` may differ). With ``defaults``, a key that
    ``previous`` lacks and ``current`` holds at its default is an option added to the code since, not a change."""
    changed = {k: v for k, v in differences(previous, current).items() if k not in ignore
               and not (defaults is not None and v[0] == ABSENT and _lookup(defaults, k) == v[1])}
    if changed:
        listed = "; ".join(f"{k}: {old!r} -> {new!r}" for k, (old, new) in changed.items())
        raise ConfigError(f"{source} was made with another configuration ({listed}). Give a new output folder, "
                          "or delete this one to start afresh.")


def check_number(value, key, source, integer=False, minimum=None, maximum=None, above=None):
    """Raise a ConfigError naming ``source`` and ``key`` unless ``value`` is a finite number (an int with
    ``integer``) with ``minimum <= value <= maximum`` and ``value > above`` where given."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if (not number or (integer and not isinstance(value, int)) or not math.isfinite(value)
            or (minimum is not None and value < minimum) or (maximum is not None and value > maximum)
            or (above is not None and value <= above)):
        hint = ""
        if isinstance(value, str):
            try:
                float(value)
                hint = " (YAML reads a number like 1e-4 as text: write 1.0e-4)"
            except ValueError:
                pass
        raise ConfigError(f"{source}: '{key}' must be {_expected(integer, minimum, maximum, above)}, "
                          f"got {value!r}{hint}.")


def check_prefix_factors(value, key, source):
    """Raise a ConfigError naming ``source`` and ``key`` unless ``value`` maps non-empty parameter-name prefixes to
    factors >= 0 (an lr scale)."""
    if not isinstance(value, dict) or not all(isinstance(prefix, str) and prefix for prefix in value):
        raise ConfigError(f"{source}: '{key}' must map parameter-name prefixes to factors, got {value!r}.")
    for prefix, factor in value.items():
        check_number(factor, f"{key}[{prefix!r}]", source, minimum=0)


def _expected(integer, minimum, maximum, above):
    bounds = [f">= {minimum}" if minimum is not None else None, f"> {above}" if above is not None else None,
              f"<= {maximum}" if maximum is not None else None]
    return " ".join(["an integer" if integer else "a finite number", *(b for b in bounds if b)])


def number_argument(integer=False, minimum=None, above=None, maximum=None):
    """An argparse ``type`` that reads a number and checks it like ``check_number`` (argparse then names the
    option in its one-line error)."""
    import argparse

    def parse(text):
        try:
            value = int(text) if integer else float(text)
            check_number(value, "value", "option", integer=integer, minimum=minimum, maximum=maximum, above=above)
        except ValueError as error:  # ConfigError included
            raise argparse.ArgumentTypeError(f"expected {_expected(integer, minimum, maximum, above)}, "
                                             f"got {text!r}") from error
        return value
    return parse
