"""Global descriptors of every image into an h5 in hloc's layout (hloc's extract_features for retrieval).

Per image group: ``global_descriptor`` (D,) (float16 with ``as_half``, L2-normalised) and
``image_size`` [w, h] int64. Images already in the file are skipped unless ``overwrite``.
"""
import argparse
import os
import pprint
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import logger
from .io.h5 import list_h5_names, write_h5
from .matching import preprocess, read_image
from .models import default_device

confs = {
    # hloc's 'netvlad': Pitts30k weights (a local file, see retrieval/netvlad.py)
    "netvlad": {
        "output": "global-feats-netvlad",
        "model": {"name": "netvlad", "model_name": "VGG16-NetVLAD-Pitts30K", "whiten": True, "weights": None},
        "preprocessing": {"resize_max": 1024},
    },
    # weight-free: runs anywhere
    "gradient_gem": {
        "output": "global-feats-gradient_gem",
        "model": {"name": "gradient_gem"},
        "preprocessing": {"resize_max": 512},
    },
}
IMAGE_SUFFIXES = (".jpg", ".png", ".jpeg", ".JPG", ".PNG", ".JPEG")


def load_global_model(model_conf, device=None):
    name = model_conf.get("name")
    options = {k: v for k, v in model_conf.items() if k != "name"}
    if name == "netvlad":
        from .retrieval.netvlad import NetVLAD
        model = NetVLAD(options)
    elif name == "gradient_gem":
        from .retrieval.gradient_gem import GradientGeM
        model = GradientGeM(options)
    else:
        raise KeyError(f"Unknown global descriptor model '{name}'; available: netvlad, gradient_gem.")
    return model.eval().to(default_device(device))


def list_images(image_dir, image_list=None):
    """Names relative to ``image_dir`` (POSIX): ``image_list`` (iterable or list file) or all images below it."""
    image_dir = Path(image_dir)
    if image_list is not None:
        if isinstance(image_list, (str, Path)):
            names = [line.split()[0] for line in Path(image_list).read_text().splitlines() if line.strip()]
        else:
            names = list(image_list)
    else:
        names = sorted(p.relative_to(image_dir).as_posix() for p in image_dir.rglob("*")
                       if p.is_file() and p.suffix in IMAGE_SUFFIXES)
    if not names:
        raise ValueError(f"No images found in {image_dir}" + (f" for list {image_list}." if image_list else
                                                              f" (looked for {', '.join(IMAGE_SUFFIXES)})."))
    return names


class ImageDataset(torch.utils.data.Dataset):
    def __init__(self, image_dir, names, preprocessing):
        self.image_dir, self.names = Path(image_dir), names
        self.preprocessing = {"grayscale": False, "resize_max": None, "dfactor": 1, **preprocessing}

    def __len__(self):
        return len(self.names)

    def __getitem__(self, index):
        image = read_image(self.image_dir / self.names[index], self.preprocessing["grayscale"])
        tensor, _ = preprocess(image, self.preprocessing)
        return tensor, np.array(image.shape[:2][::-1], dtype=np.int64), index


@torch.no_grad()
def main(conf, image_dir, export_dir=None, as_half=True, image_list=None, feature_path=None, overwrite=False,
         *, device=None, num_workers=None):
    """Write the global descriptors of the images of ``image_dir``; returns the h5 path.

    feature_path: the output file (default export_dir / f"{conf['output']}.h5").
    """
    logger.info("Extracting global descriptors with configuration:\n%s", pprint.pformat(conf))
    if feature_path is None:
        if export_dir is None:
            raise ValueError("Provide export_dir or feature_path.")
        feature_path = Path(export_dir, conf["output"] + ".h5")
    feature_path = Path(feature_path)
    names = list_images(image_dir, image_list)
    done = set(list_h5_names(feature_path)) if feature_path.exists() and not overwrite else set()
    names = [n for n in names if n not in done]
    if not names:
        logger.info("Skipping the extraction.")
        return feature_path
    device = default_device(device)
    model = load_global_model(conf["model"], device)
    num_workers = min(4, os.cpu_count() or 1) if num_workers is None else num_workers
    loader = torch.utils.data.DataLoader(ImageDataset(image_dir, names, conf["preprocessing"]), batch_size=None,
                                         num_workers=num_workers, prefetch_factor=4 if num_workers else None)
    results = {}
    for image, size, index in tqdm(loader, desc="global descriptors", unit="image"):
        desc = model({"image": image[None].to(device)})["global_descriptor"][0].float().cpu().numpy()
        results[names[index]] = (desc.astype(np.float16 if as_half else np.float32), np.asarray(size))
    with write_h5(feature_path) as hfile:
        for name, (desc, size) in results.items():
            if name in hfile:
                del hfile[name]
            group = hfile.create_group(name)
            group.create_dataset("global_descriptor", data=desc)
            group.create_dataset("image_size", data=size)
    logger.info("Finished exporting global descriptors to %s.", feature_path)
    return feature_path


def build_parser():
    parser = argparse.ArgumentParser(description="Global descriptors for retrieval, hloc layout.")
    parser.add_argument("--image_dir", type=Path, required=True)
    parser.add_argument("--export_dir", type=Path, required=True)
    parser.add_argument("--conf", default="gradient_gem", choices=sorted(confs))
    parser.add_argument("--weights", type=Path, help="NetVLAD .mat checkpoint")
    return parser


if __name__ == "__main__":
    args = build_parser().parse_args()
    conf = {**confs[args.conf], "model": {**confs[args.conf]["model"]}}
    if args.weights:
        conf["model"]["weights"] = str(args.weights)
    main(conf, args.image_dir, args.export_dir)
