"""Shared test settings: one torch thread, since the suite's models are tiny and torch's
default of one thread per core oversubscribes a small machine that runs other jobs."""

import torch

torch.set_num_threads(1)
