"""Vision pretraining of the InternViT tower (with its pixel shuffle and mlp1: the tokens the LLM
reads) of the `small` preset on the renderer's per-pixel object classes:

    python train.py --config=pretrain_vision [--config.num_steps=... --config.workdir=...]

Scenes as configs/pretrain_depth.py. Classes (`evojax.envs.pretrain_scenes.SEG_CLASSES`): sky,
table, gripper, the task's manipulated object, other objects, fixtures. A linear head per LLM token
predicts the classes of the 28×28 pixels it covers; loss per-pixel cross-entropy; held-out pixel
accuracy and IoU per class. The tower lands in WORKDIR/final at the policy's param path
(`vlm/vision`), for `config.init_towers.vision` of a policy run.
"""

from configs.pretrain_depth import get_config as depth_config


def get_config():
    c = depth_config()
    c.pretrain.target = "segmentation"
    c.workdir = "runs/pretrain_vision"
    return c
