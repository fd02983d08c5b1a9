"""Data: submaps (``clouds``), benchmark pickles (``benchmark``), raw-run preparation (``prepare``).

Importing this package is light: numpy only (no torch).
"""

from .benchmark import (EvaluationRun, EvaluationSets, TrainingTuple, UnsafePickleError,
                        load_database_runs, load_evaluation_sets, load_training_tuples,
                        safe_load_pickle, write_evaluation_sets, write_training_tuples)
from .clouds import POINTS_PER_SUBMAP, detect_scale, read_cloud, write_bin, write_npy

__all__ = [
    "POINTS_PER_SUBMAP", "read_cloud", "write_bin", "write_npy", "detect_scale",
    "TrainingTuple", "load_training_tuples", "write_training_tuples",
    "EvaluationRun", "EvaluationSets", "load_evaluation_sets", "write_evaluation_sets",
    "load_database_runs",
    "UnsafePickleError", "safe_load_pickle",
]
