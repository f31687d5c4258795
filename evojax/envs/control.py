"""Control constants of the tabletop envs, shared by the env step (`core`) and the tasks' experts
and success predicates (`tasks`)."""

import math

ACTION_SCALE = 0.01  # m per env step at |a| = 1
# rad per env step at |dyaw| = 1 (yaw=True envs): about 2.9 deg, a quarter turn in 32 steps
YAW_SCALE = 0.05
YAW_LIMIT = math.pi / 2  # the commanded hand yaw stays in [-YAW_LIMIT, YAW_LIMIT] rad
N_SUBSTEPS = 4  # physics steps per env step (dt 5 ms -> 20 ms per env step, 50 Hz control)
CONTROL_HZ = 50
PRIVILEGED_DIMS = 5  # the privileged state: manipulated object xyz, its goal xy (Task.privileged)
N_LATCH = 2  # events a task's success predicate may latch within an episode (State.info['latch'])
