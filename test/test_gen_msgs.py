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


"""The generated message packages' sources: one template, per-package data, the venv's stamps.

No build here (the Makefile builds them once into the venv): the rendered package.xml and
CMakeLists.txt are checked for what a build reads, and the venv's stamps for matching them.
"""

from __future__ import annotations

import importlib
from pathlib import Path
import sys
from typing import Any
import xml.etree.ElementTree as ET

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))  # the scripts import gen_msgs from their folder
gen_msgs = importlib.import_module("gen_msgs")
gen_tf2_msgs = importlib.import_module("gen_tf2_msgs")
gen_hri_msgs = importlib.import_module("gen_hri_msgs")

PACKAGES = [gen_tf2_msgs.TF2_MSGS, gen_hri_msgs.HRI_MSGS]


@pytest.mark.parametrize("package", PACKAGES, ids=lambda p: p.name)
def test_rendered_sources(package: Any) -> None:
    xml = ET.fromstring(package.package_xml.split("?>", 2)[-1])
    assert xml.findtext("name") == package.name and xml.findtext("version") == package.version
    assert xml.findtext("license") == package.license_id
    assert [d.text for d in xml.findall("depend")] == list(package.depends)
    assert xml.findtext("member_of_group") == "rosidl_interface_packages"
    cmake = package.cmakelists
    assert f"project({package.name})" in cmake
    for dep in package.depends:
        assert f"find_package({dep} REQUIRED)" in cmake
    assert f"DEPENDENCIES {' '.join(package.depends)}\n" in cmake
    listed = [line.strip().strip('"') for line in cmake.splitlines() if '"msg/' in line]
    assert listed == [f"msg/{m}" for m in sorted(package.msgs)]


def test_ids_list_is_the_assets_file() -> None:
    """rosbags' typestore and the generated rclpy type read one definition."""
    asset = ROOT / "egoallo_ros" / "assets" / "msg" / "IdsList.msg"
    assert gen_hri_msgs.HRI_MSGS.msgs == {"IdsList.msg": asset.read_text()}


@pytest.mark.parametrize("package", PACKAGES, ids=lambda p: p.name)
def test_venv_holds_what_the_tools_define(package: Any) -> None:
    """The venv's build stamp is the digest of these sources (else `make` rebuilds it)."""
    venv = Path(sys.prefix)
    stamp = venv / "share" / package.name / ".egoallo_gen_stamp"
    if not stamp.is_file():
        pytest.skip(f"{package.name} not generated into {venv}")
    assert stamp.read_text().strip() == gen_msgs._sources_digest(package)
