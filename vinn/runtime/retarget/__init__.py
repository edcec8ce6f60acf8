"""Retargeting, in one place: a client's rig read from BVH or glTF (rig.py), the mapping of
its joints onto the model's and the solve that poses it (solve.py), and that solve's
per-row kernels (kernels.py). The service keeps only the store of uploaded rigs and the
child process that reads them (vinn/service/skeletons.py, rig_reader.py)."""
from .kernels import RigKernel, RigLocks
from .rig import UNITS_PER_METRE, RetargetError, Rig, read_rig
from .solve import Retargeter, map_rig, new_locks, roles, tpose_rig

__all__ = ["UNITS_PER_METRE", "RetargetError", "Retargeter", "Rig", "RigKernel", "RigLocks", "map_rig",
           "new_locks", "read_rig", "roles", "tpose_rig"]
