"""Inference on images: the Python API (``predict``), the output writers (``outputs``) and
``hoe-infer`` (``cli``)."""

from .predict import IMAGE_SIZE, Predictor, prepare_images, refine_results

__all__ = ["IMAGE_SIZE", "Predictor", "prepare_images", "refine_results"]
