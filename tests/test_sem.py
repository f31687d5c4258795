"""SEM (dpt_linear_film): parity with the PyTorch port, per-sample view masking,
FiLM modes, conversion."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from torch_reference.evo_head import DPTLinearFilM, sem_per_sample
from torch_to_flax.evo_head import sem_params_from_torch, sem_params_to_torch

from evojax.models.sem import SEM, SEMConfig, apply_film


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def torch_sem(cfg: SEMConfig, seed: int = 0) -> DPTLinearFilM:
    torch.manual_seed(seed)
    film = DPTLinearFilM(cfg.in_dim, cfg.embed_dim)
    with (
        torch.no_grad()
    ):  # non-trivial LayerNorm affine so that the scale/bias mapping is exercised
        film.norm.weight.uniform_(0.5, 1.5)
        film.norm.bias.normal_(0.0, 0.1)
    return film.eval()


def state_dict(module: torch.nn.Module) -> dict:
    return {k: v.detach().numpy() for k, v in module.state_dict().items()}


# one sample with two valid views, one with none (falls back to all views), one with a single view
VIEW_MASK = np.array([[True, False, True], [False, False, False], [False, True, False]])


@pytest.mark.parametrize("cfg,tokens", [(SEMConfig.tiny(), 5), (SEMConfig.full(), 6)])
def test_parity_with_torch_port(cfg, tokens):
    film = torch_sem(cfg)
    params, unused = sem_params_from_torch(state_dict(film), cfg)
    assert unused == []
    z = np.random.default_rng(1).normal(size=(3, 3, tokens, cfg.in_dim)).astype(np.float32)
    g_ref, b_ref = sem_per_sample(film, torch.from_numpy(z), torch.from_numpy(VIEW_MASK))
    g, b = jax.jit(SEM(cfg).apply)({"params": params}, z, VIEW_MASK)
    assert g.shape == b.shape == (3, cfg.embed_dim)
    assert rel(g, g_ref.detach()) <= 1e-5 and rel(b, b_ref.detach()) <= 1e-5
    h = np.random.default_rng(2).normal(size=(3, 7, cfg.embed_dim)).astype(np.float32)
    fused_ref = torch.from_numpy(h) * g_ref[:, None] + b_ref[:, None]  # the reference apply_film
    assert rel(apply_film(jnp.asarray(h), g, b), fused_ref.detach()) <= 1e-5


def test_invalid_views_are_ignored():
    cfg = SEMConfig.tiny()
    variables = SEM(cfg).init(
        jax.random.key(0), jnp.zeros((1, 3, 4, cfg.in_dim)), jnp.ones((1, 3), bool)
    )
    z = np.random.default_rng(0).normal(size=(3, 3, 4, cfg.in_dim)).astype(np.float32)
    z2 = z.copy()
    z2[0, 1] += 5.0  # invalid view of sample 0
    z2[2, 0] -= 3.0  # invalid view of sample 2
    apply = jax.jit(SEM(cfg).apply)
    out, out2 = apply(variables, z, VIEW_MASK), apply(variables, z2, VIEW_MASK)
    np.testing.assert_array_equal(out[0][0], out2[0][0])
    np.testing.assert_array_equal(out[1][2], out2[1][2])
    z3 = z.copy()
    z3[1, 2] += 1.0  # sample 1 has no valid view: every view counts
    assert not np.allclose(apply(variables, z3, VIEW_MASK)[0][1], out[0][1])
    # the pooling is per sample: the other samples do not move
    np.testing.assert_array_equal(apply(variables, z3, VIEW_MASK)[0][0], out[0][0])


def test_one_plus_mode_is_identity_at_init():
    cfg = SEMConfig.tiny(film_mode="one_plus")
    sem = SEM(cfg)
    z = jax.random.normal(jax.random.key(1), (2, 3, 4, cfg.in_dim))
    variables = sem.init(jax.random.key(0), z, jnp.ones((2, 3), bool))
    g, b = sem.apply(variables, z, jnp.ones((2, 3), bool))
    np.testing.assert_array_equal(g, 0.0)
    np.testing.assert_array_equal(b, 0.0)
    h = jax.random.normal(jax.random.key(2), (2, 5, cfg.embed_dim))
    np.testing.assert_array_equal(sem.apply(variables, h, g, b, method="film"), h)
    g2, b2 = jnp.full((2, cfg.embed_dim), 0.5), jnp.full((2, cfg.embed_dim), -1.0)
    np.testing.assert_allclose(apply_film(h, g2, b2, "one_plus"), h * 1.5 - 1.0, rtol=1e-6)
    np.testing.assert_allclose(apply_film(h, g2, b2, "reference"), h * 0.5 - 1.0, rtol=1e-6)
    # the default (reference) mode keeps PyTorch's default init, so gamma is not zero
    ref = SEM(SEMConfig.tiny())
    g3, _ = ref.apply(
        ref.init(jax.random.key(0), z, jnp.ones((2, 3), bool)), z, jnp.ones((2, 3), bool)
    )
    assert float(jnp.abs(g3).max()) > 0


def test_full_param_count():
    shapes = jax.eval_shape(
        lambda: SEM(SEMConfig.full()).init(
            jax.random.key(0), jnp.zeros((1, 3, 4, 1536)), jnp.ones((1, 3), bool)
        )
    )
    assert sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(shapes["params"])) == 2_986_368


def test_conversion_round_trip_and_errors():
    cfg = SEMConfig.tiny()
    sd = {"embedder.dpt_linear_film." + k: v for k, v in state_dict(torch_sem(cfg)).items()}
    params, unused = sem_params_from_torch(sd, cfg, prefix="embedder.dpt_linear_film.")
    assert unused == []
    back = sem_params_to_torch(params, prefix="embedder.dpt_linear_film.")
    assert back.keys() == sd.keys()
    for k in sd:
        np.testing.assert_array_equal(back[k], sd[k])
    with pytest.raises(KeyError, match="proj_c.0.weight"):
        sem_params_from_torch(
            {k: v for k, v in sd.items() if "proj_c" not in k},
            cfg,
            prefix="embedder.dpt_linear_film.",
        )
    bad = dict(sd)
    bad["embedder.dpt_linear_film.proj.weight"] = np.zeros(
        (cfg.embed_dim, cfg.in_dim + 1), np.float32
    )
    with pytest.raises(ValueError, match="proj.weight"):
        sem_params_from_torch(bad, cfg, prefix="embedder.dpt_linear_film.")


def test_bad_inputs():
    cfg = SEMConfig.tiny()
    sem = SEM(cfg)
    variables = sem.init(
        jax.random.key(0), jnp.zeros((1, 2, 3, cfg.in_dim)), jnp.ones((1, 2), bool)
    )
    with pytest.raises(ValueError, match=r"z: expected shape \(B, V, T, 24\)"):
        sem.apply(variables, jnp.zeros((1, 2, 3, cfg.in_dim + 1)), jnp.ones((1, 2), bool))
    with pytest.raises(ValueError, match="z: expected"):
        sem.apply(variables, jnp.zeros((2, 3, cfg.in_dim)), jnp.ones((1, 2), bool))
    with pytest.raises(ValueError, match=r"view_mask: expected shape \(1, 2\)"):
        sem.apply(variables, jnp.zeros((1, 2, 3, cfg.in_dim)), jnp.ones((1, 3), bool))
    with pytest.raises(ValueError, match="film_mode"):
        SEM(SEMConfig.tiny(film_mode="plus")).init(
            jax.random.key(0), jnp.zeros((1, 2, 3, 24)), jnp.ones((1, 2))
        )
    h = jnp.zeros((2, 4, cfg.embed_dim))
    with pytest.raises(ValueError, match=r"gamma: expected shape \(2, 16\)"):
        apply_film(h, jnp.zeros((2, 1, cfg.embed_dim)), jnp.zeros((2, cfg.embed_dim)))
    with pytest.raises(ValueError, match="beta"):
        apply_film(h, jnp.zeros((2, cfg.embed_dim)), jnp.zeros((3, cfg.embed_dim)))
    with pytest.raises(ValueError, match="h: expected"):
        apply_film(h[0], jnp.zeros((2, cfg.embed_dim)), jnp.zeros((2, cfg.embed_dim)))
    with pytest.raises(ValueError, match="mode"):
        apply_film(h, jnp.zeros((2, cfg.embed_dim)), jnp.zeros((2, cfg.embed_dim)), "film")
