# Copyright 2026 egoallo_ros developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""SMPL-H-layout body model: loader, forward kinematics, skinning, the CPF and Eq. 10."""

from egoallo_ros.body.model import (
    BodyModel,
    DEFAULT_MODEL_PATH,
    PosedBody,
    ShapedBody,
    T_world_root_from_cpf,
)

__all__ = ["BodyModel", "DEFAULT_MODEL_PATH", "PosedBody", "ShapedBody", "T_world_root_from_cpf"]
