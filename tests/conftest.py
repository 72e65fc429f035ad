import os

import pytest

# Headless rendering; MuJoCo fixes its GL backend at first import, so set it before any test imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def one_thread():
    """Tiny models run fastest on one torch thread (and the test machine is shared)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
