"""Param trees of an `EvoDepthConfig` and the tensor helpers under every reader and writer of
weights (checkpoint.py, convert/, training/); imports only evojax.models.

Two forms of the same variables:
  nested  {'params': {...}, 'buffers': {...}} in a config's layout: a tower that scans holds its
          blocks as one `layers` subtree whose leaves gain a leading (num_layers,) axis
  flat    {'params/vlm/...': array, 'buffers/action_head/...': array} in the unrolled layout
          (`layers_0`, `layers_1`, ...), whatever the config scans
`evojax_shapes(cfg)` -> flat {path: (shape, dtype)} without compute; `flatten` / `nest` convert
between the forms; `reading(path)` names the file in any error raised while reading it;
`import_torch`, `torch_to_numpy`, `numpy_to_torch`: torch tensors <-> numpy arrays of the same
dtype (bf16 through ml_dtypes.bfloat16), torch imported only when called.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import warnings
from collections.abc import Mapping

import jax
import ml_dtypes
import numpy as np
from flax import traverse_util
from flax.core import meta

from evojax.models.evo_depth import init_variables
from evojax.models.stack import stack_layer_params, unstack_layer_params

# ------------------------------------------------------------------------------------ files


@contextlib.contextmanager
def reading(path: str):
    """Re-raises any error of the code inside (a truncated or corrupt file) as ValueError naming
    `path`."""
    try:
        yield
    except Exception as e:
        if isinstance(e, ValueError) and str(path) in str(e):
            raise
        raise ValueError(
            f"{path}: cannot read it ({type(e).__name__}: {str(e)[:300]}); truncated or corrupt?"
        ) from e


# ------------------------------------------------------------------------------------ torch tensors


def import_torch():
    """The torch module; ImportError saying how to install it when it is missing."""
    try:
        import torch
    except ImportError as e:  # pragma: no cover - torch is installed in the dev venv
        raise ImportError(
            "reading or writing .pt checkpoints needs PyTorch: pip install torch (CPU is enough)"
        ) from e
    return torch


def torch_to_numpy(t) -> np.ndarray:
    """torch tensor -> numpy without changing dtype (bf16 -> ml_dtypes.bfloat16, via a bit view)."""
    torch = import_torch()
    t = t.detach().cpu()
    if t.dtype == torch.bfloat16:
        return t.contiguous().view(torch.int16).numpy().view(ml_dtypes.bfloat16)
    return t.numpy()


def numpy_to_torch(a: np.ndarray):
    """numpy -> torch sharing memory (read-only arrays too: the result is only serialized)."""
    torch = import_torch()
    a = np.ascontiguousarray(a)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        if a.dtype.name == "bfloat16":
            return torch.from_numpy(a.view(np.int16)).view(torch.bfloat16)
        return torch.from_numpy(a)


# ------------------------------------------------------------------------------------ param trees


def evojax_shapes(cfg) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Flat {'params/...': (shape, dtype)} of `cfg` in the unrolled layer layout (no compute)."""
    return dict(_evojax_shapes(unrolled(cfg)))


@functools.lru_cache(maxsize=16)
def _evojax_shapes(cfg) -> tuple:
    tree = meta.unbox(jax.eval_shape(lambda: init_variables(cfg, jax.random.key(0), 1)))
    flat = traverse_util.flatten_dict(tree, sep="/")
    return tuple((k, (tuple(v.shape), np.dtype(v.dtype))) for k, v in flat.items())


def unrolled(cfg):
    """`cfg` with unrolled (per-layer) param layout everywhere."""
    b = cfg.backbone
    return dataclasses.replace(
        cfg,
        backbone=dataclasses.replace(
            b,
            vision=dataclasses.replace(b.vision, scan_layers=False),
            lm=dataclasses.replace(b.lm, scan_layers=False),
        ),
    )


_STACKED = (("params/vlm/vision/vision_model", "vision"), ("params/vlm/language_model", "lm"))


def nest(flat: Mapping[str, np.ndarray], cfg) -> dict:
    """Flat unrolled leaves -> nested variables in `cfg`'s layout
    (layers stacked where it scans)."""
    tree = traverse_util.unflatten_dict({tuple(k.split("/")): v for k, v in flat.items()})
    for path, which in _STACKED:
        sub = getattr(cfg.backbone, which)
        node = tree
        keys = path.split("/")
        for k in keys[:-1]:
            node = node.get(k, {})
        if sub.scan_layers and keys[-1] in node:
            node[keys[-1]] = stack_layer_params(node[keys[-1]])
    return tree


def flatten(variables, cfg) -> dict[str, np.ndarray]:
    """Nested variables (either layout) -> flat unrolled {'params/...': numpy array}."""
    tree = jax_tree_to_dict(meta.unbox(variables))
    for path, _which in _STACKED:
        node = tree
        keys = path.split("/")
        for k in keys[:-1]:
            node = node.get(k, {})
        if keys[-1] in node and "layers" in node[keys[-1]]:
            node[keys[-1]] = unstack_layer_params(node[keys[-1]])
    flat = traverse_util.flatten_dict(tree, sep="/")
    return {k: np.asarray(v) for k, v in flat.items()}


def jax_tree_to_dict(tree):
    """Nested Mappings (FrozenDicts included) as plain dicts; other leaves as they are."""
    if isinstance(tree, Mapping):
        return {k: jax_tree_to_dict(v) for k, v in tree.items()}
    return tree
