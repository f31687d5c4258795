"""Request/reply formats of the two protocols (pure functions, no I/O).

reference (the reference server's): one JSON text message per request
  {"image": [V x (H, W, 3) nested lists of integers 0..255, BGR], "state": [<= state_dim floats],
   "prompt": str, "image_mask": [V ints], "action_mask": [D ints]}
  -> a JSON list of H lists of D floats. Each image is cv2-resized (INTER_LINEAR) to 448 and, with
  `swap_rb` (default), BGR->RGB swapped. Pixel values must be integers (255.0 counts as one): floats
  such as [0, 1]-scaled images are rejected, not truncated to 0. Errors reply {"error": "..."} (the
  reference would drop the connection instead).

msgpack (evojax): binary msgpack with arrays as raw bytes (`codec`). On connect the server sends
  {"type": "metadata", "protocol": "evojax-msgpack", "version": 1, ...Policy.metadata()}.
  Request {"observations": [obs, ...]} (or {"observation": obs}), optional "id"; obs =
  {"images": uint8 (V', H, W, 3) array or list of (H, W, 3) arrays, V' <= V, any size, RGB unless
  the server swaps; "prompt": str; "state": float array (d,) raw; "image_mask": (V',) optional (all
  true); "action_mask": (D,) optional (all true); "seed": int optional; "noise": (H*D,) optional}.
  At most `RequestSpec.max_observations` observations per request.
  Reply {"type": "actions", "id", "actions": float32 (B, H, D), "timing": {...ms}}; errors
  {"type": "error", "id", "error": "..."} (the request's id when it could be read).

Prompts: any string; an empty one is served as the reference does (its tokenized prompt is the image
prefix and a newline) unless `strict_prompts`. `decode_request` runs in the server's decoder
processes, so it takes a picklable `RequestSpec` (a `Policy` is accepted too and read for one).
"""

from __future__ import annotations

import dataclasses
import json
import time
from typing import Any

import numpy as np

from evojax.serving import codec
from evojax.serving.policy import (
    Observation,
    Policy,
    RequestError,
    as_bool_mask,
    as_state,
    check_prompt,
    make_noise,
    parse_seed,
    resize_view,
)

PROTOCOLS = ("reference", "msgpack")
REFERENCE_FIELDS = ("image", "state", "prompt", "image_mask", "action_mask")
MSGPACK_PROTOCOL, MSGPACK_VERSION = "evojax-msgpack", 1
MAX_OBSERVATIONS = 32  # default cap on observations per msgpack request
# default cap on what one request decodes to (its views resized to image_size): 32 observations of
# three 448² views are 57.8 MB
MAX_REQUEST_MB = 64
MIN_IMAGE_SIZE = 8  # default smallest image side accepted (pixels)
TOKEN_ENV = "EVOJAX_SERVER_TOKEN"  # the shared token of server and clients (--token)


@dataclasses.dataclass(frozen=True)
class RequestSpec:
    """What decoding a request needs to know of the served policy (picklable)."""

    num_views: int
    image_size: int
    swap_rb: bool
    action_dim: int
    horizon: int
    strict_prompts: bool = False
    max_observations: int = MAX_OBSERVATIONS
    max_decoded_bytes: int = MAX_REQUEST_MB * 1_000_000
    min_image_size: int = MIN_IMAGE_SIZE

    def check_decoded_size(self, n: int, what: str = "observations") -> None:
        """RequestError when n observations decode to more than `max_decoded_bytes`; raised before
        anything is decoded (every observation holds num_views views of image_size²x3 bytes)."""
        per = self.num_views * self.image_size * self.image_size * 3
        if n * per > self.max_decoded_bytes:
            raise RequestError(
                f"{what}: {n} observation(s) decode to {n * per / 1e6:.1f} MB ({self.num_views} "
                f"views of {self.image_size}x{self.image_size}x3 bytes each), above the server's "
                f"{self.max_decoded_bytes / 1e6:g} MB per request (--max-request-mb)"
            )

    @staticmethod
    def of(policy: Policy, **kw) -> RequestSpec:
        o = policy.options
        return RequestSpec(
            policy.num_views,
            o.image_size,
            o.swap_rb,
            policy.action_dim,
            policy.horizon,
            o.strict_prompts,
            **kw,
        )


def _spec(x) -> RequestSpec:
    return x if isinstance(x, RequestSpec) else RequestSpec.of(x)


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
        raise RequestError(
            f"expected a JSON object with fields {list(REFERENCE_FIELDS)}, got "
            f"{type(data).__name__}"
        )
    return data


def reference_image(im, what: str = "image") -> np.ndarray:
    """One reference image: nested lists (or an array) of integers 0..255 -> uint8 (H, W, C).

    Integral floats (255.0) are accepted; any other float (0.5 of a [0, 1]-scaled image), NaN, a
    value outside 0..255, a bool or a non-number raises RequestError (never a silent truncation)."""
    if isinstance(im, np.ndarray) and im.dtype == np.uint8:
        return im
    try:
        a = np.asarray(im)
    except (ValueError, TypeError, OverflowError) as e:
        raise RequestError(f"{what}: not an (H, W, 3) list of integers 0..255: {e}") from e
    if a.dtype.kind not in "iuf":
        raise RequestError(f"{what}: expected integers 0..255, got {a.dtype.name} values")
    if a.dtype.kind == "f":
        frac = ~np.isfinite(a) | (a != np.floor(a))
        if frac.any():
            bad = a.reshape(-1)[int(np.argmax(frac.reshape(-1)))]
            fin = a[np.isfinite(a)]
            hint = (
                " (an image scaled to [0, 1]? send round(255 * x))"
                if (fin.size and fin.min() >= 0 and fin.max() <= 1)
                else ""
            )
            raise RequestError(f"{what}: pixel values must be integers 0..255, got {bad!r}{hint}")
    if a.size and (a.min() < 0 or a.max() > 255):
        raise RequestError(
            f"{what}: pixel values must be in 0..255, got min {a.min()!r}, max {a.max()!r}"
        )
    return a.astype(np.uint8)


def reference_observation(data: dict, spec: RequestSpec | Policy) -> Observation:
    """A reference request dict -> Observation, as the reference server prepares it."""
    spec = _spec(spec)
    missing = [k for k in REFERENCE_FIELDS if k not in data]
    if missing:
        raise RequestError(f"missing field(s) {missing} (expected {list(REFERENCE_FIELDS)})")
    v = spec.num_views
    imgs = data["image"]
    if not isinstance(imgs, list) or len(imgs) != v:
        raise RequestError(
            f"image: expected a list of exactly {v} images, got "
            f"{len(imgs) if isinstance(imgs, list) else type(imgs).__name__}"
        )
    spec.check_decoded_size(1, "image")
    views = []
    for i, im in enumerate(imgs):
        a = resize_view(
            reference_image(im, f"image[{i}]"), spec.image_size, f"image[{i}]", spec.min_image_size
        )
        views.append(_swap(a) if spec.swap_rb else a)
    prompt = check_prompt(data["prompt"], spec.strict_prompts, "prompt")
    return Observation(
        np.stack(views),
        as_bool_mask(data["image_mask"], v, "image_mask"),
        prompt,
        as_state(data["state"]),
        as_bool_mask(data["action_mask"], spec.action_dim, "action_mask"),
        seed=parse_seed(data.get("seed"), "seed"),
    )


def encode_reference_reply(actions: np.ndarray) -> str:
    """(H, D) -> JSON list of H lists of D floats."""
    return json.dumps(np.asarray(actions, np.float32).tolist())


def reference_error(msg: str) -> str:
    return json.dumps({"error": msg})


# ---------------------------------------------------------------------------------------- msgpack


def metadata_message(policy: Policy) -> bytes:
    return codec.packb(
        {
            "type": "metadata",
            "protocol": MSGPACK_PROTOCOL,
            "version": MSGPACK_VERSION,
            **policy.metadata(),
        }
    )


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


def _views(x, spec: RequestSpec, what: str) -> tuple[np.ndarray, int]:
    s, v = spec.image_size, spec.num_views
    if (
        isinstance(x, np.ndarray)
        and x.ndim == 4
        or isinstance(x, (list, tuple))
        and all(isinstance(i, np.ndarray) for i in x)
    ):
        items = list(x)
    elif isinstance(x, np.ndarray) and x.ndim == 3:
        items = [x]
    else:
        raise RequestError(
            f"{what}: expected a uint8 array (V, H, W, 3) or a list of (H, W, 3) arrays"
        )
    if not 1 <= len(items) <= v:
        raise RequestError(f"{what}: {len(items)} views, expected 1..{v}")
    out = np.zeros((v, s, s, 3), np.uint8)
    for i, im in enumerate(items):
        a = resize_view(im, s, f"{what}[{i}]", spec.min_image_size)
        out[i] = _swap(a) if spec.swap_rb else a
    return out, len(items)


def msgpack_observation(
    d: Any, spec: RequestSpec | Policy, what: str = "observation"
) -> Observation:
    spec = _spec(spec)
    if not isinstance(d, dict):
        raise RequestError(f"{what}: expected a map, got {type(d).__name__}")
    for k in ("images", "prompt", "state"):
        if k not in d:
            raise RequestError(f"{what}: missing field {k!r}")
    unknown = sorted(
        set(d) - {"images", "prompt", "state", "image_mask", "action_mask", "seed", "noise"}
    )
    if unknown:
        raise RequestError(f"{what}: unknown field(s) {unknown}")
    images, n = _views(d["images"], spec, f"{what}.images")
    v = spec.num_views
    if d.get("image_mask") is None:
        mask = np.arange(v) < n
    else:
        m = as_bool_mask(d["image_mask"], n, f"{what}.image_mask")
        mask = np.zeros((v,), bool)
        mask[:n] = m
    am = d.get("action_mask")
    am = (
        np.ones((spec.action_dim,), bool)
        if am is None
        else as_bool_mask(am, spec.action_dim, f"{what}.action_mask")
    )
    prompt = check_prompt(d["prompt"], spec.strict_prompts, f"{what}.prompt")
    return Observation(
        images,
        mask,
        prompt,
        as_state(d["state"], f"{what}.state"),
        am,
        seed=parse_seed(d.get("seed"), f"{what}.seed"),
        noise=make_noise(d.get("noise"), spec.horizon * spec.action_dim, f"{what}.noise"),
    )


def msgpack_observations(data: dict, spec: RequestSpec | Policy) -> list[Observation]:
    spec = _spec(spec)
    if "observations" in data:
        obs = data["observations"]
        if not isinstance(obs, (list, tuple)) or not obs:
            raise RequestError("observations: expected a non-empty list")
        if len(obs) > spec.max_observations:
            raise RequestError(
                f"observations: {len(obs)} in one request, the server takes at most "
                f"{spec.max_observations} (--max-observations)"
            )
        spec.check_decoded_size(len(obs))
        return [msgpack_observation(o, spec, f"observations[{i}]") for i, o in enumerate(obs)]
    if "observation" in data:
        spec.check_decoded_size(1, "observation")
        return [msgpack_observation(data["observation"], spec)]
    raise RequestError("missing field 'observations' (or 'observation')")


def decode_request(
    protocol: str, message: str | bytes, spec: RequestSpec
) -> tuple[list[Observation], Any, float]:
    """One websocket message -> (observations, request id or None, decode_ms).

    Raises RequestError naming the problem, with `request_id` set when the message carried one."""
    t0 = time.perf_counter()
    rid = None
    try:
        if protocol == "reference":
            if isinstance(message, bytes):
                try:
                    message = message.decode("utf-8", errors="strict")
                except UnicodeDecodeError as e:
                    raise RequestError(f"binary message is not UTF-8 JSON text: {e}") from e
            obs = [reference_observation(decode_reference(message), spec)]
        else:
            data = decode_msgpack(message)
            rid = data.get("id")
            obs = msgpack_observations(data, spec)
    except RequestError as e:
        e.request_id = rid
        raise
    return obs, rid, 1e3 * (time.perf_counter() - t0)


def msgpack_reply(actions: np.ndarray, timing: dict, request_id=None) -> bytes:
    return codec.packb(
        {
            "type": "actions",
            "id": request_id,
            "actions": np.asarray(actions, np.float32),
            "timing": timing,
        }
    )


def msgpack_error(msg: str, request_id=None) -> bytes:
    return codec.packb({"type": "error", "id": request_id, "error": msg})
