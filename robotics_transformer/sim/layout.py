"""Fixed geometry of the classroom (metres, world frame) shared by the scene, experts and detectors.

World frame: x points from the robot towards the counter, y to the robot's left, z up; the
floor is z = 0. The counter's front face is at ``COUNTER_FRONT_X``; the 3-drawer cabinet sits
under the counter top on the robot's right (negative y). Objects are placed on the counter top
inside ``WORKSPACE`` (a grid of cells, see :mod:`robotics_transformer.sim.randomize`).
"""

from __future__ import annotations

COUNTER_TOP_Z = 0.90
COUNTER_TOP_HALF_THICKNESS = 0.02
COUNTER_FRONT_X = 0.45
COUNTER_BACK_X = 1.05
COUNTER_HALF_WIDTH = 0.62
WALL_X = 1.35

# Cabinet under the counter, on the robot's right.
CABINET_Y_MIN = -0.60
CABINET_Y_MAX = -0.14
CABINET_Y_CENTRE = 0.5 * (CABINET_Y_MIN + CABINET_Y_MAX)
# Drawers, top to bottom: (centre z of the front panel).
DRAWER_FRONT_Z = (0.735, 0.470, 0.205)
DRAWER_FRONT_HALF_HEIGHT = 0.125
DRAWER_FRONT_HALF_WIDTH = 0.215
DRAWER_FRONT_HALF_THICKNESS = 0.01
DRAWER_FRONT_X = COUNTER_FRONT_X - 2 * DRAWER_FRONT_HALF_THICKNESS  # outer face, closed
# Tray (inside the drawer body frame, whose origin is the front panel's centre when closed).
DRAWER_TRAY_DEPTH = 0.46                 # along +x behind the front panel
DRAWER_TRAY_HALF_WIDTH = 0.19            # inner half-width along y
DRAWER_TRAY_FLOOR_Z = -0.105             # floor top, relative to the front panel centre
DRAWER_TRAY_WALL_HEIGHT = 0.08
DRAWER_TRAVEL = 0.28                      # joint range [0, DRAWER_TRAVEL]: how far it pulls out
# Handle: a bar in front of the front panel, on two posts.
DRAWER_HANDLE_GAP = 0.045                 # free gap between front face and the bar
DRAWER_HANDLE_HALF_THICKNESS = 0.01
DRAWER_HANDLE_HALF_LENGTH = 0.09
DRAWER_HANDLE_Z_OFFSET = 0.05             # above the front panel's centre

# Where objects are placed on the counter top (x range, y range).
WORKSPACE_X = (0.56, 0.96)
WORKSPACE_Y = (-0.45, 0.45)

# Success thresholds.
LIFT_HEIGHT = 0.05             # pick: centre raised this much above its resting height
NEAR_DISTANCE = 0.15           # move near: centre distance in the counter plane
UPRIGHT_MAX_TILT_DEG = 20.0    # place upright: long axis within this of vertical
KNOCKED_MIN_TILT_DEG = 60.0    # knock over: long axis at least this far from vertical
DRAWER_OPEN_MIN = 0.15         # open drawer: pulled out at least this far
DRAWER_CLOSED_MAX = 0.04       # close drawer: pushed in to at most this
RESTING_MAX_HEIGHT = 0.03      # "placed": centre at most this above its resting height
# "Released and at rest" (place-like skills), judged after the env's settle periods:
SETTLED_MAX_SPEED = 0.05       # m/s: the object's centre moves slower than this
# "Held" (pick): both finger pads touch the object and their actuator targets sit at least
# this far inside where the pads are (the object between them blocks the fingers).
HOLD_MIN_SQUEEZE = 0.002
TARGET_MAX_DRIFT = 0.03        # move near / place into a bowl: the target moved at most this

# Robot.
BASE_NOMINAL_XY = (-0.12, 0.0)
BASE_X_RANGE = (-0.45, 0.05)   # keeps the base clear of the counter
BASE_Y_RANGE = (-0.6, 0.6)
HAND_HOME = (0.50, -0.25, 1.15)  # hand (tool centre point) in the base frame at reset
