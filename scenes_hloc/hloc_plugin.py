"""Make scenes_hloc's dense matchers and confs usable from hloc's own ``match_dense.main``.

hloc has no plugin registry: it finds a matcher by importing ``hloc.matchers.<model name>``. So
registration appends ``hloc_shims/matchers`` to ``hloc.matchers.__path__`` (hloc then imports
``hloc.matchers.scenes`` from there) and adds this package's confs to ``hloc.match_dense.confs``
(hloc's own names are never replaced). ``import scenes_hloc`` does it when hloc is installed;
hloc's command lines never import this package, so there the confs are unknown.

    import scenes_hloc  # or scenes_hloc.register_with_hloc()
    from hloc import match_dense
    match_dense.main(match_dense.confs["scenes_aachen"], pairs, images, export_dir=outputs)
"""
import copy
import importlib.util
from pathlib import Path

from . import logger

SHIMS = Path(__file__).resolve().parent / "hloc_shims"


def hloc_available():
    return importlib.util.find_spec("hloc") is not None


def register_with_hloc():
    """Register the matchers and confs with the installed hloc; returns the conf names added."""
    import hloc.match_dense
    import hloc.matchers

    from . import match_dense

    shim_dir = str(SHIMS / "matchers")
    if shim_dir not in list(hloc.matchers.__path__):
        hloc.matchers.__path__.append(shim_dir)
    def ours(name):  # absent, or added by an earlier registration
        return hloc.match_dense.confs.get(name, {"model": {"name": match_dense.MODEL_NAME}})["model"].get(
            "name") == match_dense.MODEL_NAME

    added = [name for name in match_dense.confs if ours(name)]
    for name in added:
        hloc.match_dense.confs[name] = copy.deepcopy(match_dense.confs[name])
    kept = sorted(set(match_dense.confs) - set(added))
    if kept:
        logger.warning("hloc already has confs %s of its own; kept hloc's.", kept)
    return added


def register_if_available():
    """``register_with_hloc`` when hloc is importable; a broken hloc install only logs a warning."""
    if not hloc_available():
        return []
    try:
        return register_with_hloc()
    except Exception as error:  # hloc's own imports (e.g. lightglue, submodules) may fail: not our problem
        logger.warning("hloc is installed but scenes_hloc could not register with it: %s", error)
        return []
