"""Config dicts merged over module defaults."""
import copy


def merge_config(defaults, overrides=None):
    """A deep copy of ``defaults`` with ``overrides`` merged in recursively.

    Unknown keys are rejected so that a misspelt option fails loudly instead of being ignored.
    """
    merged = copy.deepcopy(defaults)
    for key, value in (overrides or {}).items():
        if key not in merged:
            raise KeyError(f"Unknown config key '{key}'; expected one of: {', '.join(sorted(merged))}")
        if isinstance(merged[key], dict) and isinstance(value, dict):
            merged[key] = merge_config(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged
