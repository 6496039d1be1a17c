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

"""The ament template's copyright check: every source file opens with the Apache-2.0 header.

With `ament_copyright` installed (a real ROS install, `<test_depend>` in package.xml) its own
checker runs, as `ros2 pkg create` sets it up; PyPI has no wheel of it, so in the venv the same
rule is checked here: after an optional shebang, the copyright line and the Apache-2.0 notice
that `ament_copyright` accepts.
"""

from __future__ import annotations

from pathlib import Path
import re

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATHS = ("egoallo_ros", "test", "tools", "bench", "launch", "setup.py")
NOTICE = [
    "#",
    '# Licensed under the Apache License, Version 2.0 (the "License");',
    "# you may not use this file except in compliance with the License.",
    "# You may obtain a copy of the License at",
    "#",
    "#     http://www.apache.org/licenses/LICENSE-2.0",
    "#",
    "# Unless required by applicable law or agreed to in writing, software",
    '# distributed under the License is distributed on an "AS IS" BASIS,',
    "# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.",
    "# See the License for the specific language governing permissions and",
    "# limitations under the License.",
]
_COPYRIGHT = re.compile(r"^# Copyright \d{4}(-\d{4})? \S.*$")


def _sources() -> list[Path]:
    files: list[Path] = []
    for p in PATHS:
        path = ROOT / p
        files += sorted(path.rglob("*.py")) if path.is_dir() else [path]
    return files


def header_errors(path: Path) -> str | None:
    """Why `path` lacks the header, or None."""
    lines = path.read_text().splitlines()
    if lines and lines[0].startswith("#!"):
        lines = lines[1:]
    if not lines or not _COPYRIGHT.match(lines[0]):
        return "no '# Copyright <year> <holder>' first line"
    if lines[1:1 + len(NOTICE)] != NOTICE:
        return "no Apache-2.0 notice after the copyright line"
    return None


@pytest.mark.copyright
@pytest.mark.linter
def test_copyright() -> None:
    try:
        from ament_copyright.main import main
    except ImportError:
        errors = {str(p.relative_to(ROOT)): e for p in _sources() if (e := header_errors(p))}
        assert not errors, f"{len(errors)} files without the header: {errors}"
        assert len(_sources()) > 100  # the scan saw the package
    else:  # pragma: no cover - a real ROS install
        assert main(argv=[str(ROOT / p) for p in PATHS]) == 0, "Found errors"


def test_the_check_fails_without_a_header(tmp_path: Path) -> None:
    bare = tmp_path / "bare.py"
    bare.write_text('"""A module."""\n')
    assert header_errors(bare) is not None
    good = tmp_path / "good.py"
    good.write_text("#!/usr/bin/env python3\n# Copyright 2026 someone\n" + "\n".join(NOTICE)
                    + '\n"""A module."""\n')
    assert header_errors(good) is None
