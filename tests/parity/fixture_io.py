"""Writes PyTorch parity fixtures: one folder per case under tests/parity/fixtures/, one float64 .npy per
tensor, read back by tests/parity/fixture.hpp. Run generators with Debian's interpreter:
    /usr/bin/python3 tests/parity/gen_<area>.py
"""
import json
import os

import numpy as np
import torch

# FCM_FIXTURES_OUT redirects the output (check_fresh.py regenerates into a scratch folder and compares).
FIXTURES = os.environ.get("FCM_FIXTURES_OUT") or os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures")


def save_case(name, tensors, meta=None):
    """tensors: dict name -> torch.Tensor or numpy array (written as float64, or int64 for integer data)."""
    folder = os.path.join(FIXTURES, name)
    os.makedirs(folder, exist_ok=True)
    for old in os.listdir(folder):
        os.remove(os.path.join(folder, old))
    for key, value in tensors.items():
        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
        value = np.asarray(value)
        value = value.astype(np.int64) if np.issubdtype(value.dtype, np.integer) else value.astype(np.float64)
        np.save(os.path.join(folder, key + ".npy"), np.ascontiguousarray(value))
    with open(os.path.join(folder, "meta.json"), "w") as f:
        json.dump(meta or {}, f, indent=1, sort_keys=True)


def grads_of(module, prefix=""):
    """Parameter gradients keyed like the C++ hierarchical names, with 'grad.' in front."""
    return {"grad." + prefix + n: p.grad for n, p in module.named_parameters() if p.grad is not None}


def params_of(module, prefix=""):
    return {"param." + prefix + n: p for n, p in module.named_parameters()}
