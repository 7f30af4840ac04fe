"""mpisph._deps: the Debian stack imports however the process got its environment."""
import os
import subprocess

import pytest

from conftest import PYTHON, REPO
from mpisph._deps import debian_petsc_dir


@pytest.mark.serial
def test_petsc_imports_when_petsc_dir_is_set_after_python_started():
    """Debian's petsc4py.pth reads PETSC_DIR as Python starts; a process that gets it
    only later (pytest-xdist's workers did) must still import petsc4py."""
    petsc_dir = debian_petsc_dir()
    assert petsc_dir is not None, "Debian's PETSc is not installed"
    env = {k: v for k, v in os.environ.items() if k != "PETSC_DIR"}
    code = (f"import os; os.environ['PETSC_DIR'] = {petsc_dir!r}\n"
            "from mpisph._deps import init_petsc\n"
            "print(init_petsc([]).Sys.getVersion())")
    run = subprocess.run([PYTHON, "-c", code], capture_output=True, text=True, cwd=REPO,
                         env=env, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().startswith("(3,")
