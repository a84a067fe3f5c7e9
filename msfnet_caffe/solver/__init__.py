"""Caffe's solvers on PyTorch: SolverParameter from prototxt, Caffe's update rules and learning-rate policies,
the training loop, snapshots and exact resumption.

- :mod:`.parameter`: the SolverParameter schema, Caffe's upgrades and checks (:func:`read_solver_parameter`);
- :mod:`.lr_policy`: ``GetLearningRate`` with Caffe's rounding (:class:`LearningRateSchedule`);
- :mod:`.update_rules`: SGD, Nesterov, AdaGrad, RMSProp, AdaDelta, Adam, op for op in float32;
- :mod:`.core`: the :class:`Solver` (Caffe's Solver / SGDSolver loop, test nets, snapshots, restore);
- :mod:`.resume_state`: the snapshot side file (RNG and data-layer state) that makes resumption exact;
- :mod:`.snapshot_lock`: one training run per snapshot prefix (:class:`SnapshotPrefixLock`);
- :mod:`.distributed`: data-parallel training on torch.distributed (:class:`DataParallelGroup`, torchrun).

``Solver("solver.prototxt").solve()`` trains as ``caffe train -solver solver.prototxt`` does.
"""
from .core import (
    DivergenceError,
    Feed,
    SnapshotFiles,
    Solver,
    SolverAction,
    SolverError,
    TestFeed,
    cpp_float,
    select_device,
)
from .distributed import DataParallelGroup, DistributedError, LaunchEnvironment
from .lr_policy import LearningRateSchedule, LrPolicy
from .parameter import (
    NetSource,
    Regularization,
    SnapshotFormat,
    SolverMode,
    SolverSpec,
    SolverType,
    read_solver_parameter,
    solver_parameter_schema,
)
from .resume_state import ResumeStateError, resume_state_path
from .snapshot_lock import SnapshotPrefixInUse, SnapshotPrefixLock, remove_stale_temporaries
from .update_rules import UPDATE_RULES, UpdateRule

__all__ = [
    "UPDATE_RULES",
    "DataParallelGroup",
    "DistributedError",
    "DivergenceError",
    "Feed",
    "LaunchEnvironment",
    "LearningRateSchedule",
    "LrPolicy",
    "NetSource",
    "Regularization",
    "ResumeStateError",
    "SnapshotFiles",
    "SnapshotFormat",
    "SnapshotPrefixInUse",
    "SnapshotPrefixLock",
    "Solver",
    "SolverAction",
    "SolverError",
    "SolverMode",
    "SolverSpec",
    "SolverType",
    "TestFeed",
    "UpdateRule",
    "cpp_float",
    "read_solver_parameter",
    "remove_stale_temporaries",
    "resume_state_path",
    "select_device",
    "solver_parameter_schema",
]
