"""What the control experiments measure on joints (T, 22, 3), SMPL-22, metres, Y up, 20 fps; the same
conventions as the library (motion/facing.hpp, eval/prompts.hpp)."""
import numpy as np


def facing_yaw(j):
    """Unwrapped facing yaw per frame (radians): 0 facing +Z, increasing for a left turn."""
    rh, lh, rs, ls = 2, 1, 17, 16
    ax = (j[:, rh, 0] - j[:, lh, 0]) + (j[:, rs, 0] - j[:, ls, 0])
    az = (j[:, rh, 2] - j[:, lh, 2]) + (j[:, rs, 2] - j[:, ls, 2])
    return np.unwrap(np.arctan2(az, -ax))


def max_accel(j, t):
    """The largest |x(t) - 2 x(t-1) + x(t-2)| over joints and axes: the velocity change into frame t."""
    return float(np.abs(j[t] - 2 * j[t - 1] + j[t - 2]).max())
