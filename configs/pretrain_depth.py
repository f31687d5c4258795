"""Depth pretraining of IDEM (the DA3 tower of the `small` preset) on the renderer's depth:

    python train.py --config=pretrain_depth [--config.num_steps=... --config.workdir=...]

Every task and variant of the MJX suite (46 envs), 48 scenes of each (random layouts, the hand
anywhere in the workspace, the fingers at a random opening), each seen from the policy's two
cameras and one random viewpoint around the table; 8 other layouts per env held out for AbsRel and
δ < 1.25. A linear head per token predicts the log-depth of its 14×14 pixels; loss L1 on log-depth
over the pixels that see a geom (the sky has no depth). The tower lands in WORKDIR/final at the
policy's param path (`idem`), for `config.init_towers.idem` of a policy run
(`evojax/training/pretrain.py` says what else is written).
"""

import ml_collections

from evojax.training.model_config import model_section


def get_config():
    c = ml_collections.ConfigDict()
    c.pretrain = ml_collections.ConfigDict(
        dict(
            target="depth",
            tasks="all",  # MJX task names (space- or comma-separated), or 'all'
            variants="all",  # variant names (space- or comma-separated), or 'all' (each task's own)
            scenes_per_env=48,
            heldout_per_env=8,
            extra_views=1,  # random viewpoints beside the policy's cameras
            randomize_table=False,  # a table colour per scene (evojax.envs.randomize)
            pictures=4,  # held-out scenes drawn in WORKDIR/pictures/<view>.png
        )
    )
    c.model = model_section("small")
    c.model.dtype = "bfloat16"
    c.model.remat = "none"
    c.workdir = "runs/pretrain_depth"
    c.overwrite = False
    c.seed = 0
    c.batch_size = 32
    c.num_steps = 4000
    c.lr = 3e-4
    c.warmup_steps = 200
    c.weight_decay = 1e-4
    c.log_every = 100
    c.eval = ml_collections.ConfigDict({"every": 1000})  # held-out metrics every N steps
    return c
