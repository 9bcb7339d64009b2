"""Collections rendered once per test session and shared by the tests that only read them."""
import logging

import pytest
import torch

from scenes import small_config
from scenes_hloc import models
from scenes_hloc.data import synthetic


@pytest.fixture(scope="session")
def indoor_320(tmp_path_factory):
    """synth_indoor at 320x240, 24 images (12 train, 12 test)."""
    return synthetic.main(small_config("synth_indoor", scale=2, num_images=24), tmp_path_factory.mktemp("indoor_320"))


@pytest.fixture
def fast_base(monkeypatch):
    """The shipped models at the 320x240 renders' size instead of the 960 or 1024 long side their confs upsample to
    (a ninth of the pixels or less; ALIKED-LoFTR's conf matches the renders at their size anyway) for tests of the
    plumbing around their matches, not of their accuracy."""
    for name in ("scenes", "scenes_aliked", "scenes_xfeat", "scenes_base", "scenes_photo", "scenes_real",
                 "scenes_more_photos"):
        monkeypatch.setitem(models.confs[name]["model"], "min_long_side", 320)


@pytest.fixture
def package_log(caplog):
    """caplog with the package's log records: its logger does not propagate to the root."""
    logger = logging.getLogger("scenes_hloc")
    logger.addHandler(caplog.handler)
    yield caplog
    logger.removeHandler(caplog.handler)


@pytest.fixture(autouse=True, scope="session")
def single_thread():
    """One intra-op thread: on shared CI cores, OpenMP barriers of 2+ threads can cost 10x."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
