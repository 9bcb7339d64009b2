"""SCENES: self-supervised epipolar fine-tuning of detector-free matchers, as an hloc plugin."""
import zlib  # first: a libz loaded after pycolmap binds to pycolmap's zlib, compression aborts
import logging

__version__ = "0.1.0"

logger = logging.getLogger("scenes_hloc")
if not logger.handlers:
    _handler = logging.StreamHandler()
    _handler.setFormatter(logging.Formatter("[%(asctime)s %(name)s %(levelname)s] %(message)s", "%Y/%m/%d %H:%M:%S"))
    logger.addHandler(_handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False

from . import memory  # noqa: E402
from .hloc_plugin import register_with_hloc  # noqa: E402

memory.prepare()  # before torch allocates anything: it reads its huge-page switch then

__all__ = ["__version__", "logger", "register_with_hloc"]
del zlib  # loaded is all it is for
