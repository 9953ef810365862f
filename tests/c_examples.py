"""Build codegen/examples with its own Makefile, as a user would (make BUILD=...)."""
import shutil
import subprocess
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "codegen" / "examples"


def build_examples(work: Path, build_dir: Path, *targets: str) -> Path:
    """Copy the examples to ``work`` and make ``targets`` against the library in ``build_dir``.

    Skips the test when there is no ``make``; fails with the compiler's message.
    """
    if shutil.which("make") is None:
        pytest.skip("needs make")
    shutil.copytree(EXAMPLES, work, dirs_exist_ok=True)
    r = subprocess.run(["make", "-s", "-C", str(work), f"BUILD={build_dir}", *targets],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return work
