"""The train step on a toy model: its updates equal plain optax on the trainable subtree, the
optimizer state holds nothing for frozen leaves, and no weight gradient is computed for a frozen
param."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxpr_walk import equations

from evojax.training import freeze
from evojax.training.optimizer import decays, lr_schedule, make_optimizer
from evojax.training.train_step import init_train_state, make_train_step

# x (B, 5) -> enc (5, 4) -> mid (4, 3) -> head (3, 2): distinct kernel shapes, so a weight gradient
# is recognisable in a jaxpr by its output shape.
TABLE = ((r"^mid/", freeze.FROZEN), (r".*", freeze.TRAINABLE))
OPT = dict(lr=3e-2, warmup_steps=2, max_steps=10, weight_decay=0.1, b1=0.9, b2=0.99, eps=1e-8)
CLIP = 0.05  # below the toy's gradient norms: the clip is active


def toy_params():
    k = jax.random.split(jax.random.key(0), 6)
    return {
        "enc": {"kernel": jax.random.normal(k[0], (5, 4)), "bias": jax.random.normal(k[1], (4,))},
        "mid": {"kernel": jax.random.normal(k[2], (4, 3)), "bias": jax.random.normal(k[3], (3,))},
        "head": {
            "kernel": jax.random.normal(k[4], (3, 2)),
            "norm": {"scale": jax.random.normal(k[5], (2,))},
        },
    }


def toy_loss(variables, batch, rng):
    p = variables["params"]
    h = jnp.tanh(batch["x"] @ p["enc"]["kernel"] + p["enc"]["bias"])
    h = jnp.tanh(h @ p["mid"]["kernel"].astype(h.dtype) + p["mid"]["bias"].astype(h.dtype))
    y = (h @ p["head"]["kernel"]) * p["head"]["norm"]["scale"]
    noise = 1e-3 * jax.random.normal(rng, y.shape)  # the step's RNG reaches the loss
    return jnp.mean((y + noise - batch["y"]) ** 2), {}


def toy_batch(i):
    k1, k2 = jax.random.split(jax.random.key(100 + i))
    return {"x": jax.random.normal(k1, (8, 5)), "y": jax.random.normal(k2, (8, 2))}


def masked_leaves(tree):
    is_masked = lambda x: isinstance(x, optax.MaskedNode)
    return [x for x in jax.tree_util.tree_leaves(tree, is_leaf=is_masked) if is_masked(x)]


def test_updates_equal_plain_optax_on_the_trainable_subtree():
    """3 steps of the step (labels from a freeze table, frozen part in bf16) == optax.chain(clip,
    adamw) applied by hand to the trainable subtree alone, with the same loss, RNG and batches."""
    params = toy_params()
    labels = freeze.label_params(params, TABLE)
    tx = make_optimizer(labels, clip_norm=CLIP, **OPT)
    seed = jax.random.key(7)
    step = jax.jit(make_train_step(toy_loss, tx, seed))
    state = init_train_state({"params": params}, labels, tx, frozen_dtype=jnp.bfloat16)
    frozen0 = jax.device_get(state.frozen)

    ref_tx = optax.chain(
        optax.clip_by_global_norm(CLIP),
        optax.adamw(
            lr_schedule(OPT["lr"], OPT["warmup_steps"], OPT["max_steps"]),
            b1=OPT["b1"],
            b2=OPT["b2"],
            eps=OPT["eps"],
            weight_decay=OPT["weight_decay"],
            mask=lambda p: jax.tree_util.tree_map_with_path(decays, p),
        ),
    )
    ref = {k: params[k] for k in ("enc", "head")}
    mid = jax.tree_util.tree_map(lambda x: x.astype(jnp.bfloat16), params["mid"])
    ref_opt = ref_tx.init(ref)

    @jax.jit
    def ref_step(ref, ref_opt, batch, rng):
        loss_of = lambda t: toy_loss({"params": dict(t, mid=mid)}, batch, rng)[0]
        loss, grads = jax.value_and_grad(loss_of)(ref)
        updates, ref_opt = ref_tx.update(grads, ref_opt, ref)
        return optax.apply_updates(ref, updates), ref_opt, loss, optax.tree.norm(grads)

    for i in range(3):
        batch = toy_batch(i)
        ref, ref_opt, loss, gnorm = ref_step(ref, ref_opt, batch, jax.random.fold_in(seed, i))
        state, m = step(state, batch)
        assert bool(m["finite"]) and int(state.step) == i + 1
        np.testing.assert_allclose(m["loss"], loss, rtol=1e-6)
        np.testing.assert_allclose(m["grad_norm"], gnorm, rtol=1e-6)
        got = {k: state.trainable[k] for k in ("enc", "head")}
        for (path, a), b in zip(
            jax.tree_util.tree_flatten_with_path(got)[0], jax.tree_util.tree_leaves(ref)
        ):
            err = np.linalg.norm(np.asarray(a) - b) / np.linalg.norm(b)
            assert err <= 1e-6, (i, freeze.path_str(path), err)
    assert not np.allclose(state.trainable["head"]["kernel"], params["head"]["kernel"])
    assert float(m["grad_norm"]) > CLIP  # the clip was active

    # frozen: bitwise constant in its own dtype, absent from the trainable tree and the optimizer
    for a, b in zip(jax.tree_util.tree_leaves(frozen0), jax.tree_util.tree_leaves(state.frozen)):
        assert b.dtype == jnp.bfloat16
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert len(masked_leaves(state.trainable["mid"])) == 2
    assert jax.tree_util.tree_leaves(state.trainable["mid"]) == []
    n_trainable = sum(x.size for x in jax.tree_util.tree_leaves(state.trainable))
    n_opt = sum(x.size for x in jax.tree_util.tree_leaves(state.opt_state))
    assert n_opt == 2 * n_trainable + 2  # mu, nu and two step counts (adam's, the schedule's)
    for key in ("mu", "nu"):
        ((_, moments),) = optax.tree_utils.tree_get_all_with_path(state.opt_state, key)
        assert jax.tree_util.tree_leaves(moments["mid"]) == [] and masked_leaves(moments["mid"])
    frozen_branch = state.opt_state.inner_states[freeze.FROZEN]
    assert jax.tree_util.tree_leaves(frozen_branch) == []
    assert isinstance(frozen_branch.inner_state, optax.EmptyState)
    # the variables the model sees: the full tree, the frozen part in its dtype
    v = state.variables()["params"]
    assert jax.tree_util.tree_structure(v) == jax.tree_util.tree_structure(params)
    assert v["mid"]["kernel"].dtype == jnp.bfloat16 and v["enc"]["kernel"].dtype == jnp.float32


def dot_output_shapes(closed_jaxpr) -> list[tuple[int, ...]]:
    """Output shapes of every dot_general in a jaxpr, nested jaxprs (jit, scan, remat) included."""
    return [
        tuple(e.outvars[0].aval.shape)
        for e in equations(closed_jaxpr.jaxpr)
        if e.primitive.name == "dot_general"
    ]


def dot_output_shapes_of_step(table) -> list[tuple[int, ...]]:
    params = toy_params()
    labels = freeze.label_params(params, table)
    tx = make_optimizer(labels, clip_norm=CLIP, **OPT)
    state = init_train_state({"params": params}, labels, tx)
    step = make_train_step(toy_loss, tx, jax.random.key(0))
    return dot_output_shapes(jax.make_jaxpr(step)(state, toy_batch(0)))


def test_no_weight_gradient_for_frozen_params():
    """With `mid` frozen the step's jaxpr has no dot_general producing the (4, 3) `mid/kernel`
    gradient (in either layout); the activation gradient through `mid` is still there (`enc` before
    it trains). With everything trainable there is exactly one such dot_general more."""
    mid_grad = lambda shapes: sum(s in ((4, 3), (3, 4)) for s in shapes)
    frozen_mid = dot_output_shapes_of_step(TABLE)
    all_trainable = dot_output_shapes_of_step(((r".*", freeze.TRAINABLE),))
    assert mid_grad(frozen_mid) == 0 and mid_grad(all_trainable) == 1
    assert (8, 4) in frozen_mid[3:]  # backward: the gradient w.r.t. enc's output, through mid
    assert len(all_trainable) == len(frozen_mid) + 1
