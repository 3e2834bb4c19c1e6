"""Checkpoint export: a self-describing bundle that loads without Lightning or Hydra."""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "bundle": [
            "FORMAT", "TOLERANCE", "BundleError", "load_bundle", "read_config", "write_bundle",
        ],
    },
)
