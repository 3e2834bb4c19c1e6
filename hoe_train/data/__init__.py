"""Data: the canonical sample format every source writes (``schema``, ``shards``), the object
catalogue of the synthetic dataset (``objects``) and its grasp synthesis (``grasps``)."""

from .schema import (
    FIELDS,
    FLAGS,
    SCHEMA_VERSION,
    SampleError,
    check_columns,
    check_sample,
    check_samples,
    empty_sample,
)
from .shards import CanonicalDataset, DatasetError, ShardWriter, validate_dataset

__all__ = [
    "FIELDS",
    "FLAGS",
    "SCHEMA_VERSION",
    "CanonicalDataset",
    "DatasetError",
    "SampleError",
    "ShardWriter",
    "check_columns",
    "check_sample",
    "check_samples",
    "empty_sample",
    "validate_dataset",
]
