#!/usr/bin/env python3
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

"""
Generate and install the ``tf2_msgs`` ROS 2 message package into a Python venv.

Why: ``/tf`` needs ``tf2_msgs/TFMessage`` and PyPI has no ``tf2_msgs`` wheel. The definitions
are ros2/geometry2's (BSD-3-Clause); a real install has ``ros-jazzy-tf2-msgs``. The build is
`tools/gen_msgs.py`'s (package.xml and CMakeLists.txt from its template, a stamp, idempotent).

Usage: ``python3 tools/gen_tf2_msgs.py [VENV] [--force] [--jobs N] [--no-install]``
"""

from __future__ import annotations

import sys

from gen_msgs import main, MsgPackage

TF2_MSGS = MsgPackage(
    name="tf2_msgs",
    version="0.36.0",
    description="Messages for tf2 (generated locally by egoallo_ros tools/gen_tf2_msgs.py\n"
                "    because PyPI has no tf2_msgs wheel; definitions as in ros2/geometry2).",
    license_id="BSD-3-Clause",
    depends=("builtin_interfaces", "geometry_msgs"),
    msgs={
        "TFMessage.msg": "geometry_msgs/TransformStamped[] transforms\n",
        "TF2Error.msg": (
            "# Constants representing error codes\n"
            "uint8 NO_ERROR = 0\n"
            "uint8 LOOKUP_ERROR = 1\n"
            "uint8 CONNECTIVITY_ERROR = 2\n"
            "uint8 EXTRAPOLATION_ERROR = 3\n"
            "uint8 INVALID_ARGUMENT_ERROR = 4\n"
            "uint8 TIMEOUT_ERROR = 5\n"
            "uint8 TRANSFORM_ERROR = 6\n"
            "\n"
            "# The error code\n"
            "uint8 error\n"
            "\n"
            "# Detailed error string\n"
            "string error_string\n"
        ),
    },
    verify_code=(
        "import tf2_msgs.msg as m, geometry_msgs.msg as g;"
        "x = m.TFMessage(transforms=[g.TransformStamped()]);"
        "assert m.TF2Error.TRANSFORM_ERROR == 6;"
        "from rclpy.serialization import serialize_message, deserialize_message;"
        "assert len(deserialize_message(serialize_message(x), m.TFMessage).transforms) == 1"
    ),
)

if __name__ == "__main__":
    sys.exit(main(TF2_MSGS))
