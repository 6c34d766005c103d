"""The dataset model and its file formats under one name (the modules of :mod:`hcdrnn.data` hold them).

:mod:`~hcdrnn.data.records` (the model), :mod:`~hcdrnn.data.validation`, :mod:`~hcdrnn.data.hdf5`
and :mod:`~hcdrnn.data.csv_io` (the two formats) and :mod:`~hcdrnn.data.files` (reading and writing
either, atomically).
"""

from hcdrnn.data.csv_io import CSV_LEADING_COLUMNS, CSV_MAGIC, CSV_SUFFIXES
from hcdrnn.data.files import load_dataset, save_csv, save_dataset, save_hdf5
from hcdrnn.data.hdf5 import HDF5_SIGNATURE, HDF5_SUFFIXES
from hcdrnn.data.records import (
    ARRAY_FIELDS,
    FORCE_NAMES,
    FORMAT_VERSION,
    POSE_NAMES,
    REQUIRED_FIELDS,
    SPLITS,
    SUPPORTED_VERSIONS,
    UNITS,
    Dataset,
    TrajectoryNotFoundError,
    TrajectoryRecord,
    Trajectories,
    field_columns,
    split_validation,
    units_of,
)
from hcdrnn.data.validation import validate

__all__ = [
    "ARRAY_FIELDS",
    "CSV_LEADING_COLUMNS",
    "CSV_MAGIC",
    "CSV_SUFFIXES",
    "FORCE_NAMES",
    "FORMAT_VERSION",
    "HDF5_SIGNATURE",
    "HDF5_SUFFIXES",
    "POSE_NAMES",
    "REQUIRED_FIELDS",
    "SPLITS",
    "SUPPORTED_VERSIONS",
    "UNITS",
    "Dataset",
    "TrajectoryNotFoundError",
    "TrajectoryRecord",
    "Trajectories",
    "field_columns",
    "load_dataset",
    "save_csv",
    "save_dataset",
    "save_hdf5",
    "split_validation",
    "units_of",
    "validate",
]
