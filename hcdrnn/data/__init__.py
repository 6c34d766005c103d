"""Datasets: generation from the plant, and the HDF5/CSV file formats."""

from hcdrnn.data.dataset import (
    FORMAT_VERSION,
    Dataset,
    TrajectoryRecord,
    load_dataset,
    save_dataset,
    split_validation,
)
from hcdrnn.data.generate import GeneratorConfig, generate_dataset

__all__ = [
    "FORMAT_VERSION",
    "Dataset",
    "GeneratorConfig",
    "TrajectoryRecord",
    "generate_dataset",
    "load_dataset",
    "save_dataset",
    "split_validation",
]
