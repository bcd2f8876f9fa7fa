"""Published UR10e facts: the DH table and the joint limits (reference/ur10e.md §2-§4).

Standard DH convention: ``T_i = Rz(q_i) · Tz(d_i) · Tx(a_i) · Rx(alpha_i)``.
"""

from __future__ import annotations

import math

import numpy as np

N_JOINTS = 6
JOINT_NAMES = ("base", "shoulder", "elbow", "wrist1", "wrist2", "wrist3")

DH_A_M = np.array([0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0])
DH_D_M = np.array([0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655])
DH_ALPHA_RAD = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])

# Joint position limits: ±2π everywhere except the elbow, ±π (project choice, ur10e.md §3).
Q_MAX_RAD = np.array([2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi])
Q_MIN_RAD = -Q_MAX_RAD
# Joint speed limits (ROS description, citing the UR10e manual v5.8).
QD_MAX_RAD_S = np.array([2.094, 2.094, 3.142, 3.142, 3.142, 3.142])
# UR publishes no acceleration limits; 5 rad/s² is the hard cap the ROS description uses as a
# placeholder, 1.4 rad/s² the nominal acceleration of planned motion (movej default).
QDD_CAP_RAD_S2 = 5.0
QDD_NOMINAL_RAD_S2 = 1.4

# Physical link axes sit beside the DH plane (ur10e.md §5).
SHOULDER_OFFSET_M = 0.1762
ELBOW_OFFSET_M = 0.0393

# Flange position at q = 0 (ur10e.md §2.1 check value).
FLANGE_AT_ZERO_M = np.array([-1.18425, -0.29070, 0.06085])
