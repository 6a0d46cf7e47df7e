"""The privileged view read from MJX data agrees with MuJoCo's own forward kinematics."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import sim_testing
from robotics_transformer.sim import objects
from robotics_transformer.sim.privileged import GRIPPER_PARTS


def test_privileged_view_matches_mujoco():
  env = sim_testing.small_env()
  state = env.reset(jax.random.key(7), jnp.arange(2))
  view = jax.tree.map(np.asarray, env.privileged(state))
  data = mujoco.MjData(env.mj_model)
  for w in range(2):
    data.qpos[:] = np.asarray(state.data.qpos[w])
    mujoco.mj_kinematics(env.mj_model, data)
    i = env.index
    np.testing.assert_allclose(view.tcp_pos[w], data.site_xpos[i.tcp_site], atol=1e-5)
    np.testing.assert_allclose(view.object_pos[w], data.xpos[i.object_body], atol=1e-5)
    np.testing.assert_allclose(view.object_xmat[w].reshape(-1, 9), data.xmat[i.object_body],
                               atol=1e-5)
    np.testing.assert_allclose(view.drawer_opening[w], data.qpos[i.drawer_qpos_adr], atol=1e-7)
    np.testing.assert_allclose(view.drawer_pos[w], data.xpos[i.drawer_body], atol=1e-5)
    q = data.qpos[i.robot_qpos_adr]
    np.testing.assert_allclose(view.base_pose[w], q[:3], atol=1e-7)
    assert view.finger_opening[w] == np.float32(0.5 * (q[9] + q[10]))


def test_privileged_motion_fingers_and_touch_at_reset():
  env = sim_testing.small_env()
  state = env.reset(jax.random.key(7), jnp.arange(2))
  view = jax.tree.map(np.asarray, env.privileged(state))
  i = env.index
  qvel = np.asarray(state.data.qvel)
  for o, adr in enumerate(i.object_qvel_adr):
    np.testing.assert_array_equal(view.object_vel[:, o], qvel[:, adr:adr + 3])
  ctrl = np.asarray(state.data.ctrl)
  np.testing.assert_allclose(view.finger_target, ctrl[:, -2:].mean(-1))   # open: full travel
  np.testing.assert_allclose(view.finger_target, 0.055, atol=1e-6)
  # Nothing touches the open gripper at reset.
  assert view.gripper_touch.shape == (2, len(objects.OBJECTS), 3)
  assert not view.gripper_touch.any()


def test_geom_tables_name_the_object_and_gripper_geoms():
  env = sim_testing.small_env()
  m, tables = env.mj_model, env.geoms
  for g in range(m.ngeom):
    name = m.geom(g).name
    owner = tables.geom_object[g]
    if name.startswith("obj:"):
      assert objects.OBJECTS[owner].name == name.split(":")[1], name
    else:
      assert owner == -1, name
    part = tables.geom_gripper_part[g]
    assert (GRIPPER_PARTS[part] == name) if part >= 0 else name not in GRIPPER_PARTS
