"""SMPL-H-layout body model: loader, forward kinematics, skinning, the CPF and Eq. 10."""

from egoallo_ros.body.model import (
    BodyModel,
    DEFAULT_MODEL_PATH,
    PosedBody,
    ShapedBody,
    T_world_root_from_cpf,
)

__all__ = ["BodyModel", "DEFAULT_MODEL_PATH", "PosedBody", "ShapedBody", "T_world_root_from_cpf"]
