from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture
def shared_data():
    if not SHARED.exists():
        pytest.skip("../shared/data is not present")
    return SHARED


def sphere_points(n=5000, seed=0):
    r = np.random.default_rng(seed)
    p = r.normal(size=(n, 3))
    return (p / np.linalg.norm(p, axis=1, keepdims=True)).astype(np.float32)


def plane_points(n=4000, seed=0, noise=0.0):
    r = np.random.default_rng(seed)
    p = np.c_[r.uniform(-1, 1, n), r.uniform(-1, 1, n), noise * r.normal(size=n)]
    return p.astype(np.float32)


def run_cli(args):
    """Run ``cmgpipe ARGS`` through ``cmgpipe.app.cli.main`` (its error handling included) in-process.

    Returns the click Result (exit_code, stdout, stderr)."""
    from click.testing import CliRunner

    from cmgpipe.app.cli import main

    class _Entry:  # what CliRunner needs of a command: a ``main`` taking the arguments
        name = "cmgpipe"

        def main(self, args=None, **_):
            main(list(args))

    return CliRunner().invoke(_Entry(), args, catch_exceptions=False)
