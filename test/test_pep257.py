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

"""ament's pep257 docstring check over the package, as `ros2 pkg create` sets it up."""

from pathlib import Path

from ament_pep257.main import main
import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Beyond ament's defaults: noun-phrase summaries ("Unit quaternions (..., 4) from …") read
#: better for math helpers (D401, D403); summaries may start on the first line (D213); and
#: Google-style "Args:"/"Returns:" sections are used instead of numpy's underlined ones
#: (D406, D407, D413, D417).
EXTRA_IGNORES = ["D401", "D403", "D213", "D406", "D407", "D413", "D417"]


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257() -> None:
    paths = [str(ROOT / p) for p in ("egoallo_ros", "test", "bench", "tools", "launch", "setup.py")
             if (ROOT / p).exists()]
    rc = main(argv=["--add-ignore", *EXTRA_IGNORES, "--", *paths])
    assert rc == 0, "Found code style errors / warnings"
