"""The composed Evo-Depth policy (and Evo-1 with `use_depth=False`).

Prefix (once per sample batch): uint8 images (B, V, H, W, 3) -> on-device resize/normalize ->
InternVL3 backbone h (B, L, E); with depth: DA3 backbone (IDEM) -> SEM -> (γ, β) -> FiLM(h).
The flow-matching action expert cross-attends to [fused tokens; state token].

Params: `vlm` (VLBackbone), `idem`, `sem`, `action_head`; the sinusoid tables of the head live in
the 'buffers' collection. `policy_loss` and `sample_chunk` are the two pure entry points.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from evojax.models import flow_matching
from evojax.models.action_expert import ActionExpertConfig
from evojax.models.action_head import (
    DEFAULT_ACTION_HEAD,
    ActionHeadConfig,
    action_head_config_class,
)
from evojax.models.backbone import BackboneConfig, VLBackbone, view_attention_mask
from evojax.models.idem import IDEM, IDEMConfig
from evojax.models.intern_vit import VisionConfig
from evojax.models.preprocess import preprocess_da3, preprocess_internvl
from evojax.models.qwen2 import LMConfig
from evojax.models.sem import SEM, SEMConfig
from evojax.models.settings import POSITIVE_INT, POSITIVE_REAL, one_of, setting

Variables = Any


# depth_ablation: 'none' (the model), 'skip_film' (SEM's modulation not applied: the LLM tokens
# reach the head as without depth), 'zero_features' (IDEM's features zeroed before SEM); the last
# two measure what a trained depth model takes from depth
DEPTH_ABLATIONS = ("none", "skip_film", "zero_features")


@dataclasses.dataclass(frozen=True)
class EvoDepthConfig:
    backbone: BackboneConfig = BackboneConfig()
    idem: IDEMConfig = IDEMConfig()
    sem: SEMConfig = SEMConfig()
    # the action head's config, of the class `action_head` names (`evojax.models.action_head`)
    expert: ActionHeadConfig = ActionExpertConfig()
    action_head: str = DEFAULT_ACTION_HEAD
    use_depth: bool = setting(True, "False: Evo-1 (no IDEM / SEM)")
    num_inference_steps: int = setting(50, "Euler steps of the sampler", expected=POSITIVE_INT)
    sampler_unroll: int = setting(
        1,
        "Euler loop unroll factor (>= num_inference_steps: fully unrolled, no per-step loop sync "
        "on GPUs)",
        expected=POSITIVE_INT,
    )
    t_dtype: Any = setting(
        jnp.float32,
        "dtype t is rounded to before use in training (bfloat16 replicates the reference's "
        "DeepSpeed run)",
        expected=one_of(("float32", "bfloat16")),
        section="float32",
        convert=jnp.dtype,
    )
    time_alpha: float = setting(
        2.0,
        "training t ~ Beta(time_alpha, time_beta), t = 0 noise, 1 data (the reference: 2, 2; "
        "alpha < beta puts more of the training on the noisy end, where the sampler's first steps "
        "decide the chunk)",
        expected=POSITIVE_REAL,
    )
    time_beta: float = setting(2.0, "see time_alpha", expected=POSITIVE_REAL)
    depth_ablation: str = "none"  # DEPTH_ABLATIONS: how a trained depth model is run without depth
    vit_pixels_bf16: bool = setting(
        True,
        "InternViT pixels rounded to bfloat16 (then cast to the vision dtype), as the reference's "
        "embedder casts them whatever the model dtype; False feeds the exact normalized pixels",
    )

    def __post_init__(self):
        if self.depth_ablation not in DEPTH_ABLATIONS:
            raise ValueError(
                f"depth_ablation must be one of {DEPTH_ABLATIONS}, got {self.depth_ablation!r}"
            )
        head_cls = action_head_config_class(self.action_head)
        if not isinstance(self.expert, head_cls):
            raise ValueError(
                f"expert is a {type(self.expert).__name__}, but action_head {self.action_head!r} "
                f"takes a {head_cls.__name__}"
            )
        e = self.backbone.lm.hidden
        if self.expert.embed_dim != e:
            raise ValueError(f"expert.embed_dim {self.expert.embed_dim} != backbone hidden {e}")
        if self.use_depth and (self.sem.embed_dim != e or self.sem.in_dim != 2 * self.idem.dim):
            raise ValueError(
                f"SEM dims ({self.sem.in_dim}->{self.sem.embed_dim}) must be "
                f"({2 * self.idem.dim}->{e}) for IDEM dim {self.idem.dim} and hidden {e}"
            )

    @classmethod
    def field_classes(cls, d: dict) -> dict[str, type]:
        """The dataclass of each field that its annotation does not name, for the fields `d` (this
        config as a dict, `config_to_dict`) holds: `expert`'s is its head's."""
        return {"expert": action_head_config_class(d.get("action_head", DEFAULT_ACTION_HEAD))}

    def with_action_head(self, name: str) -> EvoDepthConfig:
        """This config with the head `name`: the preset's own where it is that head, else the head's
        defaults at this model's width and dtypes."""
        if name == self.action_head:
            return self
        e = self.expert
        head = action_head_config_class(name)(
            embed_dim=self.backbone.lm.hidden, dtype=e.dtype, param_dtype=e.param_dtype
        )
        return dataclasses.replace(self, expert=head, action_head=name)

    def with_attention(self, impl: str | None, expert_impl: str | None = "same") -> EvoDepthConfig:
        """Every tower's attention `implementation` set to impl (None = XLA's); the action head's to
        expert_impl where given (and where its config has an `attention_impl`)."""
        bb = self.backbone
        expert_impl = impl if expert_impl == "same" else expert_impl
        expert = self.expert
        if "attention_impl" in {f.name for f in dataclasses.fields(expert)}:
            expert = dataclasses.replace(expert, attention_impl=expert_impl)
        return dataclasses.replace(
            self,
            backbone=dataclasses.replace(
                bb,
                vision=dataclasses.replace(bb.vision, attention_impl=impl),
                lm=dataclasses.replace(bb.lm, attention_impl=impl),
            ),
            idem=dataclasses.replace(self.idem, attention_impl=impl),
            expert=expert,
        )

    @classmethod
    def full(cls, dtype=jnp.float32, param_dtype=jnp.float32, **kw) -> EvoDepthConfig:
        """The paper's model; `dtype`/`param_dtype` apply to every tower."""
        d = dict(dtype=dtype, param_dtype=param_dtype)
        return cls(
            backbone=BackboneConfig(vision=VisionConfig.full(**d), lm=LMConfig.full(**d)),
            idem=IDEMConfig.full(**d),
            sem=SEMConfig.full(**d),
            expert=ActionExpertConfig.full(**d),
            **kw,
        )

    @classmethod
    def small(cls, dtype=jnp.float32, param_dtype=jnp.float32, **kw) -> EvoDepthConfig:
        """A ~50M-parameter model at 112 px (16 LLM tokens per view) for from-scratch runs on the
        MJX suite; most of its parameters are the 151k-row token embedding."""
        d = dict(dtype=dtype, param_dtype=param_dtype)
        idem = IDEMConfig.tiny(
            dim=128, depth=6, num_heads=4, mlp_dim=512, image_size=112, pos_grid=8, **d
        )
        vision = VisionConfig.tiny(
            image_size=112, width=192, depth=4, num_heads=3, mlp_dim=768, out_dim=256, **d
        )
        lm = LMConfig.tiny(hidden=256, num_layers=4, num_heads=4, num_kv_heads=2, mlp_dim=768, **d)
        return cls(
            backbone=BackboneConfig(vision=vision, lm=lm),
            idem=idem,
            sem=SEMConfig.tiny(in_dim=2 * idem.dim, embed_dim=256, **d),
            expert=ActionExpertConfig.tiny(
                embed_dim=256,
                num_heads=4,
                ff_dim=1024,
                num_layers=4,
                hidden_dim=512,
                state_hidden_dim=256,
                **d,
            ),
            **kw,
        )

    @classmethod
    def tiny(cls, dtype=jnp.float32, param_dtype=jnp.float32, **kw) -> EvoDepthConfig:
        d = dict(dtype=dtype, param_dtype=param_dtype)
        idem = IDEMConfig.tiny(**d)
        return cls(
            backbone=BackboneConfig(vision=VisionConfig.tiny(**d), lm=LMConfig.tiny(**d)),
            idem=idem,
            sem=SEMConfig.tiny(in_dim=2 * idem.dim, embed_dim=32, **d),
            expert=ActionExpertConfig.tiny(embed_dim=32, **d),
            **kw,
        )


def _check_images(images, image_mask, max_views):
    if images.ndim != 5 or images.shape[-1] != 3:
        raise ValueError(f"images: expected uint8 (B, V, H, W, 3), got shape {images.shape}")
    if images.dtype != jnp.uint8:
        raise ValueError(f"images: expected dtype uint8, got {images.dtype}")
    b, v = images.shape[:2]
    if v > max_views:
        raise ValueError(f"images: {v} views, more than max_views={max_views}")
    if image_mask.shape != (b, v):
        raise ValueError(f"image_mask: expected shape {(b, v)}, got {image_mask.shape}")


def vit_pixels(images, size: int, dtype, round_to_bf16: bool = True) -> jax.Array:
    """uint8 (..., H, W, 3) -> InternViT's normalized pixels (..., size, size, 3) in `dtype`, first
    rounded to bfloat16 when `round_to_bf16`."""
    pixels = preprocess_internvl(images, size=size, dtype=jnp.float32)
    if round_to_bf16:
        pixels = pixels.astype(jnp.bfloat16)
    return pixels.astype(dtype)


class EvoDepth(nn.Module):
    cfg: EvoDepthConfig

    def setup(self):
        cfg = self.cfg
        self.vlm = VLBackbone(cfg.backbone)
        if cfg.use_depth:
            self.idem = IDEM(cfg.idem)
            self.sem = SEM(cfg.sem)
        self.action_head = cfg.expert.build()

    def prefix(self, images, image_mask, input_ids, attention_mask, deterministic: bool = True):
        """-> (context (B, L, E) fused tokens, context_mask (B, L) bool: valid text/visible-image
        tokens)."""
        cfg = self.cfg
        _check_images(images, image_mask, cfg.backbone.max_views)
        image_mask = image_mask.astype(bool)
        vis = cfg.backbone.vision
        pixels = vit_pixels(images, vis.image_size, vis.dtype, cfg.vit_pixels_bf16)
        h = self.vlm(pixels, input_ids, attention_mask, image_mask, deterministic)
        if cfg.use_depth:
            depth_px = preprocess_da3(
                images,
                process_res=cfg.idem.image_size,
                patch_size=cfg.idem.patch_size,
                dtype=cfg.idem.dtype,
            )
            z = self.idem(depth_px)
            if cfg.depth_ablation == "zero_features":
                z = jnp.zeros_like(z)
            gamma, beta = self.sem(z, image_mask)
            if cfg.depth_ablation != "skip_film":
                h = self.sem.film(h, gamma, beta)
        h = h.astype(cfg.expert.dtype)
        mask = view_attention_mask(
            attention_mask, input_ids, image_mask, cfg.backbone.img_context_id, vis.tokens_per_image
        )
        return h, mask

    def head(self, context, state, noisy_actions, t=None, **kw):
        """The expert's velocity: context (B, S, E), state (B, Ds), noisy_actions (B, H, D),
        t (B,) -> (B, H·D)."""
        return self.action_head(context, state, noisy_actions, t, **kw)

    def head_encode_context(self, context, state, category_id=None, context_mask=None):
        """The action head's per-chunk cache (`ActionHead.encode_context`)."""
        return self.action_head.encode_context(context, state, category_id, context_mask)

    def head_velocity(self, cache, noisy_actions, t=None, **kw):
        """The action head's velocity from its cache (`ActionHead.velocity`) -> (B, H·D)."""
        return self.action_head.velocity(cache, noisy_actions, t, **kw)

    def __call__(self, images, image_mask, input_ids, attention_mask, state, noisy_actions, t):
        """Full forward (used by `init`): -> velocity (B, H·D)."""
        ctx, mask = self.prefix(images, image_mask, input_ids, attention_mask)
        return self.head(ctx, state, noisy_actions, t, context_mask=mask)


def init_variables(
    cfg: EvoDepthConfig,
    rng: jax.Array,
    batch: int = 1,
    num_views: int | None = None,
    image_size: int | None = None,
    seq_len: int | None = None,
) -> Variables:
    """Random-initialized {'params', 'buffers'} (boxed with logical axis names)."""
    args = example_inputs(cfg, batch, num_views, image_size, seq_len)
    return EvoDepth(cfg).init(rng, *args)


def example_inputs(
    cfg: EvoDepthConfig,
    batch: int = 1,
    num_views: int | None = None,
    image_size: int | None = None,
    seq_len: int | None = None,
):
    """Zero inputs of the right shapes for init / eval_shape."""
    v = num_views or cfg.backbone.max_views
    s = image_size or cfg.backbone.vision.image_size
    tpi = cfg.backbone.vision.tokens_per_image
    length = seq_len or max(v * (tpi + 8) + 8, 16)
    e = cfg.expert
    ids = (
        jnp.zeros((batch, length), jnp.int32)
        .at[:, 1 : 1 + v * tpi]
        .set(cfg.backbone.img_context_id)
    )
    return (
        jnp.zeros((batch, v, s, s, 3), jnp.uint8),
        jnp.ones((batch, v), bool),
        ids,
        jnp.ones((batch, length), bool),
        jnp.zeros((batch, e.state_dim)),
        jnp.zeros((batch, e.horizon, e.per_action_dim)),
        jnp.full((batch,), 0.5),
    )


@dataclasses.dataclass(frozen=True)
class PolicyHead:
    """The policy's action head as an `ActionHead` for the loss and the sampler: applied through the
    policy, so it takes the policy's variables and is built once (`EvoDepth.setup`)."""

    model: EvoDepth

    @property
    def config(self) -> ActionHeadConfig:
        return self.model.cfg.expert

    def apply(self, variables: Variables, *args, method: str | None = None, **kwargs):
        fn = {
            None: EvoDepth.head,
            "encode_context": EvoDepth.head_encode_context,
            "velocity": EvoDepth.head_velocity,
        }[method]
        return self.model.apply(variables, *args, method=fn, **kwargs)


def _context_mask(cfg, mask):
    return mask if cfg.expert.use_context_mask else None


def policy_loss(
    model: EvoDepth,
    variables: Variables,
    batch: dict,
    rng: jax.Array,
    *,
    deterministic: bool = False,
    t=None,
    noise=None,
) -> tuple[jax.Array, dict]:
    """Flow-matching training loss of a batch -> (scalar fp32, aux).

    batch: images uint8 (B,V,H,W,3), image_mask (B,V), input_ids (B,L), attention_mask (B,L),
    state (B,Ds), actions (B,H,D), action_mask (B,H,D); optional embodiment_id (B,) (category).
    """
    cfg = model.cfg
    k_prefix, k_loss = jax.random.split(rng)
    rngs = None if deterministic else {"dropout": k_prefix}
    ctx, mask = model.apply(
        variables,
        batch["images"],
        batch["image_mask"],
        batch["input_ids"],
        batch["attention_mask"],
        deterministic,
        method=EvoDepth.prefix,
        rngs=rngs,
    )

    return flow_matching.flow_matching_loss(
        PolicyHead(model),
        variables,
        ctx,
        batch["state"],
        batch["actions"],
        batch["action_mask"],
        k_loss,
        t=t,
        noise=noise,
        category_id=batch.get("embodiment_id"),
        context_mask=_context_mask(cfg, mask),
        deterministic=deterministic,
        t_dtype=cfg.t_dtype,
        t_alpha=cfg.time_alpha,
        t_beta=cfg.time_beta,
    )


def expert_variables(variables: Variables) -> Variables:
    """The action head's own {'params', 'buffers'} out of the policy's variables."""
    return {k: v["action_head"] for k, v in variables.items() if "action_head" in v}


def sample_chunk(
    model: EvoDepth,
    variables: Variables,
    obs: dict,
    rng: jax.Array | None = None,
    *,
    x0: jax.Array | None = None,
    num_steps: int | None = None,
    mask_output: bool = False,
) -> jax.Array:
    """An action chunk (B, H, D) for observations (images, image_mask, input_ids, attention_mask,
    state, action_mask (B, D) or (B, H, D)): the prefix runs once,
    the expert's context K/V once, then Euler steps."""
    cfg = model.cfg
    ctx, mask = model.apply(
        variables,
        obs["images"],
        obs["image_mask"],
        obs["input_ids"],
        obs["attention_mask"],
        method=EvoDepth.prefix,
    )
    x = flow_matching.sample_actions(
        PolicyHead(model),
        variables,
        ctx,
        obs["state"],
        obs["action_mask"],
        rng,
        x0=x0,
        num_steps=num_steps or cfg.num_inference_steps,
        category_id=obs.get("embodiment_id"),
        context_mask=_context_mask(cfg, mask),
        mask_output=mask_output,
        unroll=cfg.sampler_unroll,
    )
    return x.reshape(x.shape[0], cfg.expert.horizon, cfg.expert.per_action_dim)
