"""Checkpoint export: a self-describing bundle that loads without Lightning or Hydra."""

from .bundle import FORMAT, TOLERANCE, BundleError, load_bundle, read_config, write_bundle

__all__ = ["FORMAT", "TOLERANCE", "BundleError", "load_bundle", "read_config", "write_bundle"]
