"""Datasets: generation from the plant, and the HDF5/CSV file formats."""

from hcdrnn.data.files import load_dataset, save_dataset
from hcdrnn.data.generate import GeneratorConfig, generate_dataset
from hcdrnn.data.records import FORMAT_VERSION, Dataset, TrajectoryRecord, split_validation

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
