"""Registration with hloc, against a minimal stand-in package laid out like hloc (real hloc is not installable here)."""
import os
import subprocess
import sys
import textwrap

import pytest
import torch

BASE_MODEL = '''
import inspect
import sys
from abc import ABCMeta, abstractmethod
from copy import copy

from torch import nn


class BaseModel(nn.Module, metaclass=ABCMeta):
    default_conf = {}
    required_inputs = []

    def __init__(self, conf):
        super().__init__()
        self.conf = conf = {**self.default_conf, **conf}
        self.required_inputs = copy(self.required_inputs)
        self._init(conf)
        sys.stdout.flush()

    def forward(self, data):
        for key in self.required_inputs:
            assert key in data, "Missing key {} in data".format(key)
        return self._forward(data)

    @abstractmethod
    def _init(self, conf):
        raise NotImplementedError

    @abstractmethod
    def _forward(self, data):
        raise NotImplementedError


def dynamic_load(root, model):
    module_path = f"{root.__name__}.{model}"
    module = __import__(module_path, fromlist=[""])
    classes = inspect.getmembers(module, inspect.isclass)
    classes = [c for c in classes if c[1].__module__ == module_path]
    classes = [c for c in classes if issubclass(c[1], BaseModel)]
    assert len(classes) == 1, classes
    return classes[0][1]
'''

MATCH_DENSE = '''
from . import matchers
from .utils.base_model import dynamic_load

confs = {
    "loftr": {"output": "matches-loftr", "model": {"name": "loftr", "weights": "outdoor"},
              "preprocessing": {"grayscale": True, "resize_max": 1024, "dfactor": 8}, "max_error": 1, "cell_size": 1},
}


def load_model(conf):
    Model = dynamic_load(matchers, conf["model"]["name"])
    return Model(conf["model"]).eval()
'''


def make_fake_hloc(root):
    """The stand-in hloc under ``root`` (its import path); like the real one, it imports pycolmap first."""
    (root / "hloc" / "matchers").mkdir(parents=True)
    (root / "hloc" / "utils").mkdir()
    (root / "hloc" / "__init__.py").write_text("import logging\n\nimport pycolmap  # noqa: F401\n\n"
                                               "logger = logging.getLogger('hloc')\n")
    (root / "hloc" / "matchers" / "__init__.py").write_text("")
    (root / "hloc" / "utils" / "__init__.py").write_text("")
    (root / "hloc" / "utils" / "base_model.py").write_text(BASE_MODEL)
    (root / "hloc" / "match_dense.py").write_text(MATCH_DENSE)
    return root


@pytest.fixture
def fake_hloc(tmp_path, monkeypatch):
    root = make_fake_hloc(tmp_path / "site")
    monkeypatch.syspath_prepend(str(root))
    for name in [m for m in sys.modules if m == "hloc" or m.startswith("hloc.")]:
        monkeypatch.delitem(sys.modules, name)
    yield root
    for name in [m for m in sys.modules if m == "hloc" or m.startswith("hloc.")]:
        del sys.modules[name]


def test_register_makes_hloc_load_the_scenes_matcher(fake_hloc):
    from scenes_hloc import match_dense, register_with_hloc

    added = register_with_hloc()
    assert {"scenes", "scenes_aachen", "scenes_aspanformer_outdoor", "matchformer_lite_sea_aachen", "scenes_loftr_outdoor_aachen"} <= set(added)
    assert register_with_hloc() == added  # idempotent
    import hloc.match_dense
    import hloc.matchers
    assert list(hloc.matchers.__path__).count(str(fake_hloc / "hloc" / "matchers")) == 1
    assert hloc.match_dense.confs["loftr"]["model"]["name"] == "loftr"  # hloc's own confs untouched
    assert hloc.match_dense.confs["scenes_aachen"] == match_dense.confs["scenes_aachen"]

    conf = {**hloc.match_dense.confs["sift_aachen"]}
    model = hloc.match_dense.load_model(conf)
    from hloc.utils.base_model import BaseModel
    assert isinstance(model, BaseModel) and type(model).__module__ == "hloc.matchers.scenes"
    image = torch.zeros(1, 1, 120, 160)
    image[:, :, 30:90, 40:120] = torch.rand(1, 1, 60, 80)
    pred = model({"image0": image, "image1": image})
    assert {"keypoints0", "keypoints1", "scores"} <= set(pred) and len(pred["scores"]) > 10
    torch.testing.assert_close(pred["keypoints0"], pred["keypoints1"])
    with pytest.raises(AssertionError, match="Missing key image1"):
        model({"image0": image})


def test_registration_is_explicit(fake_hloc):
    code = textwrap.dedent("""
        import sys
        import scenes_hloc
        assert "hloc" not in sys.modules and "pycolmap" not in sys.modules, "import scenes_hloc imported hloc"
        assert "scenes_aachen" in scenes_hloc.register_with_hloc()
        import hloc.match_dense
        assert "scenes_aachen" in hloc.match_dense.confs, sorted(hloc.match_dense.confs)
        print("ok")
    """)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            env={**os.environ, "PYTHONPATH": str(fake_hloc)})
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr


def test_broken_hloc_raises_at_registration(tmp_path, monkeypatch):
    root = tmp_path / "site"
    (root / "hloc").mkdir(parents=True)
    (root / "hloc" / "__init__.py").write_text("raise ImportError('lightglue is missing')\n")
    monkeypatch.syspath_prepend(str(root))
    for name in [m for m in sys.modules if m == "hloc" or m.startswith("hloc.")]:
        monkeypatch.delitem(sys.modules, name)
    import scenes_hloc
    with pytest.raises(ImportError, match="lightglue is missing"):
        scenes_hloc.register_with_hloc()
