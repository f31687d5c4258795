"""The simulated tasks: scene, randomised layout, instruction paraphrases, JAX success predicate
and a scripted expert, one task per module.

`base` holds what the tasks share (the `Task` base class, the `TASKS` registry and its `register`
decorator, the pick-and-place bases, the scripted-motion blocks, colours, sites and the variants);
every other module is one registered `Task` subclass, named after the task. `TASKS` lists the
tasks in the order they are imported below.
"""

from evojax.envs.tasks.base import (
    BLUE,
    BUTTON_TOP_DZ,
    DISTRACTOR_X,
    FINGERTIP_DZ,
    GREEN,
    ORANGE,
    PLATFORM_H,
    RED,
    SHIFT,
    TABLE_COLOR_VARIANT_RGBA,
    TASKS,
    TENNIS,
    VARIANTS,
    WHITE,
    Task,
    _DropIntoFixture,
    _PickPlace,
    pick_place,
    press,
    register,
    sites,
)

# The import order is the registration order, i.e. TASKS's (envs.registry(), pretraining's task
# list): a new task's import goes last.
# isort: off
from evojax.envs.tasks.place_orange_in_box import PlaceOrangeInBox
from evojax.envs.tasks.ball_in_bucket import TennisBallInBucket
from evojax.envs.tasks.stack_cups import StackCups
from evojax.envs.tasks.press_button import PressButton
from evojax.envs.tasks.block_on_plate import PickColorBlockOnPlate
from evojax.envs.tasks.red_left_of_blue import RedLeftOfBlue
from evojax.envs.tasks.push_block_to_zone import PushBlockToZone
from evojax.envs.tasks.orange_box_then_button import OrangeInBoxThenButton

# isort: on

__all__ = [
    "BLUE",
    "BUTTON_TOP_DZ",
    "DISTRACTOR_X",
    "FINGERTIP_DZ",
    "GREEN",
    "ORANGE",
    "PLATFORM_H",
    "RED",
    "SHIFT",
    "TABLE_COLOR_VARIANT_RGBA",
    "TASKS",
    "TENNIS",
    "VARIANTS",
    "WHITE",
    "Task",
    "_DropIntoFixture",
    "_PickPlace",
    "pick_place",
    "press",
    "register",
    "sites",
    "PlaceOrangeInBox",
    "TennisBallInBucket",
    "StackCups",
    "PressButton",
    "PickColorBlockOnPlate",
    "RedLeftOfBlue",
    "PushBlockToZone",
    "OrangeInBoxThenButton",
]
