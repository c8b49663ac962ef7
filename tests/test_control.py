"""End-effector control: rotations, IK accuracy, delta mode, the jitted control step.

The closed-loop tests reuse the playtable's shared batched control step (3 worlds), compiled once
for this file and test_scene.py.
"""

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs_mjx import control, mjcf, scene
from vla3d_jax.testing import assert_lowers

CFG = control.ControlConfig()
POS_TOL, ROT_TOL = 5e-3, math.radians(2.0)


@pytest.fixture(scope="module")
def sc():
    return scene.load_scene("playtable")


def _batch(d, n):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), d)


def _random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    out = np.zeros((n, 9))
    for i in range(n):
        mujoco.mju_quat2Mat(out[i], q[i])
    return out.reshape(n, 3, 3)


def test_euler_convention_and_round_trip():
    rng = np.random.default_rng(0)
    rpy = rng.uniform(-3.0, 3.0, (64, 3))
    rpy[:, 1] = rng.uniform(-1.5, 1.5, 64)
    mat = np.asarray(control.euler_to_mat(jnp.asarray(rpy, jnp.float32)))
    r, p, y = rpy[0]
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    np.testing.assert_allclose(mat[0], rz @ ry @ rx, atol=1e-6)  # extrinsic XYZ
    back = np.asarray(control.euler_to_mat(control.mat_to_euler(jnp.asarray(mat))))
    np.testing.assert_allclose(back, mat, atol=1e-5)
    # (pi, 0, 0): pointing down, ee x along world x.
    down = np.asarray(control.euler_to_mat(jnp.array([math.pi, 0.0, 0.0])))
    np.testing.assert_allclose(down, np.diag([1.0, -1.0, -1.0]), atol=1e-6)


def test_rotation_error_is_exact_up_to_pi():
    rng = np.random.default_rng(1)
    a, b = _random_rotations(rng, 64), _random_rotations(rng, 64)
    err = control.rotation_error(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
    err = np.asarray(err)
    for i in range(64):  # exp(err) @ b == a
        quat = np.zeros(4)
        angle = np.linalg.norm(err[i])
        mujoco.mju_axisAngle2Quat(quat, err[i] / max(angle, 1e-12), angle)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        np.testing.assert_allclose(rot.reshape(3, 3) @ b[i], a[i], atol=1e-4)
    half_turn = np.diag([1.0, -1.0, -1.0])  # pi about x
    e = np.asarray(control.rotation_error(jnp.asarray(half_turn, jnp.float32), jnp.eye(3)))
    np.testing.assert_allclose(np.abs(e), [math.pi, 0, 0], atol=1e-3)


def test_config_validation(sc):
    assert CFG.substeps(sc) == 8  # 30 Hz control, 1/240 s physics
    with pytest.raises(ValueError, match="mode"):
        control.ControlConfig(mode="velocity")
    with pytest.raises(ValueError, match="ik_iters"):
        control.ControlConfig(ik_iters=0)
    with pytest.raises(ValueError, match="workspace"):
        control.ControlConfig(workspace_low=(0, 0, 1), workspace_high=(1, 1, 0))
    with pytest.raises(ValueError, match="whole number"):
        control.ControlConfig(control_hz=7.0).substeps(sc)


def _fk(sc, q_arm):
    """Host forward kinematics of the ee site for arm joints q_arm [N, 7]."""
    m = sc.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    pos, rot = [], []
    for q in q_arm:
        d.qpos[sc.arm_qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        pos.append(d.site_xpos[sc.ee_site].copy())
        rot.append(d.site_xmat[sc.ee_site].reshape(3, 3).copy())
    return np.array(pos, np.float32), np.array(rot, np.float32)


def test_arm_jacobian_matches_mujoco(sc):
    m = sc.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    d.qpos[sc.arm_qpos_adr] += np.random.default_rng(4).uniform(-0.5, 0.5, 7)
    mujoco.mj_forward(m, d)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, sc.ee_site)
    data = scene.home_data(sc).replace(qpos=jnp.asarray(d.qpos, jnp.float32))
    pos, _, jac = control.arm_jacobian(sc, sc.mjx_model, data)  # eager: no compile to pay
    np.testing.assert_allclose(pos, d.site_xpos[sc.ee_site], atol=1e-5)
    expected = np.concatenate([jacp[:, sc.arm_dof_adr], jacr[:, sc.arm_dof_adr]])
    np.testing.assert_allclose(jac, expected, atol=1e-5)


@pytest.fixture(scope="module")
def ik_batch(sc):
    """jit(vmap(solve_ik)) from the home posture, with a given number of iterations."""
    data = scene.home_data(sc)

    @jax.jit
    def solve(pos, rot, q0, iters):  # iters is traced: one compile for every count
        f = functools.partial(control.solve_ik, sc, data, cfg=CFG, iters=iters)
        return jax.vmap(f)(pos, rot, q0)

    return lambda pos, rot, q0, iters: solve(pos, rot, q0, jnp.int32(iters))


def test_ik_reaches_random_reachable_targets(sc, ik_batch):
    """Targets from random joint configurations within +-0.8 rad of home (workspace poses above
    the table, hand tilted up to ~45 deg); IK from home must reach them within 5 mm / 2 deg."""
    rng = np.random.default_rng(2)
    home = sc.home_qpos[sc.arm_qpos_adr]
    q = np.clip(
        home + rng.uniform(-0.8, 0.8, (64, 7)),
        sc.arm_limits[:, 0] + 0.05,
        sc.arm_limits[:, 1] - 0.05,
    )
    pos, rot = _fk(sc, q)
    keep = pos[:, 2] > 0.02  # above the table
    pos, rot = pos[keep][:32], rot[keep][:32]
    q0 = jnp.broadcast_to(jnp.asarray(home, jnp.float32), (len(pos), 7))
    _, pos_err, rot_err = jax.device_get(ik_batch(pos, rot, q0, 40))
    print(
        f"\nIK from home, 40 iters, {len(pos)} targets: position error mean {pos_err.mean():.2e}"
        f" max {pos_err.max():.2e} m; rotation error mean {np.degrees(rot_err.mean()):.2e} max"
        f" {np.degrees(rot_err.max()):.2e} deg"
    )
    assert len(pos) >= 24
    assert pos_err.max() < POS_TOL and rot_err.max() < ROT_TOL


def test_ik_tracks_small_steps_in_one_control_step(sc, ik_batch):
    """A control-rate step (joints moved ~0.02 rad each) is solved within the per-step budget of
    iterations (ControlConfig.ik_iters)."""
    rng = np.random.default_rng(3)
    home = sc.home_qpos[sc.arm_qpos_adr]
    q = np.clip(
        home + rng.uniform(-0.5, 0.5, (32, 7)),
        sc.arm_limits[:, 0] + 0.05,
        sc.arm_limits[:, 1] - 0.05,
    )
    q_next = q + rng.normal(size=q.shape) * 0.02
    pos, rot = _fk(sc, q_next)
    _, pos_err, rot_err = jax.device_get(
        ik_batch(pos, rot, jnp.asarray(q, jnp.float32), CFG.ik_iters)
    )
    assert pos_err.max() < 1e-3 and rot_err.max() < math.radians(0.5), (pos_err, rot_err)


def test_delta_mode_targets(sc):
    cfg = control.ControlConfig(mode="delta")
    data = scene.home_data(sc)
    home = control.home_action(sc)
    a = jnp.array([0.5, -1.0, 2.0, 0.0, 0.0, 1.0, 0.3])  # dz clipped to 1; yaw +0.05 rad
    pos, rot, grip = jax.jit(lambda d, a: control.action_to_target(sc, d, a, cfg, sc.mjx_model))(
        data, a
    )
    np.testing.assert_allclose(pos, home[:3] + np.array([0.01, -0.02, 0.02]), atol=1e-6)
    expected = np.asarray(control.euler_to_mat(jnp.array([0.0, 0.0, 0.05]))) @ np.asarray(
        control.euler_to_mat(jnp.asarray(home[3:6]))
    )
    np.testing.assert_allclose(rot, expected, atol=1e-5)
    np.testing.assert_allclose(grip, 0.3 * mjcf.FINGER_TRAVEL, atol=1e-7)
    # The absolute mode clips targets to the workspace box.
    pos, _, _ = control.action_to_target(
        sc, data, jnp.array([2.0, 0.0, -1.0, math.pi, 0, 0, 1]), CFG, sc.mjx_model
    )
    np.testing.assert_allclose(pos, [CFG.workspace_high[0], 0.0, CFG.workspace_low[2]])
    with pytest.raises(ValueError, match=r"action must have shape \[7\]"):
        control.action_to_target(sc, data, jnp.zeros(6), CFG, sc.mjx_model)


@pytest.fixture(scope="module")
def closed_loop(sc):
    """Three worlds driven 1.5 s toward three pointing-down targets; returns (targets, data)."""
    step = control.batched_control_step(sc, CFG)
    data = _batch(scene.home_data(sc), 3)
    targets = jnp.array(
        [
            [0.45, 0.15, 0.12, math.pi, 0.0, 0.6, 1.0],
            [0.35, -0.25, 0.25, math.pi, 0.2, -0.4, 0.0],
            [0.55, 0.05, 0.30, -math.pi + 0.3, 0.0, 1.2, 0.5],
        ]
    )
    for _ in range(45):
        data = step(data, targets)
    return step, np.asarray(targets), data


def test_control_step_reaches_targets_with_physics(sc, closed_loop):
    _, targets, data = closed_loop
    pos = np.asarray(data.site_xpos[:, sc.ee_site])
    rot = np.asarray(data.site_xmat[:, sc.ee_site]).reshape(-1, 3, 3)
    want = np.asarray(control.euler_to_mat(jnp.asarray(targets[:, 3:6])))
    pos_err = np.linalg.norm(pos - targets[:, :3], axis=1)
    rot_err = np.linalg.norm(
        np.asarray(control.rotation_error(jnp.asarray(want), jnp.asarray(rot))), axis=1
    )
    print(
        f"\nclosed loop after 1.5 s: position error {pos_err} m, rotation error"
        f" {np.degrees(rot_err)} deg"
    )
    assert pos_err.max() < POS_TOL and rot_err.max() < ROT_TOL
    opening = np.asarray(data.qpos[:, sc.finger_qpos_adr]).mean(1) / mjcf.FINGER_TRAVEL
    np.testing.assert_allclose(opening, targets[:, 6], atol=0.03)


def test_control_step_traces_once(sc, closed_loop):
    step, targets, data = closed_loop
    for k in range(3):
        data = step(data, jnp.asarray(targets) + 0.01 * k)
    assert step._cache_size() == 1


def test_control_step_lowers_for_tpu_and_cpu(sc, closed_loop):
    # The shared program at the closed loop's shapes: its trace is cached, only lowering runs.
    step = closed_loop[0]
    data = jax.eval_shape(lambda: _batch(scene.home_data(sc), 3))
    action = jax.ShapeDtypeStruct((3, 7), jnp.float32)
    texts = assert_lowers(step, data, action)
    assert set(texts) == {"cpu", "tpu"}
