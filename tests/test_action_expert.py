"""Action expert + flow matching: parity with the PyTorch port (loss with fixed t/ε, sampling with
fixed x0), the context K/V cache, categories, dropout, context mask, buffers, conversion, param
counts, bad inputs."""

import dataclasses
import functools
import math

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax.core import meta
from jaxpr_walk import primitive_inputs
from torch_reference.evo_head import (
    CategorySpecificLinear,
    EvoHead,
    FlowmatchingActionHead,
    velocity_loss,
)
from torch_to_flax.evo_head import (
    action_expert_variables_from_torch,
    action_expert_variables_to_torch,
)

from evojax.models.action_expert import (
    ActionExpert,
    ActionExpertConfig,
    SinusoidTable,
    sinusoid_buffers,
    sinusoid_table,
    time_to_index,
)
from evojax.models.flow_matching import (
    flow_matching_loss,
    reference_time_indices,
    sample_actions,
    sample_time,
)


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def torch_head(cfg: ActionExpertConfig, seed: int = 0) -> FlowmatchingActionHead:
    assert cfg.ff_dim == 4 * cfg.embed_dim  # the reference hard-codes FF = 4·E
    torch.manual_seed(seed)
    head = FlowmatchingActionHead(
        embed_dim=cfg.embed_dim,
        num_heads=cfg.num_heads,
        num_layers=cfg.num_layers,
        hidden_dim=cfg.hidden_dim,
        state_hidden_dim=cfg.state_hidden_dim,
        horizon=cfg.horizon,
        per_action_dim=cfg.per_action_dim,
        state_dim=cfg.state_dim,
        num_categories=cfg.num_categories,
        dropout=cfg.dropout,
    )
    with torch.no_grad():
        for name, p in head.named_parameters():
            if "norm" in name and name.endswith("weight"):
                p.uniform_(0.5, 1.5)  # non-trivial LayerNorm affine
            elif "norm" in name or name.endswith("in_proj_bias") or name.endswith("out_proj.bias"):
                p.normal_(0.0, 0.1)  # torch zero-initialises these
        for mod in head.modules():  # tame the reference's N(0, 1) category-specific weights
            if isinstance(mod, CategorySpecificLinear) and mod.num_categories > 1:
                mod.weight.mul_(mod.weight.shape[1] ** -0.5)
                mod.bias.mul_(0.1)
    return head.eval()


def convert(head: torch.nn.Module, cfg: ActionExpertConfig):
    sd = {k: v.detach().numpy() for k, v in head.state_dict().items()}
    variables, unused = action_expert_variables_from_torch(sd, cfg)
    assert unused == []
    return variables


B, S = 3, 7  # one batch/context shape for the tiny tests, so that compiled functions are reused


def inputs(cfg: ActionExpertConfig, b: int = B, s: int = S, seed: int = 0):
    rng = np.random.default_rng(seed)
    f = lambda *shape: rng.normal(size=shape).astype(np.float32)
    context, state, actions = (
        f(b, s, cfg.embed_dim),
        f(b, cfg.state_dim),
        np.tanh(f(b, cfg.horizon, cfg.per_action_dim)),
    )
    dim_mask = np.ones((b, cfg.per_action_dim), bool)
    dim_mask[0, -2:] = False  # sample 0 has padded action dims
    action_mask = np.broadcast_to(dim_mask[:, None], actions.shape).copy()
    actions = actions * action_mask  # padded targets are 0 (the dataset's zero padding)
    t = rng.uniform(0.02, 0.98, size=(b,)).astype(np.float32)
    noise = rng.uniform(-1, 1, size=actions.shape).astype(np.float32)
    x0 = rng.uniform(-1, 1, size=(b, cfg.action_dim)).astype(np.float32)
    return dict(
        context=context,
        state=state,
        actions=actions,
        action_mask=action_mask,
        dim_mask=dim_mask,
        t=t,
        noise=noise,
        x0=x0,
    )


T = lambda x: torch.from_numpy(np.asarray(x))
K = lambda seed: jax.random.key(
    seed, impl="rbg"
)  # random keys for the tests: much faster to compile on CPU


@functools.cache
def setup(cfg: ActionExpertConfig):
    """(torch head, converted variables, expert, jitted apply, jitted loss) for a config,
    built once."""
    head = torch_head(cfg)
    expert = ActionExpert(cfg)
    run = jax.jit(expert.apply, static_argnames=("method", "deterministic"))
    loss = jax.jit(
        functools.partial(flow_matching_loss, expert), static_argnames=("deterministic",)
    )
    return head, convert(head, cfg), expert, run, loss


def check_parity(cfg, b=B, s=S, num_steps=10, category_id=None, context_mask=None):
    head, variables, expert, run, loss_fn = setup(cfg)
    d = inputs(cfg, b, s)
    cat_t = None if category_id is None else T(category_id).long()
    cm_t = None if context_mask is None else T(context_mask)
    with torch.no_grad():
        pred_ref, noise_ref = head(
            T(d["context"]),
            T(d["state"]),
            T(d["actions"]),
            T(d["action_mask"]),
            cat_t,
            t=T(d["t"]),
            noise=T(d["noise"]),
            context_mask=cm_t,
        )
        loss_ref = velocity_loss(pred_ref, T(d["actions"]), noise_ref, T(d["action_mask"]))
        chunk_ref = head.get_action(
            T(d["context"]),
            T(d["state"]),
            T(d["dim_mask"]),
            cat_t,
            num_steps=num_steps,
            x0=T(d["x0"]),
            context_mask=cm_t,
        )
    loss, aux = loss_fn(
        variables,
        d["context"],
        d["state"],
        d["actions"],
        d["action_mask"],
        None,
        t=d["t"],
        noise=d["noise"],
        category_id=category_id,
        context_mask=context_mask,
        deterministic=True,
    )
    chunk = sample_actions(
        expert,
        variables,
        d["context"],
        d["state"],
        d["dim_mask"],
        x0=d["x0"],
        num_steps=num_steps,
        category_id=category_id,
        context_mask=context_mask,
    )
    errs = dict(
        pred=rel(aux["pred_velocity"], pred_ref),
        loss=rel(loss, loss_ref),
        chunk=rel(chunk, chunk_ref),
    )
    np.testing.assert_array_equal(aux["noise"], noise_ref.numpy())
    assert chunk.shape == (b, cfg.action_dim) and chunk.dtype == jnp.float32
    assert all(e <= 1e-5 for e in errs.values()), errs
    print(f"parity {cfg.embed_dim=} {cfg.num_categories=} {cfg.use_context_mask=}: {errs}")
    return variables, d


TINY = ActionExpertConfig.tiny()


def test_parity_tiny():
    check_parity(TINY, num_steps=50)


def test_parity_full_width():
    # E = 896, 8 heads, FF 3584, H = 50, D = 24 and the full MLPs;
    # one block and a short context for speed
    check_parity(ActionExpertConfig.full(num_layers=1), b=2, s=12, num_steps=4)


def test_parity_multi_category():
    cfg = ActionExpertConfig.tiny(num_categories=3)
    variables, d = check_parity(cfg, category_id=np.array([2, 0, 1], np.int32))
    *_, run, _ = setup(cfg)
    # the category actually selects different weights; a scalar id applies to every sample
    args = (d["context"], d["state"], d["actions"], d["t"])
    v0 = np.asarray(run(variables, *args, category_id=np.zeros(3, np.int32)))
    v1 = np.asarray(run(variables, *args, category_id=np.array([0, 1, 0], np.int32)))
    np.testing.assert_allclose(v0[[0, 2]], v1[[0, 2]], rtol=1e-6)
    assert not np.allclose(v0[1], v1[1])
    np.testing.assert_allclose(v0, run(variables, *args, category_id=0), rtol=1e-6)
    p = variables["params"]["mlp_head"]["fc1"]
    assert p["weight"].shape == (3, cfg.embed_dim, cfg.hidden_dim) and p["bias"].shape == (
        3,
        cfg.hidden_dim,
    )
    shapes = jax.eval_shape(ActionExpert(cfg).init, jax.random.key(0), *args)
    assert meta.unbox(shapes)["params"]["state_encoder"]["fc1"]["weight"].shape == (
        3,
        cfg.state_dim,
        cfg.state_hidden_dim,
    )


def test_parity_context_mask():
    cfg = ActionExpertConfig.tiny(use_context_mask=True)
    mask = np.ones((B, S), bool)
    mask[0, 4:] = False
    mask[1, :] = False  # only the state token remains
    variables, d = check_parity(cfg, context_mask=mask)
    *_, run, _ = setup(cfg)
    ctx2 = d["context"].copy()
    ctx2[0, 4:] += 3.0
    ctx2[1] -= 1.0
    a = run(variables, d["context"], d["state"], d["actions"], d["t"], context_mask=mask)
    b = run(variables, ctx2, d["state"], d["actions"], d["t"], context_mask=mask)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # switch off: the mask is ignored and every context token is attended to
    c = setup(TINY)[3](variables, ctx2, d["state"], d["actions"], d["t"], context_mask=mask)
    assert not np.allclose(b, c)


def test_cached_kv_equals_uncached():
    _, variables, _, run, _ = setup(TINY)
    d = inputs(TINY)
    full = run(variables, d["context"], d["state"], d["actions"], d["t"])
    kv = run(variables, d["context"], d["state"], method="encode_context")
    assert len(kv.keys) == TINY.num_layers and kv.keys[0].shape == (
        B,
        S + 1,
        TINY.num_heads,
        TINY.head_dim,
    )
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    close(full, run(variables, kv, d["actions"], d["t"], method="velocity"))
    other = run(
        variables, kv, d["noise"], d["t"][::-1], method="velocity"
    )  # the cache reused for another step
    close(other, run(variables, d["context"], d["state"], d["noise"], d["t"][::-1]))
    assert not np.allclose(other, full)
    # an explicit time index equals the t path
    idx = np.floor(d["t"] * np.float32(1000)).astype(np.int32)
    close(full, run(variables, kv, d["actions"], time_index=idx, method="velocity"))


def test_context_cache_padded_once_equals_unpadded():
    """The cuDNN layout (the K/V cache padded once to a length multiple, the padded keys never
    attended) on XLA attention: multiple 3 pads S+1 = 8 keys to 9 and the 5 action tokens to 6."""
    _, variables, expert, run, _ = setup(TINY)
    cfg_p = dataclasses.replace(TINY, context_pad_to=3)
    expert_p, run_p = ActionExpert(cfg_p), setup(cfg_p)[3]
    d = inputs(TINY)
    kv = run_p(variables, d["context"], d["state"], method="encode_context")
    assert kv.keys[0].shape == (B, 9, TINY.num_heads, TINY.head_dim) and kv.mask is None
    np.testing.assert_array_equal(kv.lengths, [S + 1] * B)
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    ref = run(variables, d["context"], d["state"], d["actions"], d["t"])
    close(run_p(variables, kv, d["actions"], d["t"], method="velocity"), ref)
    # whatever the padded rows hold, they are not attended (also on the training path with dropout)
    junk = lambda x: x.at[:, S + 1 :].set(50.0)
    kv_junk = kv._replace(keys=tuple(map(junk, kv.keys)), values=tuple(map(junk, kv.values)))
    close(run_p(variables, kv_junk, d["actions"], d["t"], method="velocity"), ref)
    train = lambda r, c: r(
        variables,
        c,
        d["actions"],
        d["t"],
        method="velocity",
        deterministic=False,
        rngs={"dropout": K(4)},
    )
    close(train(run_p, kv_junk), train(run_p, kv))
    assert not np.allclose(train(run_p, kv), ref)  # dropout did act
    chunk = lambda e: sample_actions(
        e, variables, d["context"], d["state"], d["dim_mask"], x0=d["x0"], num_steps=6
    )
    close(chunk(expert_p), chunk(expert))
    # one denoising step pads nothing but the 5 action tokens, once (not the queries in every block)
    step = jax.make_jaxpr(lambda kv_, x: run_p(variables, kv_, x, d["t"], method="velocity"))(
        kv, d["actions"]
    )
    assert primitive_inputs(step.jaxpr, "pad") == [(B, TINY.horizon, TINY.embed_dim)]
    # with the context mask the padded keys are masked instead
    cfg_m = ActionExpertConfig.tiny(use_context_mask=True)
    cfg_mp = dataclasses.replace(cfg_m, context_pad_to=3)
    mask = np.ones((B, S), bool)
    mask[0, 4:] = False
    kv_m = setup(cfg_mp)[3](
        variables, d["context"], d["state"], context_mask=mask, method="encode_context"
    )
    assert kv_m.lengths is None and kv_m.mask.shape == (B, 9) and not kv_m.mask[:, S + 1 :].any()
    close(
        setup(cfg_mp)[3](variables, kv_m, d["actions"], d["t"], method="velocity"),
        setup(cfg_m)[3](
            variables, d["context"], d["state"], d["actions"], d["t"], context_mask=mask
        ),
    )
    with pytest.raises(ValueError, match="context_pad_to"):
        ActionExpert(dataclasses.replace(TINY, context_pad_to=-1)).init(
            K(0), d["context"], d["state"], d["actions"], d["t"]
        )


def test_dropout_only_when_not_deterministic():
    _, variables, expert, run, loss_fn = setup(TINY)  # attention dropout 0.2
    d = inputs(TINY)
    args = (d["context"], d["state"], d["actions"], d["t"])
    det = run(variables, *args)
    np.testing.assert_array_equal(det, run(variables, *args, rngs={"dropout": K(5)}))
    d1 = run(variables, *args, deterministic=False, rngs={"dropout": K(1)})
    d2 = run(variables, *args, deterministic=False, rngs={"dropout": K(2)})
    assert not np.allclose(d1, det) and not np.allclose(d1, d2)
    with pytest.raises(flax.errors.InvalidRngError):  # the dropout rng is required in training mode
        run(variables, *args, deterministic=False)
    # the explicit training-path attention equals the fused one when (almost) nothing is dropped
    run_almost = setup(ActionExpertConfig.tiny(dropout=1e-9, use_context_mask=True))[3]
    mask = np.ones((B, S), bool)
    mask[0, 3:] = False
    np.testing.assert_allclose(
        run_almost(
            variables, *args, context_mask=mask, deterministic=False, rngs={"dropout": K(3)}
        ),
        run_almost(variables, *args, context_mask=mask),
        rtol=1e-5,
        atol=1e-6,
    )
    # the loss: deterministic=True never drops (equal to the parity-tested value), the default does
    kw = dict(t=d["t"], noise=d["noise"])
    l_det = loss_fn(
        variables, *args[:2], d["actions"], d["action_mask"], None, deterministic=True, **kw
    )[0]
    l_tr = loss_fn(variables, *args[:2], d["actions"], d["action_mask"], K(0), **kw)[0]
    assert float(l_det) != float(l_tr)


def test_loss_draws_t_and_noise_and_has_gradients():
    _, variables, _, _, loss_fn = setup(TINY)
    d = inputs(TINY)
    grad_fn = jax.jit(
        jax.value_and_grad(
            lambda p, r: loss_fn(
                {"params": p, "buffers": variables["buffers"]},
                d["context"],
                d["state"],
                d["actions"],
                d["action_mask"],
                r,
                deterministic=True,
            ),
            has_aux=True,
        )
    )
    (loss, aux), grads = grad_fn(variables["params"], K(7))
    assert np.isfinite(float(loss)) and float(loss) > 0
    assert np.all((aux["t"] >= 0.02) & (aux["t"] <= 0.98))
    n = np.asarray(aux["noise"])
    assert (
        np.all(n[~d["action_mask"]] == 0) and np.all((n >= -1) & (n < 1)) and np.abs(n).max() > 0.5
    )
    gnorm = sum(float(jnp.sum(jnp.square(g))) for g in jax.tree_util.tree_leaves(grads))
    assert np.isfinite(gnorm) and gnorm > 0
    # the loss is the squared error over the valid elements divided by their count
    pred, target = np.asarray(aux["pred_velocity"]), np.asarray(aux["target_velocity"])
    m = d["action_mask"].reshape(B, -1)
    np.testing.assert_allclose(float(loss), ((pred * m - target) ** 2).sum() / m.sum(), rtol=1e-5)
    # t ~ Beta(2, 2): mean 1/2, variance 1/20 (a uniform t would give 1/12)
    ts = np.asarray(sample_time(K(0), 20000))
    assert (
        abs(ts.mean() - 0.5) < 0.01
        and abs(ts.var() - 0.05) < 0.004
        and ts.min() >= 0.02
        and ts.max() <= 0.98
    )
    # the time_alpha / time_beta settings: Beta(1, 1.5) has mean 0.4, drawn inside the loss too
    ts = np.asarray(sample_time(K(0), 20000, alpha=1.0, beta=1.5))
    assert abs(ts.mean() - 0.4) < 0.01
    big = inputs(TINY)  # B samples: one t each; 64 draws of the loss's t
    drawn = np.concatenate(
        [
            np.asarray(
                loss_fn(
                    variables,
                    big["context"],
                    big["state"],
                    big["actions"],
                    big["action_mask"],
                    K(100 + i),
                    deterministic=True,
                    t_alpha=1.0,
                    t_beta=4.0,
                )[1]["t"]
            )
            for i in range(64 // B)
        ]
    )
    assert drawn.mean() < 0.35  # Beta(1, 4): mean 0.2 (Beta(2, 2): 0.5)


def test_bf16_compute_and_remat():
    cfg = ActionExpertConfig.tiny(dtype=jnp.bfloat16, remat="full")
    _, variables, expert, run, _ = setup(cfg)
    d = inputs(cfg)
    v16 = run(variables, d["context"], d["state"], d["actions"], d["t"])
    v32 = setup(TINY)[3](variables, d["context"], d["state"], d["actions"], d["t"])
    assert v16.dtype == jnp.bfloat16 and 0 < rel(v16, v32) < 3e-2
    chunk = sample_actions(
        expert, variables, d["context"], d["state"], d["dim_mask"], x0=d["x0"], num_steps=4
    )
    assert chunk.dtype == jnp.float32 and np.all(np.isfinite(chunk))


def test_unrolled_euler_loop_equals_rolled():
    _, variables, expert, _, _ = setup(TINY)
    d = inputs(TINY)
    go = lambda u: np.asarray(
        sample_actions(
            expert,
            variables,
            d["context"],
            d["state"],
            d["dim_mask"],
            x0=d["x0"],
            num_steps=6,
            unroll=u,
        )
    )
    rolled = go(1)
    np.testing.assert_allclose(go(True), rolled, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(
        go(4), rolled, rtol=1e-6, atol=1e-7
    )  # 6 steps, unroll 4: a remainder step
    assert np.abs(rolled - np.asarray(d["x0"])).max() > 1e-3  # the steps did move x


def test_time_indices_match_reference_arithmetic():
    np.testing.assert_array_equal(reference_time_indices(50), 20 * np.arange(50))
    np.testing.assert_array_equal(reference_time_indices(3), [0, 333, 666])
    for n in (7, 32, 64):
        np.testing.assert_array_equal(
            reference_time_indices(n), [int((k / n) * 1000) for k in range(n)]
        )
    t = np.array([0.02, 0.5371, 0.731, 0.98], np.float32)
    np.testing.assert_array_equal(
        time_to_index(jnp.asarray(t)), (torch.from_numpy(t) * 1000).long().numpy()
    )
    # bf16 (the reference under DeepSpeed): t and t·1000 are bf16-rounded before the floor
    tb = torch.from_numpy(t).to(torch.bfloat16)
    np.testing.assert_array_equal(
        time_to_index(jnp.asarray(t).astype(jnp.bfloat16)), (tb * 1000).long().numpy()
    )
    assert not np.array_equal(
        time_to_index(jnp.asarray(t).astype(jnp.bfloat16)), time_to_index(jnp.asarray(t))
    )


def test_buffers_formula_init_and_loading():
    head, variables, expert, run, _ = setup(TINY)
    e = TINY.embed_dim
    # torch's float32 exp is 1 ulp off numpy's for some frequencies,
    # which grows to ~1.5e-5 at p ~ 1000
    np.testing.assert_allclose(sinusoid_table(1000, e), head.time_pos_enc.pe[0].numpy(), atol=3e-5)
    np.testing.assert_allclose(
        sinusoid_table(TINY.horizon, e), head.action_encoder.pos_encoding.pe[0].numpy(), atol=1e-6
    )
    p, i = np.arange(1000)[:, None], np.arange(0, e, 2)[None, :]
    exact = np.stack(
        [np.sin(p * 10000.0 ** (-i / e)), np.cos(p * 10000.0 ** (-i / e))], -1
    ).reshape(1000, e)
    np.testing.assert_allclose(sinusoid_table(1000, e), exact, atol=1e-4)
    d = inputs(TINY)
    args = (d["context"], d["state"], d["actions"], d["t"])
    built = sinusoid_buffers(TINY)
    shapes = jax.eval_shape(expert.init, jax.random.key(0), *args)
    assert set(shapes) == {"params", "buffers"}
    assert jax.tree_util.tree_map(lambda x: x.shape, shapes["buffers"]) == jax.tree_util.tree_map(
        jnp.shape, built
    )
    table = SinusoidTable(TINY.num_time_positions, e)
    np.testing.assert_array_equal(
        table.init(jax.random.key(0))["buffers"]["pe"], built["time_pos_enc"]["pe"]
    )
    assert "params" not in table.init(jax.random.key(0))
    # loaded (e.g. bf16-rounded) tables are used instead of the formula
    rounded = jax.tree_util.tree_map(lambda x: x.astype(jnp.bfloat16).astype(jnp.float32), built)
    a = run({"params": variables["params"], "buffers": built}, *args)
    b = run({"params": variables["params"], "buffers": rounded}, *args)
    assert not np.array_equal(a, b)
    bad = {
        "time_pos_enc": built["time_pos_enc"],
        "action_encoder": {"pos_encoding": {"pe": jnp.zeros((4, e))}},
    }
    with pytest.raises(ValueError, match=r"pos_encoding/pe: expected shape \(5, 32\)"):
        run({"params": variables["params"], "buffers": bad}, *args)


def test_conversion_round_trip():
    for cfg in (TINY, ActionExpertConfig.tiny(num_categories=2)):
        sd = {
            "action_head." + k: v.detach().numpy() for k, v in torch_head(cfg).state_dict().items()
        }
        sd["embedder.other.weight"] = np.zeros(3, np.float32)
        variables, unused = action_expert_variables_from_torch(sd, cfg, prefix="action_head.")
        assert unused == []
        back = action_expert_variables_to_torch(variables, cfg, prefix="action_head.")
        assert back.keys() == {k for k in sd if k.startswith("action_head.")}
        for k, v in back.items():
            np.testing.assert_array_equal(v, sd[k], err_msg=k)
    with torch.device("meta"):  # shapes only
        full_sd = EvoHead().state_dict()  # the full-size port: the reference names
    for key in (
        "dpt_linear_film.proj_c.0.weight",
        "action_head.time_pos_enc.pe",
        "action_head.transformer_blocks.7.attn.in_proj_weight",
        "action_head.transformer_blocks.0.ff.2.bias",
        "action_head.mlp_head.fc1.linear.weight",
        "action_head.state_encoder.fc2.linear.bias",
        "action_head.action_encoder.W3.linear.weight",
        "action_head.action_encoder.pos_encoding.pe",
        "action_head.seq_pool_proj.weight",
        "action_head.norm_out.bias",
    ):
        assert key in full_sd, key
    full = ActionExpertConfig.full()
    fake = {
        k: np.zeros(tuple(v.shape), np.float32)
        for k, v in full_sd.items()
        if k.startswith("action_head.")
    }
    variables, unused = action_expert_variables_from_torch(fake, full, prefix="action_head.")
    assert unused == []
    ref = jax.eval_shape(
        ActionExpert(full).init,
        jax.random.key(0),
        jnp.zeros((1, 3, 896)),
        jnp.zeros((1, 24)),
        jnp.zeros((1, 50, 24)),
        jnp.zeros((1,)),
    )
    assert jax.tree_util.tree_map(lambda x: x.shape, variables) == jax.tree_util.tree_map(
        lambda x: x.shape, meta.unbox(ref)
    )
    fake["action_head.seq_pool_proj.weight"] = np.zeros((896, 44801), np.float32)
    with pytest.raises(ValueError, match="seq_pool_proj.weight"):
        action_expert_variables_from_torch(fake, full, prefix="action_head.")
    del fake["action_head.norm_out.weight"]
    with pytest.raises(KeyError, match="norm_out.weight"):
        action_expert_variables_from_torch(fake, full, prefix="action_head.")


def test_full_param_count():
    full = ActionExpertConfig.full()
    shapes = jax.eval_shape(
        ActionExpert(full).init,
        jax.random.key(0),
        jnp.zeros((1, 1024, 896)),
        jnp.zeros((1, 24)),
        jnp.zeros((1, 50, 24)),
        jnp.zeros((1,)),
    )
    count = lambda tree: sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree))
    p = shapes["params"]
    assert count(p) == 122_029_360
    assert sum(count(p[f"transformer_blocks_{i}"]) for i in range(8)) == 77_163_520
    assert count(p["seq_pool_proj"]) == 40_141_696 and count(p["mlp_head"]) == 2_148_528
    assert count(p["state_encoder"]) == 944_000 and count(p["action_encoder"]) == 1_629_824
    assert count(shapes["buffers"]) == 940_800
    out = jax.eval_shape(
        lambda v: sample_actions(
            ActionExpert(full),
            v,
            jnp.zeros((2, 1024, 896)),
            jnp.zeros((2, 24)),
            jnp.ones((2, 24), bool),
            jax.random.key(0),
        ),
        meta.unbox(shapes),
    )
    assert out.shape == (2, 1200) and out.dtype == jnp.float32


def test_sampler_batch_sizes_and_masking():
    _, variables, expert, _, _ = setup(TINY)
    d = inputs(TINY)
    h, dd = TINY.horizon, TINY.per_action_dim
    sample = lambda **k: np.asarray(
        sample_actions(
            expert,
            variables,
            **{
                **dict(
                    context=d["context"], state=d["state"], action_mask=d["dim_mask"], x0=d["x0"]
                ),
                **k,
            },
        )
    )  # 50 steps
    three = sample()
    # batch 1 (with the (B, H, D) mask form) gives sample 0 of batch 3
    full_mask = np.broadcast_to(d["dim_mask"][:, None], (B, h, dd))
    one = sample(
        context=d["context"][:1], state=d["state"][:1], action_mask=full_mask[:1], x0=d["x0"][:1]
    )
    np.testing.assert_allclose(one[0], three[0], rtol=1e-5, atol=1e-6)
    # the velocity only sees x ⊙ mask: start values in padded dims do not change the valid dims
    x0b = d["x0"].copy().reshape(B, h, dd)
    x0b[0, :, -2:] += 0.7
    moved = sample(x0=x0b.reshape(B, -1)).reshape(B, h, dd)
    ref = three.reshape(B, h, dd)
    np.testing.assert_allclose(moved[0, :, :-2], ref[0, :, :-2], rtol=1e-6)
    np.testing.assert_allclose(
        moved[0, :, -2:] - ref[0, :, -2:], 0.7, rtol=1e-5
    )  # unmasked, as the reference
    drawn = sample(x0=None, rng=K(1), mask_output=True)
    assert drawn.shape == (B, TINY.action_dim) and not np.allclose(drawn, three)
    assert np.all(drawn.reshape(B, h, dd)[0, :, -2:] == 0) and np.all(
        drawn.reshape(B, h, dd)[1:] != 0
    )


def test_bad_inputs():
    _, variables, expert, run, _ = setup(TINY)
    d = inputs(TINY)
    ap = lambda *a, **k: run(variables, *a, **k)
    ctx, st, act, t = d["context"], d["state"], d["actions"], d["t"]
    with pytest.raises(ValueError, match=r"context: expected shape \(B, S, 32\)"):
        ap(ctx[..., :8], st, act, t)
    with pytest.raises(ValueError, match=r"state: expected shape \(3, 6\)"):
        ap(ctx, st[:, :3], act, t)
    with pytest.raises(ValueError, match=r"noisy_actions: expected shape \(3, 5, 3\)"):
        ap(ctx, st, act.reshape(B, -1), t)
    with pytest.raises(ValueError, match=r"t: expected shape \(3,\)"):
        ap(ctx, st, act, t[:1])
    with pytest.raises(ValueError, match="exactly one of t"):
        ap(ctx, st, act, t, time_index=np.zeros(B, np.int32))
    with pytest.raises(ValueError, match="exactly one of t"):
        ap(ctx, st, act)
    with pytest.raises(ValueError, match="t: expected floats"):
        ap(ctx, st, act, np.zeros(B, np.int32))
    with pytest.raises(ValueError, match="category_id: expected integer"):
        ap(ctx, st, act, t, category_id=np.zeros(B, np.float32))
    with pytest.raises(ValueError, match=r"category_id: expected shape \(3,\)"):
        ap(ctx, st, act, t, category_id=np.zeros(B + 1, np.int32))
    kv = ap(ctx, st, method="encode_context")
    with pytest.raises(ValueError, match="kv: expected 2 blocks"):
        ap(kv._replace(keys=kv.keys[:1]), act, t, method="velocity")
    masked = setup(ActionExpertConfig.tiny(use_context_mask=True))[3]
    with pytest.raises(ValueError, match=r"context_mask: expected shape \(3, 7\)"):
        masked(variables, ctx, st, act, t, context_mask=np.ones((B, S + 1), bool))
    with pytest.raises(ValueError, match="divisible"):
        jax.eval_shape(
            ActionExpert(ActionExpertConfig.tiny(num_heads=5)).init,
            jax.random.key(0),
            ctx,
            st,
            act,
            t,
        )
    loss = lambda **k: flow_matching_loss(
        expert,
        variables,
        **{
            **dict(
                context=ctx,
                state=st,
                actions=act,
                action_mask=d["action_mask"],
                rng=jax.random.key(0),
            ),
            **k,
        },
    )
    with pytest.raises(ValueError, match=r"action_mask: expected shape \(3, 5, 3\)"):
        loss(action_mask=d["dim_mask"])
    with pytest.raises(ValueError, match=r"noise: expected shape \(3, 5, 3\)"):
        loss(noise=d["noise"][:, :2])
    with pytest.raises(ValueError, match=r"t: expected shape \(3,\)"):
        loss(t=t[:, None])
    with pytest.raises(ValueError, match="rng"):
        loss(rng=None, t=t)
    with pytest.raises(ValueError, match=r"actions: expected shape \(B, H, D\)"):
        loss(actions=act.reshape(B, -1))
    with pytest.raises(ValueError, match=r"state: expected shape \(3, state_dim\)"):
        loss(state=st[:2])
    sample = lambda **k: sample_actions(
        expert,
        variables,
        **{
            **dict(
                context=ctx, state=st, action_mask=d["dim_mask"], rng=jax.random.key(0), num_steps=2
            ),
            **k,
        },
    )
    with pytest.raises(ValueError, match=r"x0: expected shape \(3, 15\)"):
        sample(x0=d["x0"][:, :4])
    with pytest.raises(ValueError, match=r"action_mask: expected shape \(3, 3\) or \(3, 5, 3\)"):
        sample(action_mask=d["dim_mask"][:, :2])
    with pytest.raises(ValueError, match="rng"):
        sample(rng=None)
    with pytest.raises(ValueError, match="num_steps"):
        sample(num_steps=0)
