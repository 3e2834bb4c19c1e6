"""Data: the canonical sample format every source writes (``schema``, ``shards``), the object
catalogue of the synthetic dataset (``objects``) and its grasp synthesis (``grasps``)."""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "schema": [
            "FIELDS", "FLAGS", "SCHEMA_VERSION", "SampleError", "check_columns", "check_sample",
            "check_samples", "empty_sample",
        ],
        "shards": ["CanonicalDataset", "DatasetError", "ShardWriter", "validate_dataset"],
    },
)
