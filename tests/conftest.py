import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_cli(*args, env=None, timeout=600, cwd=None):
    """Run the `sphsim` console entry point in a subprocess; returns CompletedProcess."""
    e = dict(os.environ)
    if env:
        e.update(env)
    return subprocess.run([sys.executable, "-m", "sphsim.cli", *args], capture_output=True, text=True,
                          env=e, timeout=timeout, cwd=cwd or ROOT)


@pytest.fixture
def cli():
    return run_cli


def write_yaml(path, text):
    with open(path, "w") as f:
        f.write(text)
    return str(path)
