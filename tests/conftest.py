"""Collections rendered once per test session and shared by the tests that only read them."""
import pytest

from scenes import small_config
from scenes_hloc.data import synthetic


@pytest.fixture(scope="session")
def indoor_320(tmp_path_factory):
    """synth_indoor at 320x240, 24 images (12 train, 12 test)."""
    return synthetic.main(small_config("synth_indoor", scale=2, num_images=24), tmp_path_factory.mktemp("indoor_320"))
