"""The action head is one config value: a second head, defined here against the interface of
`evojax.models.action_head`, is chosen by `config.model.action_head`, trains a step through the
Trainer and comes back from the checkpoint it writes."""

import dataclasses
import os
import sys
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evojax.models import action_head as heads
from evojax.models.action_head import head_setting
from evojax.models.layers import Dense

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclasses.dataclass(frozen=True)
class PooledHeadConfig:
    """A head that mean-pools the context: no attention, so nothing of `ActionExpert` in it."""

    embed_dim: int = 32
    hidden_dim: int = 16
    horizon: int = head_setting("horizon", 50)
    per_action_dim: int = head_setting("per_action_dim", 24)
    state_dim: int = head_setting("state_dim", 24)
    use_context_mask: bool = head_setting("use_context_mask", False)
    num_time_positions: int = 1000
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    def build(self):
        return PooledHead(self)


class PooledHead(nn.Module):
    """cache (B, F) = W_c·mean(context) + W_s·state; v = W_o·gelu(cache + W_a·x + sin/cos(t))."""

    config: PooledHeadConfig

    def setup(self):
        c = self.config
        kw = dict(dtype=c.dtype, param_dtype=c.param_dtype)
        self.context_proj = Dense(c.hidden_dim, ("embed", "hidden"), **kw)
        self.state_proj = Dense(c.hidden_dim, ("state", "hidden"), **kw)
        self.action_proj = Dense(c.hidden_dim, ("action_out", "hidden"), **kw)
        self.out = Dense(c.horizon * c.per_action_dim, ("hidden", "action_out"), **kw)
        half = c.hidden_dim // 2
        self.time_freqs = self.variable(
            "buffers", "time_freqs", lambda: jnp.arange(1.0, half + 1.0, dtype=jnp.float32)
        )

    def encode_context(self, context, state, category_id=None, context_mask=None):
        w = jnp.ones(context.shape[:2]) if context_mask is None else context_mask.astype(float)
        pooled = (context * w[..., None]).sum(1) / jnp.maximum(w.sum(1), 1.0)[:, None]
        return self.context_proj(pooled) + self.state_proj(state)

    def velocity(
        self, cache, noisy_actions, t=None, *, time_index=None, category_id=None, deterministic=True
    ):
        b = noisy_actions.shape[0]
        if t is None:
            t = time_index.astype(jnp.float32) / self.config.num_time_positions
        angle = jnp.asarray(t, jnp.float32)[:, None] * self.time_freqs.value
        time_emb = jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], -1)
        h = cache + self.action_proj(noisy_actions.reshape(b, -1)) + time_emb
        return self.out(nn.gelu(h))

    def __call__(
        self,
        context,
        state,
        noisy_actions,
        t=None,
        *,
        time_index=None,
        category_id=None,
        context_mask=None,
        deterministic=True,
    ):
        cache = self.encode_context(context, state, category_id, context_mask)
        return self.velocity(
            cache, noisy_actions, t, time_index=time_index, deterministic=deterministic
        )


@pytest.fixture
def pooled_head():
    heads.register_action_head("pooled")(PooledHeadConfig)
    yield "pooled"
    del heads.ACTION_HEADS["pooled"]  # registered for this test only


def test_the_default_head_is_the_action_expert():
    from evojax.models.action_expert import ActionExpertConfig
    from evojax.training.model_config import build_model_config, model_section

    assert heads.action_head_names()[0] == heads.DEFAULT_ACTION_HEAD == "action_expert"
    cfg = build_model_config(model_section("tiny"))
    assert cfg.action_head == "action_expert" and type(cfg.expert) is ActionExpertConfig
    section = model_section("tiny")
    section.action_head = "diffusion"
    with pytest.raises(ValueError, match=r"config.model.action_head must be one of \('action_"):
        build_model_config(section)


def test_heads_register_on_import():
    """Importing the interface alone fills the registry (evojax/models/__init__.py imports the head
    modules); a name is registered once."""
    import subprocess

    code = (
        "from evojax.models.action_head import ACTION_HEADS, action_head_config_class\n"
        "print(sorted(ACTION_HEADS), action_head_config_class('action_expert').__name__)\n"
    )
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": ROOT}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.split() == ["['action_expert']", "ActionExpertConfig"]
    with pytest.raises(ValueError, match="action head 'action_expert' is registered twice"):
        heads.register_action_head("action_expert")(PooledHeadConfig)
    assert heads.action_head_names() == ("action_expert",)
    with pytest.raises(ValueError, match=r"head 'pooled' is not one of \('action_expert',\)"):
        heads.action_head_config_class("pooled")


def test_a_head_named_in_the_config_trains_a_step_and_round_trips(pooled_head, tmp_path):
    from evojax.checkpoint import load_checkpoint
    from evojax.models import evo_depth as ed
    from evojax.models import flow_matching
    from evojax.training import freeze
    from evojax.training.config_check import config_problems
    from evojax.training.trainer import Trainer

    sys.path.insert(0, ROOT)
    from configs.common import base_config

    c = base_config("stage1", num_steps=1)
    c.model.preset, c.model.dtype, c.model.remat = "tiny", "float32", "none"
    c.model.use_depth, c.model.horizon, c.model.per_action_dim = False, 4, 3
    c.model.action_head = pooled_head
    c.batch_size, c.data.seq_len, c.data.num_views = 2, 32, 1
    c.workdir, c.progress, c.async_checkpoints = str(tmp_path), False, False
    c.use_augmentation, c.mesh_shape = False, (1, 1, 1)
    c.warmup_steps = 0  # the first update's lr is then c.lr, not 0
    assert config_problems(c) == []
    tr = Trainer(c)
    cfg = tr.model_cfg
    assert cfg.action_head == "pooled" and isinstance(cfg.expert, PooledHeadConfig)
    assert (cfg.expert.embed_dim, cfg.expert.horizon, cfg.expert.per_action_dim) == (32, 4, 3)
    head0 = jax.device_get(tr.state.trainable["action_head"])
    assert set(head0) == {"context_proj", "state_proj", "action_proj", "out"}
    # stage 1 without depth: the head alone
    assert set(freeze.held(tr.state.trainable)) == {"action_head"}
    summary = tr.run()
    assert summary["steps"] == 1 and np.isfinite(summary["final_loss"]), summary
    loaded_cfg, variables, _ = load_checkpoint(str(tmp_path / "final"))
    assert loaded_cfg == cfg
    head1 = variables["params"]["action_head"]
    moved = jax.tree_util.tree_map(lambda a, b: float(np.abs(a - b).max()), head0, head1)
    assert all(m > 0 for m in jax.tree_util.tree_leaves(moved)), moved  # one update of each
    np.testing.assert_array_equal(
        variables["buffers"]["action_head"]["time_freqs"], np.arange(1.0, 9.0)
    )
    # the sampler's side of the interface (encode_context once, then velocity per Euler step)
    head_vars = ed.expert_variables(variables)
    ctx = jax.random.normal(jax.random.key(1), (2, 5, 32))
    state = jnp.zeros((2, loaded_cfg.expert.state_dim))
    chunk = flow_matching.sample_actions(
        loaded_cfg.expert.build(),
        head_vars,
        ctx,
        state,
        jnp.ones((2, 3), bool),
        jax.random.key(0),
        num_steps=2,
    )
    assert chunk.shape == (2, 4 * 3) and bool(jnp.isfinite(chunk).all())
