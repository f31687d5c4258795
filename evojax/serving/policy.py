"""The served policy: checkpoint -> compiled sampler with host-side request preparation.

`Policy.infer(observations)` takes `Observation`s (RGB uint8 views, raw state, prompt, masks),
normalizes the state, tokenizes the prompts, pads the batch to a compiled bucket size and returns
(B, H, D) float32 action chunks (denormalized unless `ServingOptions.denormalize` is off).
All bucket sizes are compiled at construction with a dummy request (`warmup`), so the first real
request runs a cached program. Noise per observation: its explicit `noise`, else U[-1, 1) drawn from
`jax.random.key(seed)` exactly as `sample_chunk(..., rng=key(seed))` draws it for a batch of one,
so a served chunk equals in-process sampling with the same seed whatever the batch it rode in.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import threading
import time
import typing
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from evojax.data import normalize as nz

if typing.TYPE_CHECKING:
    from evojax.policy_bundle import PolicyBundle

RETURN_NORMALIZED_ENV = "EVO_DEPTH_RETURN_NORMALIZED_ACTIONS"


@dataclasses.dataclass(frozen=True)
class ServingOptions:
    """Serving knobs; the defaults reproduce the reference server and its quirks
    (docs/serving.md)."""

    image_size: int = 448  # host resize target (cv2 INTER_LINEAR), as the reference
    seq_len: int | None = None  # prompt length; None: the checkpoint's training length, else 1024
    pad_state_before_norm: bool = (
        True  # reference quirk: zero-pad to state_dim, then normalize (pads -> -1)
    )
    swap_rb: bool = True  # reference quirk: reference protocol treats images as BGR and swaps
    denormalize: bool = True  # reply in robot units (off: EVO_DEPTH_RETURN_NORMALIZED_ACTIONS=1)
    batch_sizes: tuple[int, ...] = (1,)  # compiled batch buckets; larger batches are split
    seed: int = 0  # first server-drawn seed (request k gets seed + k)
    fixed_seed: bool = False  # every seedless request uses `seed` (deterministic serving)
    embodiment: str | None = None  # norm_stats key; None: the only one
    attention: str = "auto"  # 'auto' (cuDNN on GPUs for bf16/fp16 models) | 'xla' | 'cudnn'
    strict_prompts: bool = False  # reject empty instructions (the reference serves them as "")
    warmup: bool = True

    @staticmethod
    def from_env(**kw) -> ServingOptions:
        """Options with `denormalize` off when EVO_DEPTH_RETURN_NORMALIZED_ACTIONS=1
        (as the reference)."""
        if os.environ.get(RETURN_NORMALIZED_ENV, "0") == "1":
            kw.setdefault("denormalize", False)
        return ServingOptions(**kw)


def add_pad_state_arg(parser) -> None:
    """`--no-pad-state-before-norm` (args.pad_state_before_norm, default True: the reference
    server's quirk). The quirk zero-pads the state to state_dim before normalizing it, so padded
    dims reach the model as -1 where training gave it 0; the state encoder's weights on those dims
    never received a gradient (their inputs were 0), so for a checkpoint trained by evojax the quirk
    adds a fixed random offset to the state embedding. Switch it off to serve such a checkpoint
    as it was trained; keep it to reproduce scores of the reference's released weights."""
    parser.add_argument(
        "--no-pad-state-before-norm",
        dest="pad_state_before_norm",
        action="store_false",
        help="normalize native state dims, then zero-pad (training convention) instead of the "
        "reference's pad-then-normalize (pads become -1)",
    )


class RequestError(ValueError):
    """A request the server rejects; the message names the problem. `request_id`: the id the request
    carried (msgpack), echoed in the error reply."""

    request_id = None


def check_prompt(prompt, strict: bool = False, what: str = "prompt") -> str:
    """A request's instruction: any string (an empty one is what the reference then tokenizes: the
    image prefix and a newline); with `strict`, empty or whitespace-only ones raise RequestError."""
    if not isinstance(prompt, str):
        raise RequestError(f"{what}: expected a string, got {type(prompt).__name__}")
    if strict and not prompt.strip():
        raise RequestError(f"{what}: empty instruction (rejected in strict mode, --strict-prompts)")
    return prompt


def is_empty_prompt(prompt: str) -> bool:
    return not prompt.strip()


@dataclasses.dataclass
class Observation:
    images: np.ndarray  # uint8 (V, S, S, 3) RGB at options.image_size
    image_mask: np.ndarray  # bool (V,)
    prompt: str
    state: np.ndarray  # float32 (d,) raw (unnormalized), d <= state_dim
    action_mask: np.ndarray  # bool (D,)
    seed: int | None = None
    noise: np.ndarray | None = None  # float32 (H*D,) start of the Euler integration


def resize_view(img: np.ndarray, size: int, what: str = "image", min_size: int = 1) -> np.ndarray:
    """uint8 (H, W, 3) -> (size, size, 3) by cv2 INTER_LINEAR (a no-op copy at that size); images
    smaller than min_size on a side are refused (each one is resized up to size x size)."""
    if img.ndim != 3 or img.shape[-1] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise RequestError(f"{what}: expected shape (H, W, 3), got {tuple(img.shape)}")
    if img.dtype != np.uint8:
        hint = " (convert to integers 0..255)"
        if img.dtype.kind == "f":
            fin = img[np.isfinite(img)]
            if fin.size and fin.min() >= 0 and fin.max() <= 1:
                hint = " (an image scaled to [0, 1]? send np.round(255 * x).astype(np.uint8))"
            else:
                hint = " (send np.clip(np.round(x), 0, 255).astype(np.uint8))"
        raise RequestError(f"{what}: expected dtype uint8, got {img.dtype}{hint}")
    h, w = img.shape[:2]
    if min(h, w) < min_size:
        raise RequestError(
            f"{what}: {h}x{w} pixels, the server takes images of at least {min_size}x{min_size} "
            f"(each is resized to {size}x{size}; --min-image-size)"
        )
    if img.shape[:2] == (size, size):
        return np.ascontiguousarray(img)
    return cv2.resize(np.ascontiguousarray(img), (size, size), interpolation=cv2.INTER_LINEAR)


def stats_id(stats: Mapping | None) -> str | None:
    """Short content hash of norm stats (canonical JSON)."""
    if stats is None:
        return None
    canon = json.dumps(stats, sort_keys=True, default=lambda a: np.asarray(a).tolist())
    return hashlib.sha256(canon.encode()).hexdigest()[:16]


def _pad(v, n: int) -> np.ndarray:
    v = np.asarray(v, np.float32).reshape(-1)
    out = np.zeros(max(n, v.shape[0]), np.float32)
    out[: v.shape[0]] = v
    return out[:n] if v.shape[0] <= n else v


class Policy:
    """A policy bundle (`evojax.policy_bundle`) compiled for serving. Thread-safe `infer` (one
    device call at a time). `options.seq_len` / `options.attention` choose how `from_checkpoint`
    loads the bundle; a bundle given directly carries its own (options.seq_len is set to it)."""

    def __init__(self, bundle: PolicyBundle, options: ServingOptions | None = None):
        import jax
        import jax.numpy as jnp
        from flax.core import meta

        # lazy (as every model/checkpoint import of this module): jax and flax; the evaluation
        # clients import this module (add_pad_state_arg) and stay jax-free
        from evojax.models import evo_depth as ed
        from evojax.models import flow_matching  # lazy: as evo_depth

        self.cfg = cfg = bundle.config
        self.options = dataclasses.replace(options or ServingOptions(), seq_len=bundle.seq_len)
        e = cfg.expert
        self.horizon, self.action_dim, self.state_dim = e.horizon, e.per_action_dim, e.state_dim
        self.num_views = cfg.backbone.max_views
        self.norm_stats = norm_stats = bundle.norm_stats
        self.embodiment, self._state_stats, self._action_stats = self._pick_stats(norm_stats)
        # state values the norm stats normalize (None: no stats, any length up to state_dim)
        self.state_stats_dims = (
            None
            if self._state_stats is None
            else min(np.size(self._state_stats[k]) for k in ("min", "max"))
        )
        self.prompts = bundle.prompt_builder
        self._prompt_cache: dict = {}
        self.batch_sizes = tuple(sorted(set(int(b) for b in self.options.batch_sizes)))
        if not self.batch_sizes or self.batch_sizes[0] < 1:
            raise ValueError(f"batch_sizes: expected positive ints, got {self.options.batch_sizes}")
        self.variables = jax.device_put(meta.unbox(bundle.variables))
        model = ed.EvoDepth(cfg)
        n = self.horizon * self.action_dim

        def run(
            variables,
            images,
            image_mask,
            input_ids,
            attention_mask,
            state,
            action_mask,
            seeds,
            noise,
            use_noise,
        ):
            drawn = jax.vmap(lambda s: flow_matching.sample_noise(jax.random.key(s), (1, n))[0])(
                seeds
            )
            x0 = jnp.where(use_noise[:, None], noise, drawn)
            obs = dict(
                images=images,
                image_mask=image_mask,
                input_ids=input_ids,
                attention_mask=attention_mask,
                state=state,
                action_mask=action_mask,
            )
            return ed.sample_chunk(model, variables, obs, x0=x0, num_steps=cfg.num_inference_steps)

        self._run = jax.jit(run)
        self._lock = threading.Lock()
        self._counter = 0
        self.compile_s = 0.0
        if self.options.warmup:
            self.warmup()

    @classmethod
    def from_checkpoint(
        cls, path: str, options: ServingOptions | None = None, tokenizer=None
    ) -> Policy:
        """The checkpoint DIR `path` read by `load_policy` with `options.attention` and
        `options.seq_len` (None: the length the weights were trained with); `tokenizer` default:
        the one its tokenizer.json names."""
        from evojax.policy_bundle import load_policy  # lazy: jax and orbax, see __init__

        options = options or ServingOptions()
        bundle = load_policy(
            path, attention=options.attention, seq_len=options.seq_len, tokenizer=tokenizer
        )
        return cls(bundle, options)

    _HOST_OPTIONS = (
        "pad_state_before_norm",
        "swap_rb",
        "denormalize",
        "seed",
        "fixed_seed",
        "strict_prompts",
    )

    def with_options(self, **changes) -> Policy:
        """A view sharing this policy's compiled program and weights with other host-side
        options."""
        bad = sorted(set(changes) - set(self._HOST_OPTIONS))
        if bad:
            raise ValueError(
                f"with_options: {bad} need a new Policy (only {self._HOST_OPTIONS} are host-side)"
            )
        p = object.__new__(Policy)
        p.__dict__.update(self.__dict__)
        p.options = dataclasses.replace(self.options, **changes)
        p._counter = 0
        return p

    # ------------------------------------------------------------------ normalization

    def _pick_stats(self, stats):
        if stats is None:
            return None, None, None
        key, arm = nz.select_embodiment(stats, self.options.embodiment)
        return key, arm[nz.STATE], arm[nz.ACTION]

    def normalize_state(self, state: np.ndarray) -> np.ndarray:
        """Raw (d,) -> normalized, padded (state_dim,) float32
        (the reference quirk unless switched off)."""
        state = np.asarray(state, np.float32).reshape(-1)
        if self._state_stats is None:
            return nz.pad_last(state, self.state_dim, "state")[0]
        if self.options.pad_state_before_norm:
            padded = nz.pad_last(state, self.state_dim, "state")[0]
            st = {k: _pad(self._state_stats[k], self.state_dim) for k in ("min", "max")}
            return nz.normalize(padded, st, "bounds", "state")
        return nz.pad_last(
            nz.normalize(state, self._state_stats, "bounds", "state"), self.state_dim, "state"
        )[0]

    def denormalize_actions(self, actions: np.ndarray) -> np.ndarray:
        """(..., D) normalized -> robot units on all D dims
        (stats zero-padded, as the reference)."""
        if self._action_stats is None or not self.options.denormalize:
            return actions
        st = {k: _pad(self._action_stats[k], self.action_dim) for k in ("min", "max")}
        return np.asarray(nz.unnormalize(actions, st, "bounds", "action"), np.float32)

    # ------------------------------------------------------------------ inference

    def check(self, obs: Observation, what: str = "observation") -> None:
        """Raises RequestError naming the first problem of an observation."""
        v, s = self.num_views, self.options.image_size
        check_prompt(obs.prompt, self.options.strict_prompts, f"{what}.prompt")
        if obs.images.shape != (v, s, s, 3) or obs.images.dtype != np.uint8:
            raise RequestError(
                f"{what}.images: expected uint8 {(v, s, s, 3)}, "
                f"got {obs.images.dtype} {obs.images.shape}"
            )
        if obs.image_mask.shape != (v,):
            raise RequestError(
                f"{what}.image_mask: expected {v} entries, got shape {obs.image_mask.shape}"
            )
        if obs.state.ndim != 1 or obs.state.shape[0] > self.state_dim:
            raise RequestError(
                f"{what}.state: expected at most {self.state_dim} values, got shape "
                f"{obs.state.shape}"
            )
        if not np.all(np.isfinite(obs.state)):
            raise RequestError(f"{what}.state: contains non-finite values (NaN or inf)")
        k = self.state_stats_dims
        if k is not None and not self.options.pad_state_before_norm and obs.state.shape[0] > k:
            raise RequestError(
                f"{what}.state: {obs.state.shape[0]} values, but the norm stats of embodiment "
                f"{self.embodiment!r} cover {k}: send at most {k} (the robot's native state)"
            )
        if obs.action_mask.shape != (self.action_dim,):
            raise RequestError(
                f"{what}.action_mask: expected {self.action_dim} entries, "
                f"got shape {obs.action_mask.shape}"
            )
        if obs.noise is not None:
            check_noise(obs.noise, self.horizon * self.action_dim, f"{what}.noise")

    def _encode_prompt(self, o: Observation, what: str = "observation"):
        key = (o.prompt, o.image_mask.tobytes())
        hit = self._prompt_cache.get(key)
        if hit is None:
            try:
                enc = self.prompts.encode([o.prompt], o.image_mask[None])
            except ValueError as e:
                raise RequestError(f"{what}.prompt: {e}") from e
            hit = (enc["input_ids"][0], enc["attention_mask"][0])
            if len(self._prompt_cache) > 4096:
                self._prompt_cache.clear()
            self._prompt_cache[key] = hit
        return hit

    def validate(self, obs: Observation, what: str = "observation") -> None:
        """`check` plus prompt tokenization (cached),
        so a bad request fails before it joins a batch."""
        self.check(obs, what)
        self._encode_prompt(obs, what)

    def _encode_prompts(self, obs: Sequence[Observation]):
        hits = [self._encode_prompt(o) for o in obs]
        return np.stack([h[0] for h in hits]), np.stack([h[1] for h in hits])

    def _next_seed(self) -> int:
        if self.options.fixed_seed:
            return self.options.seed
        s = self.options.seed + self._counter
        self._counter += 1
        return s

    def infer(self, observations: Sequence[Observation]) -> tuple[np.ndarray, dict]:
        """-> (actions float32 (B, H, D), timing {prepare_ms, device_ms, post_ms, bucket})."""
        if not observations:
            raise RequestError("no observations")
        for i, o in enumerate(observations):
            self.check(o, f"observations[{i}]")
        with self._lock:
            out, timing = [], {"prepare_ms": 0.0, "device_ms": 0.0, "post_ms": 0.0, "buckets": []}
            big = self.batch_sizes[-1]
            for start in range(0, len(observations), big):
                a, t = self._infer_bucket(observations[start : start + big])
                out.append(a)
                for k in ("prepare_ms", "device_ms", "post_ms"):
                    timing[k] += t[k]
                timing["buckets"].append(t["bucket"])
        return np.concatenate(out), timing

    def _infer_bucket(self, obs: Sequence[Observation]):
        t0 = time.perf_counter()
        b = len(obs)
        bucket = next(x for x in self.batch_sizes if x >= b)
        ids, attn = self._encode_prompts(obs)
        n = self.horizon * self.action_dim
        seeds = np.zeros((b,), np.uint32)
        noise = np.zeros((b, n), np.float32)
        use = np.zeros((b,), bool)
        for i, o in enumerate(obs):
            if o.noise is not None:
                noise[i], use[i] = o.noise, True
            else:
                seeds[i] = np.uint32(
                    (o.seed if o.seed is not None else self._next_seed()) % (1 << 32)
                )
        arrays = [
            np.stack([o.images for o in obs]),
            np.stack([o.image_mask for o in obs]).astype(bool),
            ids,
            attn,
            np.stack([self.normalize_state(o.state) for o in obs]),
            np.stack([o.action_mask for o in obs]).astype(bool),
            seeds,
            noise,
            use,
        ]
        if bucket > b:  # pad by repeating the last row
            arrays = [np.concatenate([x, np.repeat(x[-1:], bucket - b, 0)]) for x in arrays]
        t1 = time.perf_counter()
        actions = np.asarray(self._run(self.variables, *arrays))[:b]
        t2 = time.perf_counter()
        actions = self.denormalize_actions(actions.astype(np.float32))
        t3 = time.perf_counter()
        return actions, {
            "prepare_ms": 1e3 * (t1 - t0),
            "device_ms": 1e3 * (t2 - t1),
            "post_ms": 1e3 * (t3 - t2),
            "bucket": bucket,
        }

    def dummy_observation(self) -> Observation:
        """A valid request: one view, and as many state values as the norm stats cover."""
        s, v = self.options.image_size, self.num_views
        width = min(self.state_stats_dims or 8, self.state_dim)
        return Observation(
            np.zeros((v, s, s, 3), np.uint8),
            np.array([True] + [False] * (v - 1)),
            "warm up",
            np.zeros((width,), np.float32),
            np.ones((self.action_dim,), bool),
            seed=0,
        )

    def warmup(self) -> float:
        """Compiles every bucket on a dummy request; -> seconds spent."""
        t0 = time.perf_counter()
        with self._lock:
            counter = self._counter
            for b in self.batch_sizes:
                self._infer_bucket([self.dummy_observation()] * b)
            self._counter = counter
        self.compile_s = time.perf_counter() - t0
        return self.compile_s

    def metadata(self) -> dict:
        """What the msgpack protocol sends on connect."""
        from evojax.checkpoint import config_to_dict  # lazy: jax and orbax, see __init__

        o = self.options
        return {
            "horizon": self.horizon,
            "action_dim": self.action_dim,
            "state_dim": self.state_dim,
            "num_views": self.num_views,
            "image_size": o.image_size,
            "seq_len": o.seq_len,
            "attention": self.cfg.backbone.vision.attention_impl or "xla",
            "num_inference_steps": self.cfg.num_inference_steps,
            "batch_sizes": list(self.batch_sizes),
            "embodiment": self.embodiment,
            "norm_stats_id": stats_id(self.norm_stats),
            "quirks": {
                "pad_state_before_norm": o.pad_state_before_norm,
                "swap_rb": o.swap_rb,
                "denormalize": o.denormalize and self._action_stats is not None,
            },
            "model_config": config_to_dict(self.cfg),
            "compile_s": self.compile_s,
        }


def as_bool_mask(x, n: int, what: str) -> np.ndarray:
    """A list/array of n ints or bools -> bool (n,); RequestError otherwise."""
    try:
        a = np.asarray(x)
    except Exception as e:
        raise RequestError(f"{what}: not an array: {e}") from e
    if a.shape != (n,) or not (a.dtype == bool or np.issubdtype(a.dtype, np.integer)):
        raise RequestError(f"{what}: expected {n} ints or bools, got {a.dtype} shape {a.shape}")
    return a.astype(bool)


def as_state(x, what: str = "state") -> np.ndarray:
    try:
        a = np.asarray(x, np.float32)
    except Exception as e:
        raise RequestError(f"{what}: expected a list of numbers: {e}") from e
    if a.ndim == 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 1 or a.size == 0:
        raise RequestError(f"{what}: expected a non-empty 1-D list of numbers, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise RequestError(f"{what}: contains non-finite values (NaN or inf)")
    return a


def make_noise(x, n: int, what: str = "noise") -> np.ndarray | None:
    if x is None:
        return None
    try:
        a = np.asarray(x, np.float32).reshape(-1)
    except Exception as e:
        raise RequestError(f"{what}: expected {n} numbers: {e}") from e
    return check_noise(a, n, what)


def check_noise(a: np.ndarray, n: int, what: str = "noise") -> np.ndarray:
    """RequestError unless `a` is n finite numbers (H*D flattened), naming what is wrong."""
    if a.shape != (n,):
        raise RequestError(
            f"{what}: expected {n} numbers (horizon x action_dim), got shape {a.shape}"
        )
    finite = np.isfinite(a)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise RequestError(
            f"{what}: {bad.size} non-finite value(s) (NaN or inf), first at index {int(bad[0])}"
        )
    return a


def parse_seed(x, what: str = "seed") -> int | None:
    if x is None:
        return None
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 0:
        raise RequestError(f"{what}: expected a non-negative int, got {x!r}")
    return int(x)
