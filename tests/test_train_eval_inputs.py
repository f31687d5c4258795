"""eval.py feeds the model exactly what train.py fed it: for the first frames of a generated
demonstration, the policy's model inputs (renders, padded views, prompt, normalized state, masks)
equal the training loader's batch, and each row's first action is the one taken from that frame."""

import json
import os
import sys

import jax
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEED, BATCH, SIZE, SEQ = (
    3,
    2,
    56,
    64,
)  # SIZE = the tiny preset's input size: no resize on either side


def _training_batch(data_yaml, workdir):
    sys.path.insert(0, ROOT)
    from configs.common import base_config
    from evojax.data.loader import make_training_loader
    from evojax.training.model_config import build_model_config

    c = base_config("scratch", num_steps=1)
    c.model.preset, c.model.dtype = "tiny", "float32"
    c.data.source, c.data.config_path, c.data.seq_len = "lerobot", str(data_yaml), SEQ
    c.data.num_workers, c.data.shuffle = 0, False
    c.batch_size, c.workdir = 4, str(workdir)
    model_cfg = build_model_config(c.model)
    loader = make_training_loader(c, model_cfg)
    stats = json.loads(
        json.dumps(loader.norm_stats, default=np.ndarray.tolist)
    )  # as a checkpoint stores them
    return model_cfg, stats, loader.batch(0)  # episode 0, rows 0..3


def test_eval_inputs_equal_the_training_batch(tmp_path, monkeypatch):
    import eval as eval_cli
    from evojax import envs
    from evojax.checkpoint import save_checkpoint
    from evojax.envs import generate
    from evojax.envs.core import rollout_expert
    from evojax.evaluation.mjx_rollout import batched_observe
    from evojax.testing.random_weights import random_variables

    # the generator simulates in `env` itself: the replay below reuses its compiled expert rollout
    env = envs.make("press_button", image_size=SIZE)

    def make_the_env(name, variant=None, **kw):
        assert kw.pop("randomize_table", False) is False  # generate passes it, eval does not
        expected = dict(image_size=SIZE, yaw=False, privileged_state=False)
        assert (name, variant, kw) == ("press_button", "default", expected)
        return env

    monkeypatch.setattr(envs, "make", make_the_env)
    generate.generate(
        ["press_button"],
        1,
        tmp_path / "data",
        seed=SEED,
        batch=BATCH,
        image_size=SIZE,
        image_storage="parquet",
        progress=False,
    )
    cfg, stats, train = _training_batch(tmp_path / "data" / "dataset.yaml", tmp_path / "wd")
    ckpt = save_checkpoint(
        str(tmp_path / "ckpt"), cfg, random_variables(cfg), norm_stats=stats, prompt_length=SEQ
    )  # as train.py's final checkpoint

    args = eval_cli.parse(["--checkpoint", ckpt, "--image-size", str(SIZE)])
    policy, _, _, attention, _ = eval_cli._model_policy(args, env)
    assert attention == "xla"  # --attention auto on a CPU
    # the generator's first rollout (collect: key PRNGKey(seed), round 0), replayed step by step
    rng = jax.random.fold_in(jax.random.PRNGKey(SEED), 0)
    _, ok, _, traj = rollout_expert(env, rng, BATCH, record=True)
    b = int(np.flatnonzero(np.asarray(ok))[0])  # the env the dataset's episode 0 came from
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.split(rng)[0], BATCH))
    np.testing.assert_allclose(
        np.asarray(jax.jit(jax.vmap(env.state_vector))(states.data))[b],
        traj["state"][0, b],
        atol=1e-6,
        err_msg="the replay does not start where the generator did",
    )
    model_inputs = jax.jit(lambda s: policy.model_inputs(batched_observe(env, BATCH)(s)))
    step = jax.jit(jax.vmap(env.step))
    arm = stats["evojax_sim_gripper"]["action"]
    a_lo, a_hi = np.asarray(arm["min"])[:4], np.asarray(arm["max"])[:4]
    for t in range(4):
        got = {k: np.asarray(v)[b] for k, v in model_inputs(states).items()}
        assert got["images"].shape == train["images"][t].shape == (3, SIZE, SIZE, 3)
        same = np.mean(got["images"] == train["images"][t])
        assert same == 1.0 if t == 0 else same > 0.999, (t, same)  # later frames: replay rounding
        np.testing.assert_array_equal(got["image_mask"], train["image_mask"][t])
        np.testing.assert_array_equal(got["input_ids"], train["input_ids"][t])
        np.testing.assert_array_equal(got["attention_mask"], train["attention_mask"][t])
        np.testing.assert_allclose(got["state"], train["state"][t], atol=1e-5)
        np.testing.assert_array_equal(got["action_mask"], train["action_mask"][t, 0])
        first = (train["actions"][t, 0, :4] + 1) / 2 * (
            a_hi - a_lo + 1e-8
        ) + a_lo  # un-normalized as eval does
        np.testing.assert_allclose(first, traj["action"][t, b], atol=1e-5)
        states = step(states, traj["action"][t])
