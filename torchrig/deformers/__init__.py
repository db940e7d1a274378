"""Source rigs: anything that maps a skeleton pose ``(Q, J, 4)`` to vertices ``(Q, V, 3)``."""

from torchrig.deformers.baked import BakedDeformer
from torchrig.deformers.base import Deformer, NotEvaluableError
from torchrig.deformers.delta_mush import DeltaMushDeformer
from torchrig.deformers.muscles import Muscle, MuscleDeformer
from torchrig.deformers.psd import Corrective, PSDDeformer
from torchrig.deformers.rigid_helpers import HelperBone, RigidHelperDeformer
from torchrig.deformers.skinned import DQSDeformer, LBSDeformer
from torchrig.skinned_mesh import SkinnedMesh

__all__ = [
    "SkinnedMesh",
    "Deformer",
    "NotEvaluableError",
    "LBSDeformer",
    "DQSDeformer",
    "BakedDeformer",
    "RigidHelperDeformer",
    "HelperBone",
    "PSDDeformer",
    "Corrective",
    "MuscleDeformer",
    "Muscle",
    "DeltaMushDeformer",
]
