import atexit
import os
import shutil
import tempfile

import pytest
import torch

# The suite's own cache folder (the C helpers built, the compiled blocks stored): each run
# starts from none, and the user's stays as it was.
os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="hysteretic_torchrl_tests_")
atexit.register(shutil.rmtree, os.environ["XDG_CACHE_HOME"], ignore_errors=True)

# One intra-op thread: the suite's tensors are small, and a second OpenMP thread only spins
# (up to 10x slower when the other core is busy).
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(autouse=True)
def _compiled_paths_afresh():
    # A test that breaks a compiled path breaks it for its own process only: the next test
    # starts from the native path again, with its notices unsaid.
    from hysteretic_torchrl.engine import compilers

    yield
    compilers.reset()
