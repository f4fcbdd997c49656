"""Test-wide settings: one torch thread (small networks run fastest on one core, and results
do not depend on the thread count)."""

import torch

torch.set_num_threads(1)
