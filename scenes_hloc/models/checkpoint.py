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

from .. import logger

FORMAT = "scenes_hloc"
FORMAT_VERSION = 1
OFFICIAL_PREFIX = "matcher."
SHOWN_KEYS = 5


class CheckpointError(RuntimeError):
    pass


# Lightning checkpoints carry training metadata (callback states keyed by callback classes, hyper-parameter
# dicts) whose classes weights_only refuses; only these namespaces are stood in for
LIGHTNING_MODULES = ("pytorch_lightning.", "lightning.", "lightning_fabric.")


class LightningStandIn:
    """Inert stand-in for a Lightning metadata class: the class itself can serve as a dict key; building an
    instance yields an empty plain dict (the only type weights_only fills with items)."""

    def __new__(cls, *args, **kwargs):
        return {}


def load_weights_only(path):
    """torch.load(weights_only=True); Lightning metadata classes are replaced by inert stand-ins."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        first_error = error
    try:
        unsafe = torch.serialization.get_unsafe_globals_in_checkpoint(path)
    except Exception:
        unsafe = []
    if not unsafe or not all(name.startswith(LIGHTNING_MODULES) for name in unsafe):
        raise CheckpointError(f"Could not read checkpoint {path} with torch.load(weights_only=True): {first_error}") from first_error
    stand_ins = [(type(name.rsplit(".", 1)[-1], (LightningStandIn,), {}), name) for name in unsafe]
    try:
        with torch.serialization.safe_globals(stand_ins):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise CheckpointError(f"Could not read checkpoint {path} with torch.load(weights_only=True), even with "
                              f"stand-ins for its Lightning metadata classes {unsafe}: {error}") from error


def read_checkpoint(path):
    """(state dict without the ``matcher.`` prefix, header dict) of a checkpoint file.

    The header is empty for official files; for the package format it holds everything but ``model``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Checkpoint file not found: {path}")
    obj = load_weights_only(path)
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
    non_finite = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if non_finite:  # a diverged run's weights: they would match nothing, silently
        raise CheckpointError(f"Checkpoint {path} holds NaN or infinite weights in {len(non_finite)} tensors: "
                              f"{non_finite[:SHOWN_KEYS]}")
    return {k[len(OFFICIAL_PREFIX):] if k.startswith(OFFICIAL_PREFIX) else k: v for k, v in state.items()}, header


def state_mismatch(expected, state, ignore=(), optional=()):
    """(missing, unexpected, mis-shaped) key lists between a model's ``{key: shape}`` and a state dict.

    Keys containing any substring of ``ignore`` are left out (e.g. constant buffers); keys containing a
    substring of ``optional`` may be missing from the file (e.g. BatchNorm counters).
    """
    def kept(key):
        return not any(pattern in key for pattern in ignore)

    def required(key):
        return kept(key) and not any(pattern in key for pattern in optional)

    missing = [k for k in expected if k not in state and required(k)]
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


def load_weights(model, path, arch, variant, candidates=None, ignore=(), optional=(), parent=None, new_keys=()):
    """Load ``path`` into ``model`` strictly; return the checkpoint header.

    arch, variant: what the caller built (named in errors). candidates: optional
    ``{variant: {key: shape}}`` of sibling variants, used to say which one a mismatching file fits.
    ignore: key substrings that may be missing/unexpected (they keep the model's values);
    optional: key substrings that may be missing (they keep the model's values).
    parent: the variant that ``variant`` extends, whose package checkpoints it may start from: then the keys
    with a substring of ``new_keys`` (the added layers) keep their initial values, and every other key loads.
    """
    state, header = read_checkpoint(path)
    if header:
        from_parent = parent is not None and header.get("variant") == parent
        if header.get("arch") != arch or (header.get("variant") != variant and not from_parent):
            raise CheckpointError(
                f"Checkpoint {path} is a scenes_hloc checkpoint of {header.get('arch')} {header.get('variant')}, "
                f"but {arch} {variant} was requested; use the conf of its variant.")
        if from_parent:
            optional = tuple(optional) + tuple(new_keys)
            logger.info("%s holds %s %s weights: %s starts from them, its added layers (%s) initialised",
                        path, arch, parent, variant, ", ".join(new_keys))
    expected = {k: v.shape for k, v in model.state_dict().items()}
    missing, unexpected, misshaped = state_mismatch(expected, state, ignore, optional)
    if missing or unexpected or misshaped:
        message = (f"Checkpoint {path} does not match {arch} {variant} "
                   f"({len(expected)} keys expected, file has {len(state)}):\n"
                   + describe_mismatch(missing, unexpected, misshaped))
        fits = [name for name, shapes in (candidates or {}).items() if name != variant
                and not any(state_mismatch(shapes, state, ignore, optional))]
        if fits:
            message += f"\nThe file fits {arch} {' / '.join(fits)} instead."
        raise CheckpointError(message)
    kept = {k: v for k, v in state.items() if k in expected and not any(pattern in k for pattern in ignore)}
    model.load_state_dict(kept, strict=not (ignore or optional))
    return header


def load_release_or_checkpoint(network, path, arch, variant, load_released):
    """Load ``path`` into a network on pretrained features: a package checkpoint strictly (returns its header), or
    the features' released state dict through ``load_released(network, state, path)`` (returns None)."""
    state, header = read_checkpoint(path)
    if header:
        return load_weights(network, path, arch, variant)
    load_released(network, state, path)
    return None


def checkpoint_payload(model, arch, variant, config=None, meta=None):
    """The package-format dict of ``model``'s weights (callers may add keys, e.g. optimizer state)."""
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "arch": arch, "variant": variant,
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "config": config or {}, "meta": meta or {},
    }


def save_checkpoint(path, model, arch, variant, config=None, meta=None):
    """Write ``model``'s weights in the package format (atomically: temp file, then rename)."""
    write_checkpoint(path, checkpoint_payload(model, arch, variant, config, meta))


def write_checkpoint(path, payload):
    """torch.save ``payload`` to ``path`` atomically (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    torch.save(payload, temporary)
    os.replace(temporary, path)


def export_weights(sources, destination, half=True):
    """Weights of package checkpoints (e.g. training ``model.pt`` files) without optimizer state, as shipped.

    One source is exported as it is; several (runs of one architecture from one start, e.g. seeds) are averaged
    tensor by tensor in float32 (a weight soup), the header taken from the first, its ``meta`` reduced to what
    all sources share, with the sources named in ``meta.averaged``. With ``half`` floating-point tensors are
    stored as float16 (inference loads them into float32).
    """
    sources = [sources] if isinstance(sources, (str, Path)) else list(sources)
    read = [read_checkpoint(source) for source in sources]
    for source, (_, header) in zip(sources, read):
        if header.get("format") != FORMAT:
            raise CheckpointError(f"{source} is not a scenes_hloc checkpoint; only those can be exported.")
    state, header = read[0]
    if len(sources) > 1:
        state = _average(read, sources)
        metas = [h.get("meta", {}) for _, h in read]
        shared = {k: v for k, v in metas[0].items() if all(m.get(k) == v for m in metas)}  # e.g. not the seeds
        header = {**header, "meta": {**shared, "averaged": [str(source) for source in sources]}}
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    payload = {key: header[key] for key in ("format", "format_version", "arch", "variant", "config", "meta")
               if key in header}
    payload["model"] = state
    write_checkpoint(destination, payload)
    return Path(destination)


def _average(read, sources):
    """The mean of the state dicts of (state, header) pairs of one architecture; integer tensors (BatchNorm
    counters) must agree."""
    states = [state for state, _ in read]
    identities = [(header["arch"], header["variant"]) for _, header in read]
    for source, identity, state in zip(sources[1:], identities[1:], states[1:]):
        if identity != identities[0]:
            raise CheckpointError(f"{source} holds {' '.join(identity)} weights and {sources[0]} "
                                  f"{' '.join(identities[0])}: only one architecture's runs can be averaged.")
        mismatch = state_mismatch({k: v.shape for k, v in states[0].items()}, state)
        if any(mismatch):
            raise CheckpointError(f"{source} does not match {sources[0]}, so they cannot be averaged:\n"
                                  + describe_mismatch(*mismatch))
    averaged = {}
    for key, first in states[0].items():
        if first.is_floating_point():
            averaged[key] = sum(state[key].float() for state in states) / len(states)
            continue
        differing = [source for source, state in zip(sources, states) if not torch.equal(state[key], first)]
        if differing:
            raise CheckpointError(f"{key} is {first.tolist()} in {sources[0]} but differs in {differing[0]}: "
                                  "integer tensors cannot be averaged.")
        averaged[key] = first
    return averaged
