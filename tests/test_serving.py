"""Serving: reference-protocol and msgpack round trips, robustness, concurrency,
eval clients end to end.

One tiny random-weight checkpoint (H=50, D=24, state 24, as served) and one compiled Policy (buckets
1 and 2) are shared by the module; servers of both protocols run in background threads.
"""

import concurrent.futures
import importlib.util
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest

from evojax.evaluation import libero_client, metaworld_client
from evojax.serving import codec
from evojax.serving.client import InProcessReference, PolicyClient, ReferenceClient, ServerError
from evojax.serving.policy import Policy, ServingOptions
from evojax.serving.server import PolicyServer
from evojax.testing.random_weights import example_norm_stats, write_random_checkpoint

SEQ = 64


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return write_random_checkpoint(
        str(tmp_path_factory.mktemp("serving") / "ckpt"),
        seed=0,
        norm_stats=example_norm_stats(8, 4, seed=1),
        prompt_length=SEQ,
    )


@pytest.fixture(scope="module")
def policy(ckpt):
    p = Policy.from_checkpoint(
        ckpt, ServingOptions(batch_sizes=(1, 2), seed=7)
    )  # seq_len: the checkpoint's
    assert p.options.seq_len == SEQ and p.prompts.max_length == SEQ
    return p


@pytest.fixture(scope="module")
def ref_server(policy):
    s = PolicyServer(policy, "reference", "127.0.0.1", 0, batch_wait_ms=20.0).start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def mp_server(ckpt, policy):
    # same compiled program, RGB images (no swap) for the msgpack protocol
    s = PolicyServer(
        policy.with_options(swap_rb=False), "msgpack", "127.0.0.1", 0, batch_wait_ms=20.0
    ).start()
    yield s
    s.stop()


def _mw_request(seed=0, size=480, as_lists=True):
    """A Meta-World step's request, built by the Meta-World client from a random frame and obs."""
    rng = np.random.default_rng(seed)
    frame = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    obs = rng.uniform(-1, 1, 39)
    return metaworld_client.build_request(frame, obs, "reach", as_lists), frame, obs


def _small_request(seed=0, size=16):
    """A reference-format request with small images (the server resizes any size to 448)."""
    rng = np.random.default_rng(seed)
    return {
        "image": [rng.integers(0, 256, (size, size, 3)).tolist() for _ in range(3)],
        "state": rng.uniform(-1, 1, 8).tolist(),
        "prompt": "reach the goal",
        "image_mask": [1, 0, 0],
        "action_mask": [1] * 4 + [0] * 20,
    }


def _in_process(policy, request, seed, pad_quirk=True):
    """Independent path: prepare as the spec says, then jitted `sample_chunk` with rng=key(seed)."""
    import cv2
    import jax

    from evojax.models import evo_depth as ed

    imgs = np.stack(
        [
            cv2.cvtColor(cv2.resize(np.array(i, np.uint8), (448, 448)), cv2.COLOR_BGR2RGB)
            for i in request["image"]
        ]
    )
    st = policy.norm_stats["metaworld"]
    lo, hi = (
        np.pad(np.asarray(st["observation.state"][k], np.float32), (0, 16)) for k in ("min", "max")
    )
    state = np.pad(np.asarray(request["state"], np.float32), (0, 16))
    state = np.clip(
        2 * (state - lo) / (hi - lo + 1e-8) - 1, -1, 1
    )  # padded, then normalized (quirk)
    if not pad_quirk:
        state[8:] = 0.0
    mask = np.asarray(request["image_mask"], bool)
    enc = policy.prompts.encode([request["prompt"]], mask[None])
    obs = dict(
        images=imgs[None],
        image_mask=mask[None],
        input_ids=enc["input_ids"],
        attention_mask=enc["attention_mask"],
        state=state[None],
        action_mask=np.asarray(request["action_mask"], bool)[None],
    )
    model = ed.EvoDepth(policy.cfg)
    sample = jax.jit(lambda v, o, k: ed.sample_chunk(model, v, o, k))
    raw = np.asarray(sample(policy.variables, obs, jax.random.key(seed)))[0]
    alo, ahi = (np.pad(np.asarray(st["action"][k], np.float32), (0, 20)) for k in ("min", "max"))
    return raw, (raw + 1) / 2 * (ahi - alo + 1e-8) + alo


def test_reference_round_trip_matches_in_process(policy, ref_server):
    req, _, _ = _mw_request(0)
    assert json.loads(json.dumps(req)) == req  # plain JSON types, as the reference client sends
    seed = ref_server.policy.options.seed + ref_server.policy._counter  # the server's next seed
    with ReferenceClient(ref_server.url) as c:
        reply = json.loads(c.send_raw(json.dumps(req)))
    assert isinstance(reply, list) and len(reply) == 50 and all(len(r) == 24 for r in reply)
    raw, expect = _in_process(policy, req, seed)
    np.testing.assert_allclose(np.asarray(reply), expect, rtol=0, atol=5e-7)  # bit-equal on x86 CPU
    # the comparison is sharp enough to see the state-padding quirk (random weights make it small)
    assert np.abs(_in_process(policy, req, seed, pad_quirk=False)[1] - expect).max() > 1e-6
    assert policy.normalize_state(np.zeros(8, np.float32))[8:].tolist() == [-1.0] * 16


def test_quirk_switches(policy):
    p = policy.with_options(pad_state_before_norm=False, denormalize=False)
    s = np.linspace(-0.5, 0.5, 8).astype(np.float32)
    a, b = policy.normalize_state(s), p.normalize_state(s)
    np.testing.assert_allclose(a[:8], b[:8], atol=1e-6)
    assert b[8:].tolist() == [0.0] * 16 and a[8:].tolist() == [-1.0] * 16
    x = np.full((1, 50, 24), 0.25, np.float32)
    assert np.array_equal(p.denormalize_actions(x), x) and not np.allclose(
        policy.denormalize_actions(x), x
    )
    req, _, _ = _mw_request(1, as_lists=False)
    from evojax.serving import protocols as P

    p = policy.with_options(swap_rb=False)
    a1 = P.reference_observation(req, policy).images
    a2 = P.reference_observation(req, p).images
    assert np.array_equal(a1, a2[..., ::-1])
    with pytest.raises(ValueError, match="new Policy"):
        policy.with_options(image_size=224)


def test_seeded_request_batched_equals_single(policy):
    """A seed gives the same chunk alone or inside a batch (noise drawn per observation)."""
    from evojax.serving import protocols as P

    reqs = [dict(_mw_request(i, as_lists=False)[0], seed=100 + i) for i in range(2)]
    obs = [P.reference_observation(r, policy) for r in reqs]
    both, timing = policy.infer(obs)
    one, _ = policy.infer(obs[1:])
    assert timing["buckets"] == [2]
    np.testing.assert_allclose(both[1], one[0], rtol=1e-5, atol=1e-5)
    assert not np.allclose(both[0], both[1])


def test_msgpack_round_trip(policy, mp_server):
    rng = np.random.default_rng(3)
    imgs = rng.integers(0, 256, (2, 96, 128, 3), dtype=np.uint8)  # 2 views of another size
    obs = {
        "images": imgs,
        "prompt": "push the block",
        "state": rng.normal(size=8).astype(np.float32),
        "action_mask": np.array([1] * 4 + [0] * 20, bool),
        "seed": 5,
    }
    noise = rng.uniform(-1, 1, 50 * 24).astype(np.float32)
    with PolicyClient(mp_server.url) as c:
        meta = c.metadata
        assert (meta["horizon"], meta["action_dim"], meta["num_views"]) == (50, 24, 3)
        assert meta["norm_stats_id"] and meta["quirks"]["swap_rb"] is False
        assert meta["model_config"]["expert"]["horizon"] == 50
        one = c.infer(obs)
        assert one.shape == (50, 24) and one.dtype == np.float32
        assert {"decode_ms", "queue_ms", "device_ms", "total_ms"} <= set(c.last_timing)
        batch = c.infer([obs, dict(obs, noise=noise, seed=None)])
        assert batch.shape == (2, 50, 24)
    np.testing.assert_allclose(batch[0], one, rtol=1e-5, atol=1e-5)
    # the same observation in-process (host resize, no swap, mask [1, 1, 0])
    from evojax.serving import protocols as P

    o = P.msgpack_observation(obs, mp_server.policy)
    assert o.image_mask.tolist() == [True, True, False]
    np.testing.assert_allclose(mp_server.policy.infer([o])[0][0], one, rtol=1e-5, atol=1e-5)
    o.noise, o.seed = noise, None
    np.testing.assert_allclose(mp_server.policy.infer([o])[0][0], batch[1], rtol=1e-5, atol=1e-5)


def test_codec_rejects_unsafe_payloads():
    a = {"x": np.arange(6, dtype=np.int16).reshape(2, 3), "y": [np.float32(1.5), "s"]}
    b = codec.unpackb(codec.packb(a))
    assert (
        b["x"].dtype == np.int16
        and b["x"].tolist() == [[0, 1, 2], [3, 4, 5]]
        and b["y"] == [1.5, "s"]
    )
    import msgpack

    with pytest.raises(codec.CodecError, match="not allowed"):
        codec.unpackb(msgpack.packb(msgpack.ExtType(42, msgpack.packb(["object", [1], b"x" * 8]))))
    with pytest.raises(codec.CodecError, match="bytes"):
        codec.unpackb(msgpack.packb(msgpack.ExtType(42, msgpack.packb(["float32", [3], b"x" * 8]))))
    with pytest.raises(codec.CodecError, match="not allowed"):
        codec.packb({"x": np.array([object()])})


def test_malformed_requests_get_errors_and_connection_survives(ref_server, mp_server):
    good = _small_request(2)
    bad = {
        "not json": "{image:",
        "missing field": json.dumps({k: v for k, v in good.items() if k != "state"}),
        "2 images": json.dumps(dict(good, image=good["image"][:2])),
        "bad shape": json.dumps(dict(good, image=[[[1, 2]]] * 3)),
        "out of range": json.dumps(dict(good, image=[[[[300, 0, 0]]]] * 3)),
        "nan state": json.dumps(good).replace(str(good["state"][0]), "NaN", 1),
        "long state": json.dumps(dict(good, state=[0.0] * 30)),
        "mask length": json.dumps(dict(good, action_mask=[1] * 7)),
        "list": "[1, 2]",
    }
    want = {
        "not json": "JSON",
        "missing field": "state",
        "2 images": "exactly 3",
        "bad shape": "image[0]",
        "out of range": "image[0]",
        "nan state": "non-finite",
        "long state": "state",
        "mask length": "action_mask",
        "list": "object",
    }
    with ReferenceClient(ref_server.url) as c:
        for name, text in bad.items():
            reply = json.loads(c.send_raw(text))
            assert isinstance(reply, dict) and want[name] in reply["error"], (name, reply)
        assert np.asarray(c(good)).shape == (50, 24)  # still usable
    with PolicyClient(mp_server.url) as c:
        c.ws.send(b"\xc1garbage")
        assert "msgpack" in codec.unpackb(c.ws.recv(30))["error"]
        c.ws.send("text frame")
        assert "binary" in codec.unpackb(c.ws.recv(30))["error"]
        cases = [
            ({"images": np.zeros((4, 8, 8, 3), np.uint8), "prompt": "x", "state": [0.0]}, "views"),
            (
                {"images": np.zeros((1, 8, 8, 3), np.float32), "prompt": "x", "state": [0.0]},
                "uint8",
            ),
            ({"images": np.zeros((1, 8, 8, 3), np.uint8), "prompt": 3, "state": [0.0]}, "prompt"),
            (
                {"images": np.zeros((1, 8, 8, 3), np.uint8), "prompt": "x", "state": [np.inf]},
                "non-finite",
            ),
            ({"images": np.zeros((1, 8, 8, 3), np.uint8), "prompt": "x"}, "state"),
            (
                {
                    "images": np.zeros((1, 8, 8, 3), np.uint8),
                    "prompt": "x",
                    "state": [0.0],
                    "colour": 1,
                },
                "unknown",
            ),
            (
                {"images": np.zeros((1, 8, 8, 3), np.uint8), "prompt": "a <img> b", "state": [0.0]},
                "reserved",
            ),
        ]
        for obs, msg in cases:
            with pytest.raises(ServerError, match=msg):
                c.infer(obs)
        assert c.infer(
            {"images": np.zeros((1, 8, 8, 3), np.uint8), "prompt": "x", "state": [0.0]}
        ).shape == (50, 24)


def test_concurrent_clients_batched_and_isolated(ref_server, mp_server):
    """Simultaneous clients are served (batched), a stalled and a dying client do not block the
    rest."""
    # a client that opens TCP and never finishes the handshake, and one that sends and vanishes
    stall = socket.create_connection(("127.0.0.1", mp_server.port))
    stall.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
    dying = PolicyClient(mp_server.url)
    dying.ws.send(
        codec.packb(
            {
                "id": 1,
                "observations": [
                    {"images": np.zeros((1, 8, 8, 3), np.uint8), "prompt": "go", "state": [0.0]}
                ],
            }
        )
    )
    dying.ws.socket.close()
    results, sizes, errors = {}, [], []
    barrier = threading.Barrier(4)

    def work(i):
        try:
            with PolicyClient(mp_server.url) as c:
                obs = {
                    "images": np.full((1, 16, 16, 3), 10 * i, np.uint8),
                    "prompt": f"task {i}",
                    "state": [0.1 * i],
                    "seed": i,
                }
                barrier.wait(30)
                results[i] = []
                for _ in range(2):
                    results[i].append(c.infer(obs))
                    sizes.append(c.last_timing["batch_size"])
        except Exception as e:
            errors.append(repr(e))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    t0 = time.time()
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors and len(results) == 4, errors
    assert time.time() - t0 < 120
    for i in range(4):
        np.testing.assert_allclose(results[i][0], results[i][1], rtol=1e-5, atol=1e-5)  # same seed
    assert not np.allclose(results[0][0], results[1][0])
    assert max(sizes) == 2 and len(sizes) == 8  # requests that arrived together ran as one batch
    health = json.loads(
        urllib.request.urlopen(f"http://127.0.0.1:{mp_server.port}/healthz", timeout=30).read()
    )
    assert health["status"] == "ok" and health["protocol"] == "msgpack" and health["requests"] >= 8
    stall.close()


class FakeMetaWorldEnv:
    """Meta-World's gymnasium API: 39-d obs, 4-d Box actions, rgb_array render, info['success']."""

    class Box:
        low, high = -np.ones(4, np.float32), np.ones(4, np.float32)

    def __init__(self, succeed_at=None):
        self.action_space, self.succeed_at, self.actions = self.Box(), succeed_at, []

    def reset(self, seed=None):
        self.t, self.actions = 0, []
        return np.linspace(0, 1, 39), {}

    def render(self):
        img = np.zeros((448, 448, 3), np.uint8)
        img[:224] = (255, 0, 0)  # red top half
        return img

    def step(self, a):
        self.actions.append(np.asarray(a))
        self.t += 1
        assert self.t <= 500, "stepped past max_path_length"
        ok = self.succeed_at is not None and self.t >= self.succeed_at
        return np.full(39, 0.01 * self.t), 0.0, False, self.t >= 500, {"success": float(ok)}


def test_metaworld_request_layout():
    img = FakeMetaWorldEnv().render()
    req = metaworld_client.build_request(img, np.arange(39.0), "reach")
    sent = np.array(req["image"][0], np.uint8)
    assert (
        sent.shape == (448, 448, 3)
        and req["image_mask"] == [1, 0, 0]
        and req["state"] == list(range(8))
    )
    assert req["action_mask"] == [1] * 4 + [0] * 20 and not np.any(np.array(req["image"][1]))
    # rotated 180°: red moves to the bottom; sent BGR: red in channel 2;
    # 2/3 crop: 1/4 of 448 border gone
    assert sent[-1, 0].tolist() == [0, 0, 255] and sent[0, 0].tolist() == [0, 0, 0]
    # --image-size: the same view at 112² (what demonstrations stored at --image-size 112 hold)
    small = metaworld_client.build_request(img, np.arange(39.0), "reach", image_size=112)
    assert [np.array(i).shape for i in small["image"]] == [(112, 112, 3)] * 3
    view = np.array(small["image"][0], np.uint8)
    assert view[-1, 0].tolist() == [0, 0, 255] and view[0, 0].tolist() == [0, 0, 0]
    assert view[..., ::-1].tolist() == metaworld_client.reference_view(img, 112).tolist()


def test_metaworld_episode_end_to_end(policy, ref_server):
    """A full 400-step episode (fake env, in-process policy),
    then episodes through the reference server."""
    env = FakeMetaWorldEnv()
    r = metaworld_client.run_episode(
        env, InProcessReference(policy), "reach", max_steps=400, as_lists=False
    )
    assert (r["steps"], r["requests"], r["success"]) == (400, 24, False)  # ceil(400 / 17) chunks
    assert all(np.all(np.abs(a) <= 1) for a in env.actions) and len(env.actions) == 400  # clipped
    res = metaworld_client.evaluate(
        InProcessReference(policy),
        ["reach", "push"],
        1,
        lambda t, e: FakeMetaWorldEnv(succeed_at=20),
        show_progress=False,
        as_lists=False,
        log=lambda *_: None,
    )
    assert res["per_task"] == {"reach": 1.0, "push": 1.0} and res["records"][0]["steps"] == 20
    assert res["records"][0]["requests"] == 2
    with ReferenceClient(
        ref_server.url
    ) as client:  # through the server: JSON lists as the reference sends
        r = metaworld_client.run_episode(FakeMetaWorldEnv(succeed_at=5), client, "reach")
    assert (r["steps"], r["requests"], r["success"]) == (5, 1, True)
    assert res["per_difficulty"] == {"easy": 1.0, "hard": 1.0} and res["overall"] == 1.0
    assert len(metaworld_client.MT50) == 50 and len(set(metaworld_client.MT50)) == 50


_REAL_MW_CLIENT = r"""
import json, sys
import numpy as np
from evojax.evaluation import metaworld_client as mw
from evojax.serving.client import ReferenceClient

class Recording(ReferenceClient):
    def send_raw(self, text):
        self.sent.append(json.loads(text))
        return super().send_raw(text)

url, out = sys.argv[1:3]
envs = mw.MetaWorldTaskEnvs(seed=0)
obs0 = mw._reset(envs("reach", 0)).tolist()
with Recording(url) as client:
    client.sent = []
    r = mw.run_episode(envs("reach", 0), client, mw.task_prompt("reach"), max_steps=20)
    req = client.sent[0]
envs.close()
layout = {"keys": sorted(req), "image": [np.asarray(i).shape for i in req["image"]],
          "image_types": sorted({type(v).__name__ for v in req["image"][0][0][0]}),
          "dummy_max": max(int(np.max(i)) for i in req["image"][1:]),
          "first_max": int(np.max(req["image"][0])),
          "state": req["state"], "obs0": obs0, "prompt": req["prompt"],
          "image_mask": req["image_mask"],
          "action_mask": req["action_mask"], "requests": len(client.sent)}
json.dump({"episode": r, "layout": layout}, open(out, "w"))
"""


@pytest.mark.skipif(
    importlib.util.find_spec("metaworld") is None, reason="needs requirements/metaworld.txt"
)
def test_real_metaworld_episode(ref_server, tmp_path):
    """The real Meta-World `reach` env (MuJoCo, EGL; a subprocess so MuJoCo picks EGL at import) for
    two chunks through the server;
    the first request has the reference Meta-World client's layout."""
    env = dict(
        os.environ,
        MUJOCO_GL="egl",
        PYOPENGL_PLATFORM="egl",
        PYTHONPATH=os.getcwd() + os.pathsep + os.environ.get("PYTHONPATH", ""),
    )
    out = tmp_path / "mw.json"
    p = subprocess.run(
        [sys.executable, "-c", _REAL_MW_CLIENT, ref_server.url, str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(out.read_text())
    ep, lay = res["episode"], res["layout"]
    assert (ep["steps"], ep["requests"], lay["requests"]) == (20, 2, 2)  # 17 + 3 actions
    assert lay["keys"] == ["action_mask", "image", "image_mask", "prompt", "state"]
    assert lay["image"] == [[448, 448, 3]] * 3 and lay["image_types"] == ["int"]
    assert lay["dummy_max"] == 0 and lay["first_max"] > 0  # one rendered view, two black dummies
    assert lay["state"] == pytest.approx(lay["obs0"][:8]) and len(lay["state"]) == 8
    assert lay["prompt"] == "reach" and lay["image_mask"] == [1, 0, 0]
    assert lay["action_mask"] == [1, 1, 1, 1] + [0] * 20


@pytest.mark.skipif(
    importlib.util.find_spec("metaworld") is None, reason="needs requirements/metaworld.txt"
)
def test_metaworld_parallel_eval(ref_server, tmp_path):
    """Two worker processes (real env, 64² renders) against the batching server: one chunk per
    episode, records in (task, episode) order, the first episode's video,
    the table with Wilson intervals."""
    from evojax.evaluation import metaworld_eval

    assert (
        len(metaworld_eval.parse_tasks("mt10")) == 10
        and len(metaworld_eval.parse_tasks(["mt50"])) == 50
    )
    assert metaworld_eval.parse_tasks(["reach", "push-v3"]) == ["reach", "push"]
    res = metaworld_eval.evaluate_parallel(
        ref_server.url,
        ["reach", "handle-press"],
        2,
        workers=2,
        render_size=64,
        max_steps=17,
        video_dir=str(tmp_path),
        show_progress=False,
    )
    assert [(r["task"], r["episode"], r["requests"], r["steps"]) for r in res["records"]] == [
        ("reach", 0, 1, 17),
        ("reach", 1, 1, 17),
        ("handle-press", 0, 1, 17),
        ("handle-press", 1, 1, 17),
    ]
    assert sorted(os.listdir(tmp_path)) == ["handle-press_ep0.mp4", "reach_ep0.mp4"]
    row = res["rows"][0]
    assert (row["task"], row["episodes"], row["successes"], row["difficulty"]) == (
        "reach",
        2,
        0,
        "easy",
    )
    assert row["ci95"][0] == 0.0 and 0.5 < row["ci95"][1] < 0.9
    table = metaworld_eval.format_table(res)
    assert "reach" in table and "episodes/min with 2 workers" in table


class FakeLibero:
    """LIBERO's benchmark/env API (task suite, init states, OffScreenRenderEnv)."""

    class Task:
        language, problem_folder, bddl_file = "put the bowl on the plate", "p", "b.bddl"

    class Suite:
        n_tasks = 2

        def get_task(self, i):
            return FakeLibero.Task()

        def get_task_init_states(self, i):
            return [np.full(3, k) for k in range(5)]

    class Env:
        def __init__(self, done_at):
            self.done_at, self.actions = done_at, []

        def seed(self, s):
            self.s = s

        def reset(self):
            self.t = 0

        def _obs(self):
            img = np.zeros((448, 448, 3), np.uint8)
            img[0, 0] = (1, 2, 3)
            return {
                "agentview_image": img,
                "robot0_eye_in_hand_image": img,
                "robot0_eef_pos": np.ones(3),
                "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
                "robot0_gripper_qpos": np.array([0.02, -0.02]),
            }

        def set_init_state(self, s):
            return self._obs()

        def step(self, a):
            assert len(a) == 7
            self.actions.append(list(a))
            self.t += 1
            return self._obs(), 0.0, self.done_at is not None and self.t >= self.done_at, {}

    def __init__(self, done_at=None):
        self.envs, self.done_at = [], done_at

    def api(self):
        def make(task, res, seed):
            self.envs.append(FakeLibero.Env(self.done_at))
            return self.envs[-1]

        return {"libero_spatial": FakeLibero.Suite, "libero_10": FakeLibero.Suite}, make


def test_libero_client_with_fake_env(ref_server):
    req = libero_client.build_request(FakeLibero.Env(None)._obs(), "x")
    assert req["image_mask"] == [1, 1, 0] and req["action_mask"] == [1] * 7 + [0] * 17
    assert np.array(req["image"][0], np.uint8)[-1, -1].tolist() == [
        1,
        2,
        3,
    ]  # rotated 180°, RGB kept
    assert req["state"] == [1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.02, -0.02]
    assert libero_client.suite_settings("libero_10") == (20, 520, 26)
    assert libero_client.suite_settings("libero_goal", plus=True) == (15, 900, 60)
    assert libero_client.gripper_remap([0] * 6 + [0.7]) == [0.0] * 6 + [-1.0]
    fake = FakeLibero()
    res = libero_client.evaluate(
        InProcessReference(ref_server.policy),
        ["libero_spatial"],
        episodes=1,
        task_indices=[0],
        api=fake.api(),
        show_progress=False,
        as_lists=False,
        log=lambda *_: None,
    )
    r = res["libero_spatial"]
    assert (
        r["episodes"] == 1 and r["records"][0]["requests"] == 27 and r["records"][0]["steps"] == 216
    )
    acts = fake.envs[0].actions
    assert (
        len(acts) == 10 + 216
        and acts[:10] == [[0.0] * 7] * 10
        and {a[6] for a in acts[10:]} <= {-1.0, 1.0}
    )
    fake2 = FakeLibero(done_at=13)
    with ReferenceClient(ref_server.url) as client:
        res2 = libero_client.evaluate(
            client,
            ["libero_10"],
            episodes=1,
            task_indices=[1],
            api=fake2.api(),
            show_progress=False,
            log=lambda *_: None,
        )
    assert (
        res2["libero_10"]["success_rate"] == 1.0
        and res2["libero_10"]["records"][0]["requests"] == 1
    )
    assert len(fake2.envs[0].actions) == 13


def test_cli_parses_and_sets_quirks():
    from evojax.serving.__main__ import build_parser, options_from_args

    o = options_from_args(
        build_parser().parse_args(["ck", "--protocol", "msgpack", "--batch-sizes", "1,4"])
    )
    assert (o.swap_rb, o.pad_state_before_norm, o.denormalize, o.batch_sizes) == (
        False,
        True,
        True,
        (1, 4),
    )
    o = options_from_args(
        build_parser().parse_args(["ck", "--no-pad-state-before-norm", "--return-normalized"])
    )
    assert (o.swap_rb, o.pad_state_before_norm, o.denormalize, o.attention) == (
        True,
        False,
        False,
        "auto",
    )
    assert (
        options_from_args(build_parser().parse_args(["ck", "--attention", "xla"])).attention
        == "xla"
    )


def test_attention_choice_reaches_the_model(policy, ckpt):
    """--attention auto on a CPU keeps XLA's attention; 'cudnn' there is refused, naming why."""
    from evojax.serving.policy import Policy, ServingOptions

    assert policy.metadata()["attention"] == "xla"
    assert policy.cfg.idem.attention_impl is None
    with pytest.raises(ValueError, match="needs a GPU"):
        Policy.from_checkpoint(
            ckpt,
            ServingOptions(attention="cudnn", warmup=False),
            tokenizer=policy.prompts.tokenizer,
        )


def test_random_variables_on_device_match_the_model_shapes():
    """The benchmarks' on-device fill: every leaf has the init's shape and dtype, N(0, std) weights
    and norm scales around 1, leaves of one shape differ,
    and the host (numpy) fill has the same structure."""
    import jax
    from flax.core import meta

    from evojax.models import evo_depth as ed
    from evojax.testing.random_weights import random_variables

    cfg = ed.EvoDepthConfig.tiny()
    dev = random_variables(cfg, seed=3, std=0.05, on_device=True)
    host = random_variables(cfg, seed=3, std=0.05)
    ref = jax.eval_shape(lambda k: meta.unbox(ed.init_variables(cfg, k, 1, 1)), jax.random.key(0))
    assert (
        jax.tree_util.tree_structure(dev)
        == jax.tree_util.tree_structure(ref)
        == jax.tree_util.tree_structure(host)
    )
    flat = jax.tree_util.tree_leaves_with_path(dev)
    for (path, x), r in zip(flat, jax.tree_util.tree_leaves(ref)):
        assert x.shape == r.shape and x.dtype == r.dtype, path
    big = [np.asarray(x, np.float32) for p, x in flat if x.size >= 1000]
    scales = [
        np.asarray(x, np.float32) for p, x in flat if str(getattr(p[-1], "key", p[-1])) == "scale"
    ]
    np.testing.assert_allclose(np.mean([b.std() for b in big]), 0.05, rtol=0.05)
    assert scales and abs(np.mean([s.mean() for s in scales]) - 1.0) < 0.01
    same_shape = {}
    for _p, x in flat:
        same_shape.setdefault((x.shape, str(x.dtype)), []).append(np.asarray(x, np.float32))
    pairs = [v for v in same_shape.values() if len(v) > 1 and v[0].size >= 1000]
    assert pairs and not any(np.array_equal(v[0], v[1]) for v in pairs)
    again = random_variables(cfg, seed=3, std=0.05, on_device=True)
    assert all(
        np.array_equal(a, b)
        for a, b in zip(jax.tree_util.tree_leaves(dev), jax.tree_util.tree_leaves(again))
    )


def test_serving_helpers_import_without_websockets():
    """Benchmarks import `evojax.testing.random_weights` on machines without websockets (the GPU
    image)."""
    import subprocess
    import sys

    code = (
        "import sys; import evojax.testing.random_weights, evojax.serving.policy; "
        "assert 'websockets' not in sys.modules, "
        "sorted(m for m in sys.modules if 'websockets' in m)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------------------------------- hardening


def _aux_server(policy, protocol="reference", **kw):
    """A further server on a free port, decoding in threads (no decoder processes to start)."""
    host, workers = kw.pop("host", "127.0.0.1"), kw.pop("decode_workers", 0)
    return PolicyServer(policy, protocol, host, 0, decode_workers=workers, **kw).start()


def _healthz(port):
    return json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=30).read())


def test_defaults_bind_loopback_and_exposure_is_logged(policy, caplog, monkeypatch):
    import logging

    from evojax.serving.__main__ import build_parser, server_kwargs

    args = build_parser().parse_args(["ck"])
    assert args.host == "127.0.0.1" and args.token is None
    kw = server_kwargs(args)
    assert kw["ping_interval"] == 20 and kw["ping_timeout"] == 60 and kw["max_message"] is None
    assert kw["max_observations"] == 32

    def kwargs(*flags):
        return server_kwargs(build_parser().parse_args(["ck", *flags]))

    assert kwargs("--max-message-mb", "100")["max_message"] == 100_000_000  # the reference's limit
    assert kwargs("--ping-interval", "0")["ping_interval"] is None
    monkeypatch.setenv("EVOJAX_SERVER_TOKEN", "from-env")
    assert build_parser().parse_args(["ck"]).token == "from-env"
    s = PolicyServer(policy, "reference", decode_workers=0)
    assert s.host == "127.0.0.1" and s.max_message == 32_000_000 and s.ping_interval == 20
    assert (
        s.compression is None
        and server_kwargs(build_parser().parse_args(["ck", "--compression", "deflate"]))[
            "compression"
        ]
        == "deflate"
    )
    with caplog.at_level(logging.WARNING, logger="evojax.serving"):
        exposed = _aux_server(policy, host="0.0.0.0")
        exposed.stop()
    assert any(
        "reachable from other machines" in r.getMessage() and "no token" in r.getMessage()
        for r in caplog.records
    )


def test_token_checked_at_handshake(policy, monkeypatch):
    """With a token the handshake needs it (header or ?token=); /healthz stays open; without one a
    client that sends nothing connects (the reference's clients)."""
    from websockets.exceptions import InvalidStatus

    monkeypatch.delenv("EVOJAX_SERVER_TOKEN", raising=False)
    s = _aux_server(policy, token="s3cret")
    try:
        for url, token in ((s.url, None), (s.url, "wrong"), (s.url + "/?token=wrong", None)):
            with pytest.raises(InvalidStatus, match="401"):
                ReferenceClient(url, token=token)
        req = _small_request(4)
        with ReferenceClient(s.url, token="s3cret") as c:
            assert c(req).shape == (50, 24)
        with ReferenceClient(s.url + "/?token=s3cret") as c:  # a client that can only set the URL
            assert c(req).shape == (50, 24)
        monkeypatch.setenv("EVOJAX_SERVER_TOKEN", "s3cret")
        with ReferenceClient(s.url) as c:
            assert c(req).shape == (50, 24)
        h = _healthz(s.port)
        assert h["rejected_connections"] == 3 and h["requests"] == 3
    finally:
        s.stop()
    with pytest.raises(ValueError, match="empty token"):
        PolicyServer(policy, token="", decode_workers=0)


def test_keepalive_ping_drops_a_dead_peer(policy):
    """A peer that completed the handshake and then went silent (never answers pings) is dropped."""
    import base64

    s = _aux_server(policy, ping_interval=0.2, ping_timeout=0.3)
    try:
        dead = socket.create_connection(("127.0.0.1", s.port))
        key = base64.b64encode(os.urandom(16)).decode()
        dead.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        got = dead.recv(4096)
        assert b"101" in got.split(b"\r\n")[0]
        dead.settimeout(10)
        while b"keepalive ping timeout" not in got:  # the close frame after unanswered pings
            chunk = dead.recv(4096)
            assert chunk, got
            got += chunk
        dead.close()
    finally:
        s.stop()


def test_message_size_limit_is_configurable(policy):
    from websockets.exceptions import ConnectionClosed

    s = _aux_server(policy, max_message=20_000)
    try:
        with ReferenceClient(s.url) as c:
            with pytest.raises(ConnectionClosed) as e:
                c.send_raw(json.dumps(_small_request(5, size=40)))  # ~60 kB of JSON
            assert e.value.rcvd.code == 1009  # message too big
    finally:
        s.stop()


def test_health_answers_while_a_large_request_decodes(ref_server):
    """A 448² three-view JSON request takes seconds to inflate and parse: none of it runs on the
    event loop (deflate, which websockets inflates there, is declined; parsing runs in a decoder
    process), so /healthz keeps answering meanwhile."""
    req, _, _ = _mw_request(6)
    text = json.dumps(req)
    with ReferenceClient(ref_server.url, compression="deflate") as c:  # as the reference's clients
        assert c.ws.response.headers.get("Sec-WebSocket-Extensions") is None  # declined
    assert isinstance(ref_server.decode, concurrent.futures.ProcessPoolExecutor)
    latencies, stop = [], threading.Event()

    def poll():
        while not stop.is_set():
            t = time.perf_counter()
            _healthz(ref_server.port)
            latencies.append(time.perf_counter() - t)
            time.sleep(0.02)

    with ReferenceClient(ref_server.url) as c:
        poller = threading.Thread(target=poll)
        poller.start()
        try:
            for _ in range(2):
                assert len(json.loads(c.send_raw(text))) == 50
        finally:
            stop.set()
            poller.join(30)
    slow = sorted(latencies)[-2]  # one scheduling hiccup allowed; a GIL stall happens per request
    assert len(latencies) >= 10 and slow < 0.3, (len(latencies), sorted(latencies)[-5:])


def test_float_images_rejected_integral_floats_accepted(policy, ref_server):
    """Reference images are integers 0..255: [0, 1] floats are an error (not silently black)."""
    from evojax.serving import protocols as P

    req = _small_request(7)
    as_float = dict(req, image=[(np.asarray(im) / 255.0).tolist() for im in req["image"]])
    with (
        pytest.raises(ServerError, match=r"integers 0\.\.255.*\[0, 1\]"),
        ReferenceClient(ref_server.url) as c,
    ):
        c(as_float)
    integral = dict(req, image=[np.asarray(im, np.float64).tolist() for im in req["image"]])
    np.testing.assert_array_equal(
        P.reference_observation(integral, policy).images,
        P.reference_observation(req, policy).images,
    )
    for bad, msg in (
        (np.full((4, 4, 3), np.nan).tolist(), "integers"),
        ([[[True, False, True]]], "bool"),
        ([[["a", "b", "c"]]], "integers"),
        ([[[-1, 0, 0]]], "0..255"),
    ):
        with pytest.raises(ValueError, match=msg):
            P.reference_observation(dict(req, image=[bad] * 3), policy)


def test_msgpack_errors_echo_the_id_and_say_what_is_wrong(mp_server):
    obs = {"images": np.zeros((1, 8, 8, 3), np.uint8), "prompt": "x", "state": [0.0]}
    noise = np.zeros(50 * 24, np.float32)
    noise[7] = np.nan
    cases = [
        (
            {"id": 123, "observations": [{"images": obs["images"], "prompt": "x"}]},
            "missing field 'state'",
        ),
        ({"id": "abc", "observations": [dict(obs, prompt="a <img> b")]}, "reserved"),
        (
            {"id": 5, "observations": [dict(obs, noise=noise)]},
            "1 non-finite value(s) (NaN or inf), first at index 7",
        ),
        ({"id": 6, "observations": [dict(obs, noise=noise[:10])]}, "expected 1200 numbers"),
        ({"id": 9, "observations": [obs] * 33}, "at most 32"),
    ]
    with PolicyClient(mp_server.url) as c:
        for msg, want in cases:
            c.ws.send(codec.packb(msg))
            reply = codec.unpackb(c.ws.recv(60))
            assert reply["type"] == "error" and reply["id"] == msg["id"], reply
            assert want in reply["error"], reply
        assert c.infer([obs] * 2).shape == (2, 50, 24)


def test_empty_prompt_served_counted_and_strict_mode_rejects(policy, ref_server, caplog):
    import logging

    req = dict(_small_request(8), prompt="")
    before = _healthz(ref_server.port)["empty_prompts"]
    with (
        caplog.at_level(logging.WARNING, logger="evojax.serving"),
        ReferenceClient(ref_server.url) as c,
    ):
        assert c(req).shape == (50, 24)
        assert c(dict(req, prompt="  ")).shape == (50, 24)
    assert _healthz(ref_server.port)["empty_prompts"] == before + 2
    warned = sum("empty instruction" in r.getMessage() for r in caplog.records)
    assert warned == 1  # once per connection
    assert InProcessReference(policy)(req).shape == (50, 24)
    strict = _aux_server(policy.with_options(strict_prompts=True))
    try:
        with (
            ReferenceClient(strict.url) as c,
            pytest.raises(ServerError, match="empty instruction"),
        ):
            c(req)
    finally:
        strict.stop()


def test_dead_decoder_process_fails_one_request_and_restarts(policy):
    import signal

    s = _aux_server(policy, decode_workers=1)
    try:
        pid = next(iter(s.decode._processes))
        os.kill(pid, signal.SIGKILL)
        req = _small_request(9)
        with ReferenceClient(s.url) as c:
            with pytest.raises(ServerError, match="decoder process died"):
                c(req)
            assert c(req).shape == (50, 24)
        assert pid not in s.decode._processes
    finally:
        s.stop()


# ---------------------------------------------------------------------- hardening, round 2


def test_a_bad_state_fails_only_its_own_request_in_a_shared_batch(policy):
    """Norm stats of 8 dims, served without the padding quirk: a client's 12-dim state is refused
    before batching (naming the stats' width); another client's request, sent at the same moment,
    is answered."""
    s = _aux_server(policy.with_options(pad_state_before_norm=False), batch_wait_ms=300.0)
    good, bad = _small_request(20), dict(_small_request(21), state=[0.1] * 12)
    out, barrier = {}, threading.Barrier(2)

    def send(name, req):
        try:
            with ReferenceClient(s.url) as c:
                barrier.wait(30)
                out[name] = c(req)
        except Exception as e:
            out[name] = e

    try:
        threads = [threading.Thread(target=send, args=a) for a in (("good", good), ("bad", bad))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    finally:
        s.stop()
    assert isinstance(out["good"], np.ndarray) and out["good"].shape == (50, 24), out
    assert isinstance(out["bad"], ServerError), out
    assert "state: 12 values, but the norm stats of embodiment 'metaworld' cover 8" in str(
        out["bad"]
    )


def test_a_failed_batch_is_rerun_one_observation_at_a_time():
    """Whatever breaks a batch that the checks before batching missed fails its own request."""
    import asyncio

    from evojax.serving.server import Batcher

    class Stub:
        batch_sizes, calls = (1, 2, 4), []

        def infer(self, obs):
            self.calls.append(list(obs))
            if "bad" in obs:
                raise ValueError("cannot run 'bad'")
            return np.zeros((len(obs), 1, 1), np.float32), {"prepare_ms": 0.0}

    async def main():
        b = Batcher(Stub(), batch_wait_ms=200.0)
        worker = asyncio.create_task(b.run())
        await asyncio.sleep(0)
        try:
            return await asyncio.gather(
                b.submit(["good"]), b.submit(["bad"]), return_exceptions=True
            )
        finally:
            worker.cancel()

    good, bad = asyncio.run(main())
    assert good[0][0].shape == (1, 1) and good[0][1]["batch_size"] == 1
    assert isinstance(bad, ValueError) and "'bad'" in str(bad)
    assert Stub.calls == [["good", "bad"], ["good"], ["bad"]]


def test_warm_up_uses_the_checkpoints_state_width(tmp_path):
    """A checkpoint with 4-dim state stats starts with --no-pad-state-before-norm (the warm-up
    request has 4 state values, not 8)."""
    ck = write_random_checkpoint(
        str(tmp_path / "ck4"),
        seed=0,
        norm_stats=example_norm_stats(4, 4, seed=1),
        prompt_length=SEQ,
    )
    p = Policy.from_checkpoint(ck, ServingOptions(pad_state_before_norm=False))  # warms up
    assert p.dummy_observation().state.shape == (4,) and p.compile_s > 0


def test_decoded_request_size_and_tiny_images_are_bounded(policy):
    """One request cannot make the server allocate more than --max-request-mb of resized views,
    and images below --min-image-size are refused (each is resized up to 448²)."""
    from evojax.serving import protocols as P
    from evojax.serving.policy import RequestError

    spec = P.RequestSpec.of(policy)
    tiny = {"images": np.zeros((1, 1, 1, 3), np.uint8), "prompt": "x", "state": [0.0]}
    with pytest.raises(RequestError, match=r"1x1 pixels, .* at least 8x8 .*--min-image-size"):
        P.decode_request("msgpack", codec.packb({"observations": [tiny]}), spec)
    ok = dict(tiny, images=np.zeros((1, 8, 8, 3), np.uint8))
    small = P.RequestSpec.of(policy, max_decoded_bytes=10_000_000)  # 5 observations of 3 x 448²
    with pytest.raises(
        RequestError, match=r"6 observation\(s\) decode to 10\.8 MB .* 10 MB per request"
    ):
        P.decode_request("msgpack", codec.packb({"observations": [ok] * 6}), small)
    assert len(P.decode_request("msgpack", codec.packb({"observations": [ok] * 5}), small)[0]) == 5
    with pytest.raises(RequestError, match=r"at least 8x8"):
        P.reference_observation(_small_request(22, size=4), policy)
    as_float = dict(ok, images=np.full((1, 8, 8, 3), 0.5, np.float32))
    with pytest.raises(RequestError, match=r"uint8, got float32 \(an image scaled to \[0, 1\]\?"):
        P.msgpack_observation(as_float, policy)
    with pytest.raises(ValueError, match="max_queue 8 < max_observations 32"):
        PolicyServer(policy, decode_workers=0, max_queue=8)


def test_full_queue_answers_busy_and_frees_up(policy):
    """--max-queue bounds the observations queued or running: a request beyond it gets a 'busy'
    error reply at once, and is served once the queue has drained."""
    s = _aux_server(policy.with_options(swap_rb=False), "msgpack", max_queue=2, max_observations=2)
    gate = threading.Event()
    s.batcher.device.submit(gate.wait, 60)  # the device is busy until the gate opens
    obs = {"images": np.zeros((1, 8, 8, 3), np.uint8), "prompt": "x", "state": [0.0]}
    first = {}

    def two():
        with PolicyClient(s.url) as c:
            first["actions"] = c.infer([obs, obs])

    t = threading.Thread(target=two)
    try:
        t.start()
        deadline = time.monotonic() + 60
        while s.batcher.pending < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        with PolicyClient(s.url) as c:
            with pytest.raises(ServerError, match=r"busy: 2 observations queued .*--max-queue"):
                c.infer(obs)
            h = _healthz(s.port)
            assert h["busy"] == 1 and h["queued_observations"] == 2
            gate.set()
            t.join(60)
            assert first["actions"].shape == (2, 50, 24)
            assert c.infer(obs).shape == (50, 24)
    finally:
        gate.set()
        s.stop()


def test_connection_cap_and_idle_timeout_keep_healthz_answering(policy):
    """Beyond --max-connections a new connection is closed with code 1013 and a reason naming the
    flag; /healthz answers meanwhile; idle connections are closed after --idle-timeout-s."""
    from websockets.exceptions import ConnectionClosed

    s = _aux_server(policy, max_connections=2, idle_timeout_s=3.0)
    try:
        a, b = ReferenceClient(s.url), ReferenceClient(s.url)
        deadline = time.monotonic() + 30
        while _healthz(s.port)["open_connections"] < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        c = ReferenceClient(s.url)
        with pytest.raises(ConnectionClosed) as refused:
            c.ws.recv(30)
        assert refused.value.rcvd.code == 1013
        assert "server full: 2 connections open (--max-connections 2)" in refused.value.rcvd.reason
        h = _healthz(s.port)
        assert h["refused_connections"] == 1 and h["open_connections"] == 2
        for idle in (a, b):
            with pytest.raises(ConnectionClosed) as closed:
                idle.ws.recv(30)
            assert closed.value.rcvd.code == 1000 and "idle for 3 s" in closed.value.rcvd.reason
        while _healthz(s.port)["open_connections"] and time.monotonic() < deadline:
            time.sleep(0.02)
        with ReferenceClient(s.url) as d:  # room again
            assert d(_small_request(23)).shape == (50, 24)
        assert _healthz(s.port)["idle_closed"] == 2
    finally:
        s.stop()


def test_stop_joins_the_decoder_processes(policy):
    """stop() leaves no decoder process, nor the pool's manager thread, running: one still shutting
    down at interpreter exit races it (`Exception ignored ... Bad file descriptor` after a
    successful `eval.py --suite=metaworld --checkpoint`)."""
    s = _aux_server(policy, decode_workers=1)
    procs, manager = list(s.decode._processes.values()), s.decode._executor_manager_thread
    assert procs and manager.is_alive()
    s.stop()
    assert not manager.is_alive() and not any(p.is_alive() for p in procs)
