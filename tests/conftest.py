"""Test configuration: one torch thread (the machines are 2-core and shared; see BENCHMARKS.md)."""

from __future__ import annotations

import torch

torch.set_num_threads(1)
