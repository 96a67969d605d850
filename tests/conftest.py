"""Shared test settings: small thread counts so the suite behaves the same on a busy 2-core machine."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "2")
# Passive OpenMP waits: spinning threads starve each other on a busy 2-core machine (measured ~10x
# slower 2-thread decoding under load). Read when torch loads OpenMP, so it precedes the import.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch  # noqa: E402

torch.set_num_threads(2)
