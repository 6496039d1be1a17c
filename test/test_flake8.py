"""ament's flake8 check over the package, as `ros2 pkg create` sets it up."""

from pathlib import Path

from ament_flake8.main import main_with_errors
import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / ".flake8"  # the one flake8 config (plain `flake8` finds it too)


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8() -> None:
    paths = [str(ROOT / p) for p in ("egoallo_ros", "test", "bench", "tools", "launch", "setup.py")
             if (ROOT / p).exists()]
    rc, errors = main_with_errors(argv=["--config", str(CONFIG), *paths])
    assert rc == 0, "Found %d code style errors / warnings:\n" % len(errors) + "\n".join(errors)
