"""Shared test settings: one torch thread for every test (restored afterwards, since some
commands under test set their own), as the suite's models are tiny and torch's default of
one thread per core oversubscribes a small machine that runs other jobs."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
