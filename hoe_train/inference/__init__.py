"""Inference on images: the Python API (``predict``), the output writers (``outputs``) and
``hoe-infer`` (``cli``)."""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "predict": ["IMAGE_SIZE", "Predictor", "prepare_images", "refine_results"],
    },
)
