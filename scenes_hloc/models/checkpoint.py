"""Loading matcher weights: the official releases and this package's own checkpoint format.

Official files (MatchFormer, ASpanFormer, LoFTR) hold the network's state dict with every key prefixed
by ``matcher.`` -- flat (MatchFormer) or under ``state_dict`` (PyTorch-Lightning). The package's own
format is a dict::

    {"format": "scenes_hloc", "format_version": 1, "arch": "matchformer", "variant": "lite_la",
     "model": <state dict, unprefixed>, "config": <network config>, "meta": {...}}

so a fine-tuned checkpoint is passed exactly like an official one (conf ``model.weights``).
"""
import os
from pathlib import Path

import torch

FORMAT = "scenes_hloc"
FORMAT_VERSION = 1
OFFICIAL_PREFIX = "matcher."
SHOWN_KEYS = 5


class CheckpointError(RuntimeError):
    pass


def read_checkpoint(path):
    """(state dict without the ``matcher.`` prefix, header dict) of a checkpoint file.

    The header is empty for official files; for the package format it holds everything but ``model``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Checkpoint file not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise CheckpointError(f"Could not read checkpoint {path} with torch.load(weights_only=True): {error}") from error
    if not isinstance(obj, dict):
        raise CheckpointError(f"Checkpoint {path} holds a {type(obj).__name__}, expected a dict of tensors")
    header = {}
    if obj.get("format") == FORMAT:
        header = {k: v for k, v in obj.items() if k != "model"}
        state = obj["model"]
    elif isinstance(obj.get("state_dict"), dict):
        state = obj["state_dict"]
    else:
        state = obj
    non_tensors = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if non_tensors:
        raise CheckpointError(f"Checkpoint {path} is not a state dict: non-tensor entries {non_tensors[:SHOWN_KEYS]}")
    return {k[len(OFFICIAL_PREFIX):] if k.startswith(OFFICIAL_PREFIX) else k: v for k, v in state.items()}, header


def state_mismatch(expected, state, ignore=()):
    """(missing, unexpected, mis-shaped) key lists between a model's ``{key: shape}`` and a state dict.

    Keys containing any substring of ``ignore`` are left out (e.g. constant buffers).
    """
    def kept(key):
        return not any(pattern in key for pattern in ignore)

    missing = [k for k in expected if k not in state and kept(k)]
    unexpected = [k for k in state if k not in expected and kept(k)]
    misshaped = [(k, tuple(state[k].shape), tuple(shape)) for k, shape in expected.items()
                 if k in state and kept(k) and tuple(state[k].shape) != tuple(shape)]
    return missing, unexpected, misshaped


def describe_mismatch(missing, unexpected, misshaped):
    def first(items):
        shown = ", ".join(str(item) for item in items[:SHOWN_KEYS])
        return shown + (f", ... ({len(items) - SHOWN_KEYS} more)" if len(items) > SHOWN_KEYS else "")

    lines = []
    if missing:
        lines.append(f"  missing keys ({len(missing)}): {first(missing)}")
    if unexpected:
        lines.append(f"  unexpected keys ({len(unexpected)}): {first(unexpected)}")
    if misshaped:
        lines.append(f"  mis-shaped keys ({len(misshaped)}, file vs model): "
                     + first([f"{k} {tuple(a)} vs {tuple(b)}" for k, a, b in misshaped]))
    return "\n".join(lines)


def load_weights(model, path, arch, variant, candidates=None, ignore=()):
    """Load ``path`` into ``model`` strictly; return the checkpoint header.

    arch, variant: what the caller built (named in errors). candidates: optional
    ``{variant: {key: shape}}`` of sibling variants, used to say which one a mismatching file fits.
    ignore: key substrings that may be missing/unexpected (they keep the model's values).
    """
    state, header = read_checkpoint(path)
    if header:
        if header.get("arch") != arch or header.get("variant") != variant:
            raise CheckpointError(
                f"Checkpoint {path} is a scenes_hloc checkpoint of {header.get('arch')} {header.get('variant')}, "
                f"but {arch} {variant} was requested; use the conf of its variant.")
    expected = {k: v.shape for k, v in model.state_dict().items()}
    missing, unexpected, misshaped = state_mismatch(expected, state, ignore)
    if missing or unexpected or misshaped:
        message = (f"Checkpoint {path} does not match {arch} {variant} "
                   f"({len(expected)} keys expected, file has {len(state)}):\n"
                   + describe_mismatch(missing, unexpected, misshaped))
        fits = [name for name, shapes in (candidates or {}).items() if name != variant
                and not any(state_mismatch(shapes, state, ignore))]
        if fits:
            message += f"\nThe file fits {arch} {' / '.join(fits)} instead."
        raise CheckpointError(message)
    model.load_state_dict({k: v for k, v in state.items() if k in expected}, strict=not ignore)
    return header


def save_checkpoint(path, model, arch, variant, config=None, meta=None):
    """Write ``model``'s weights in the package format (atomically: temp file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "arch": arch, "variant": variant,
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "config": config or {}, "meta": meta or {},
    }
    temporary = path.with_name(path.name + ".tmp")
    torch.save(payload, temporary)
    os.replace(temporary, path)
