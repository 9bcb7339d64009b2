"""hloc.matchers.scenes: imported by hloc itself (scenes_hloc.hloc_plugin puts this folder on hloc's path).

Kept tiny on purpose: hloc imports it as a second module object under its own name, and its
dynamic_load wants exactly one BaseModel subclass defined here. The matcher is scenes_hloc's.
"""
from hloc.utils.base_model import BaseModel

from scenes_hloc.match_dense import DenseMatcher


class Scenes(BaseModel):
    default_conf = DenseMatcher.default_conf
    required_inputs = ["image0", "image1"]

    def _init(self, conf):
        self.matcher = DenseMatcher(conf)

    def _forward(self, data):
        return self.matcher(data)
