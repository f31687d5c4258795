"""Meta-World on evojax's MuJoCo: one compatibility fix, applied when evojax creates the envs.

metaworld 3.1.1 pins mujoco 3.3.0; on newer MuJoCo (3.17 here) a weld constraint stores
`mujoco.mjNEQDATA` = 12 numbers, and `SawyerMocapBase.reset_mocap_welds` (called by every env's
constructor) assigns its 11 weld values to a whole `eq_data` row, which raises "could not broadcast
input array from shape (11,) into shape (12,)". `fix_mocap_weld_reset` replaces that method, at run
time, by one writing the same 11 values into the row's first 11 entries (the rest keep their
compiled values). Where the row already has 11 entries it changes nothing.
"""

from __future__ import annotations

import numpy as np

# metaworld's weld reset: anchor (3), relative pose: position (3), quaternion (4); torque scale (1)
WELD_RESET = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0)
_MARK = "_evojax_weld_fix"


def eq_data_width() -> int:
    """Numbers MuJoCo stores per equality constraint (the row length of `model.eq_data`)."""
    import mujoco

    return int(mujoco.mjNEQDATA)


def reset_mocap_welds(model) -> None:
    """Writes WELD_RESET into the first entries of every weld row of `model.eq_data` (a MjModel)."""
    import mujoco

    if model.nmocap > 0 and model.eq_data is not None:
        n = len(WELD_RESET)
        if model.eq_data.shape[1] < n:
            raise ValueError(
                f"eq_data rows have {model.eq_data.shape[1]} entries, the weld reset needs {n}"
            )
        for i in range(model.eq_data.shape[0]):
            if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                model.eq_data[i, :n] = np.asarray(WELD_RESET)


def fix_mocap_weld_reset(width: int | None = None) -> bool:
    """Patches metaworld's `SawyerMocapBase.reset_mocap_welds` when MuJoCo's eq_data rows (`width`,
    default `eq_data_width()`) are longer than its 11 weld values. Idempotent. -> whether the patch
    is in place (False: the shapes agree and metaworld is left as it is)."""
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    width = eq_data_width() if width is None else int(width)
    if width == len(WELD_RESET):
        return False
    if not getattr(SawyerMocapBase.reset_mocap_welds, _MARK, False):

        def patched(self) -> None:
            reset_mocap_welds(self.model)

        setattr(patched, _MARK, True)
        patched.__doc__ = "Resets the mocap welds (evojax: first 11 entries of each eq_data row)."
        SawyerMocapBase.reset_mocap_welds = patched
    return True
