"""SCENES: self-supervised epipolar fine-tuning of detector-free matchers, as an hloc plugin."""
import logging

__version__ = "0.1.0"

logger = logging.getLogger("scenes_hloc")
if not logger.handlers:
    _handler = logging.StreamHandler()
    _handler.setFormatter(logging.Formatter("[%(asctime)s %(name)s %(levelname)s] %(message)s", "%Y/%m/%d %H:%M:%S"))
    logger.addHandler(_handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
