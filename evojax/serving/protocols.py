"""Request/reply formats of the two protocols (pure functions, no I/O).

reference (the reference server's): one JSON text message per request
  {"image": [V x (H, W, 3) nested uint8 lists, BGR], "state": [<= state_dim floats], "prompt": str,
   "image_mask": [V ints], "action_mask": [D ints]}
  -> a JSON list of H lists of D floats. Each image is cv2-resized (INTER_LINEAR) to 448 and, with
  `swap_rb` (default), BGR->RGB swapped. Errors reply {"error": "..."} (the reference would drop the
  connection instead).

msgpack (evojax): binary msgpack with arrays as raw bytes (`codec`). On connect the server sends
  {"type": "metadata", "protocol": "evojax-msgpack", "version": 1, ...Policy.metadata()}.
  Request {"observations": [obs, ...]} (or {"observation": obs}), optional "id"; obs =
  {"images": uint8 (V', H, W, 3) array or list of (H, W, 3) arrays, V' <= V, any size, RGB unless the
  server swaps; "prompt": str; "state": float array (d,) raw; "image_mask": (V',) optional (all
  true); "action_mask": (D,) optional (all true); "seed": int optional; "noise": (H*D,) optional}.
  Reply {"type": "actions", "id", "actions": float32 (B, H, D), "timing": {...ms}}; errors
  {"type": "error", "id", "error": "..."}.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from evojax.serving import codec
from evojax.serving.policy import (
    Observation,
    Policy,
    RequestError,
    as_bool_mask,
    as_state,
    make_noise,
    parse_seed,
    resize_view,
)

PROTOCOLS = ("reference", "msgpack")
REFERENCE_FIELDS = ("image", "state", "prompt", "image_mask", "action_mask")
MSGPACK_PROTOCOL, MSGPACK_VERSION = "evojax-msgpack", 1


def _swap(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(img[..., ::-1])


# ---------------------------------------------------------------------------------------- reference

def decode_reference(message: str | bytes) -> dict:
    """JSON text -> dict (RequestError on bad JSON or a non-object)."""
    try:
        data = json.loads(message)
    except (ValueError, UnicodeDecodeError) as e:
        raise RequestError(f"bad JSON: {e}") from e
    if not isinstance(data, dict):
        raise RequestError(f"expected a JSON object with fields {list(REFERENCE_FIELDS)}, got {type(data).__name__}")
    return data


def reference_observation(data: dict, policy: Policy) -> Observation:
    """A reference request dict -> Observation, as the reference server prepares it."""
    missing = [k for k in REFERENCE_FIELDS if k not in data]
    if missing:
        raise RequestError(f"missing field(s) {missing} (expected {list(REFERENCE_FIELDS)})")
    o, v = policy.options, policy.num_views
    imgs = data["image"]
    if not isinstance(imgs, list) or len(imgs) != v:
        raise RequestError(f"image: expected a list of exactly {v} images, got "
                           f"{len(imgs) if isinstance(imgs, list) else type(imgs).__name__}")
    views = []
    for i, im in enumerate(imgs):
        try:
            a = im if isinstance(im, np.ndarray) else np.array(im, dtype=np.uint8)
        except (ValueError, TypeError, OverflowError) as e:
            raise RequestError(f"image[{i}]: not an (H, W, 3) list of uint8: {e}") from e
        a = resize_view(a, o.image_size, f"image[{i}]")
        views.append(_swap(a) if o.swap_rb else a)
    prompt = data["prompt"]
    if not isinstance(prompt, str) or not prompt.strip():
        raise RequestError("prompt: expected a non-empty string")
    return Observation(np.stack(views), as_bool_mask(data["image_mask"], v, "image_mask"), prompt,
                       as_state(data["state"]), as_bool_mask(data["action_mask"], policy.action_dim, "action_mask"),
                       seed=parse_seed(data.get("seed"), "seed"))


def encode_reference_reply(actions: np.ndarray) -> str:
    """(H, D) -> JSON list of H lists of D floats."""
    return json.dumps(np.asarray(actions, np.float32).tolist())


def reference_error(msg: str) -> str:
    return json.dumps({"error": msg})


# ---------------------------------------------------------------------------------------- msgpack

def metadata_message(policy: Policy) -> bytes:
    return codec.packb({"type": "metadata", "protocol": MSGPACK_PROTOCOL, "version": MSGPACK_VERSION,
                        **policy.metadata()})


def decode_msgpack(message: bytes | str) -> dict:
    if isinstance(message, str):
        raise RequestError("msgpack protocol: expected a binary message, got text")
    try:
        data = codec.unpackb(message)
    except codec.CodecError as e:
        raise RequestError(str(e)) from e
    if not isinstance(data, dict):
        raise RequestError(f"expected a map with 'observations', got {type(data).__name__}")
    return data


def _views(x, policy: Policy, what: str) -> tuple[np.ndarray, int]:
    s, v, o = policy.options.image_size, policy.num_views, policy.options
    if isinstance(x, np.ndarray) and x.ndim == 4:
        items = list(x)
    elif isinstance(x, (list, tuple)) and all(isinstance(i, np.ndarray) for i in x):
        items = list(x)
    elif isinstance(x, np.ndarray) and x.ndim == 3:
        items = [x]
    else:
        raise RequestError(f"{what}: expected a uint8 array (V, H, W, 3) or a list of (H, W, 3) arrays")
    if not 1 <= len(items) <= v:
        raise RequestError(f"{what}: {len(items)} views, expected 1..{v}")
    out = np.zeros((v, s, s, 3), np.uint8)
    for i, im in enumerate(items):
        a = resize_view(im, s, f"{what}[{i}]")
        out[i] = _swap(a) if o.swap_rb else a
    return out, len(items)


def msgpack_observation(d: Any, policy: Policy, what: str = "observation") -> Observation:
    if not isinstance(d, dict):
        raise RequestError(f"{what}: expected a map, got {type(d).__name__}")
    for k in ("images", "prompt", "state"):
        if k not in d:
            raise RequestError(f"{what}: missing field {k!r}")
    unknown = sorted(set(d) - {"images", "prompt", "state", "image_mask", "action_mask", "seed", "noise"})
    if unknown:
        raise RequestError(f"{what}: unknown field(s) {unknown}")
    images, n = _views(d["images"], policy, f"{what}.images")
    v = policy.num_views
    if d.get("image_mask") is None:
        mask = np.arange(v) < n
    else:
        m = as_bool_mask(d["image_mask"], n, f"{what}.image_mask")
        mask = np.zeros((v,), bool)
        mask[:n] = m
    am = d.get("action_mask")
    am = np.ones((policy.action_dim,), bool) if am is None else as_bool_mask(am, policy.action_dim,
                                                                            f"{what}.action_mask")
    prompt = d["prompt"]
    if not isinstance(prompt, str) or not prompt.strip():
        raise RequestError(f"{what}.prompt: expected a non-empty string")
    return Observation(images, mask, prompt, as_state(d["state"], f"{what}.state"), am,
                       seed=parse_seed(d.get("seed"), f"{what}.seed"),
                       noise=make_noise(d.get("noise"), policy.horizon * policy.action_dim, f"{what}.noise"))


def msgpack_observations(data: dict, policy: Policy) -> list[Observation]:
    if "observations" in data:
        obs = data["observations"]
        if not isinstance(obs, (list, tuple)) or not obs:
            raise RequestError("observations: expected a non-empty list")
        return [msgpack_observation(o, policy, f"observations[{i}]") for i, o in enumerate(obs)]
    if "observation" in data:
        return [msgpack_observation(data["observation"], policy)]
    raise RequestError("missing field 'observations' (or 'observation')")


def msgpack_reply(actions: np.ndarray, timing: dict, request_id=None) -> bytes:
    return codec.packb({"type": "actions", "id": request_id, "actions": np.asarray(actions, np.float32),
                        "timing": timing})


def msgpack_error(msg: str, request_id=None) -> bytes:
    return codec.packb({"type": "error", "id": request_id, "error": msg})
