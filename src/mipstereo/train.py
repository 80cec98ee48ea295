"""``mipstereo.train``: the public face of :mod:`mipstereo.training` (``train(config) -> Path``).

    from mipstereo.train import load_config, train
    checkpoint = train(load_config("configs/dispnetc-small-synthetic.toml", ["stage1.steps=10"]))
"""

from mipstereo.training import TrainConfig, load_config, train

__all__ = ["TrainConfig", "load_config", "train"]
