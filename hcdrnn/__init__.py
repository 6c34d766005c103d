"""hcdrnn: HCDRNN-NMPC for a 6-DOF Stewart platform in PyTorch.

The package mirrors the pipeline: ``plant`` (Stewart platform dynamics and trajectories) →
``data`` (dataset generation and I/O) → models → optim → train → control → experiments. A stage
imports only from itself and the stages before it; the modules directly under ``hcdrnn/`` (``errors``,
``shapes``, ``parallel``, ``output``) are utilities below every stage. tests/test_imports.py checks
both, and that no two modules import each other, directly or through others.
"""

from hcdrnn.errors import ConfigError, DatasetError, HcdrnnError, SimulationError, WorkspaceError

__version__ = "0.1.0"

__all__ = ["ConfigError", "DatasetError", "HcdrnnError", "SimulationError", "WorkspaceError", "__version__"]
