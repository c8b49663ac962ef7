"""Scenes: they compile for MuJoCo and MJX, check few contact pairs, and behave physically.

The physics checks share one compiled batched control step per scene (`batched_control_step`,
also used by test_control.py): each world of a small batch runs its own scenario.
"""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs_mjx import control, mjcf, scene

# Budgets the contact candidates must stay within (the counts are printed by the test).
MAX_PAIRS = {"playtable": 25, "rlbench": 33}
MAX_SLOTS = {"playtable": 82, "rlbench": 118}  # before the max_contact_points cap
# Geom-type pairs with an MJX collision function that we allow ourselves.
_G = mujoco.mjtGeom
_ALLOWED = {
    frozenset(p) if p[0] != p[1] else frozenset([p[0]])
    for p in [
        (_G.mjGEOM_PLANE, _G.mjGEOM_BOX),
        (_G.mjGEOM_PLANE, _G.mjGEOM_CAPSULE),
        (_G.mjGEOM_PLANE, _G.mjGEOM_SPHERE),
        (_G.mjGEOM_BOX, _G.mjGEOM_BOX),
        (_G.mjGEOM_CAPSULE, _G.mjGEOM_BOX),
        (_G.mjGEOM_CAPSULE, _G.mjGEOM_CAPSULE),
        (_G.mjGEOM_SPHERE, _G.mjGEOM_BOX),
        (_G.mjGEOM_SPHERE, _G.mjGEOM_CAPSULE),
        (_G.mjGEOM_SPHERE, _G.mjGEOM_SPHERE),
    ]
}
CFG = control.ControlConfig()
STEPS_1S = 30  # control steps in one second at 30 Hz


@pytest.fixture(scope="module", params=mjcf.SCENE_NAMES)
def sc(request):
    return scene.load_scene(request.param)


def test_scene_compiles_for_mujoco_and_mjx(sc):
    m = sc.mj_model
    assert sc.mjx_model.nq == m.nq and sc.mjx_model.ngeom == m.ngeom
    assert m.nmat >= 1, "mjx.ray needs at least one material"
    assert not np.any(m.geom_type == _G.mjGEOM_CYLINDER), "no cylinders (MJX, ray camera)"
    assert not np.any(m.geom_type == _G.mjGEOM_MESH)
    assert set(m.geom_group) <= {0, 1, 2}, "every geom is visible to mujoco.Renderer"
    assert sc.cameras == ("front", "wrist")
    assert np.all(m.cam_fovy > 20)
    assert m.cam_bodyid[m.camera("wrist").id] == sc.hand_body
    assert m.nkey == 1 and m.key("home").id == 0
    assert len(sc.arm_qpos_adr) == 7 and len(sc.arm_actuators) == 7
    assert m.njnt == 7 + 2 + len(sc.object_bodies) + len(sc.fixture_qpos_adr)


def _dh_flange(q):
    """Flange pose from the Panda's modified DH parameters, computed independently of MuJoCo."""

    def rot_x(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def rot_z(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def trans(x, y, z):
        t = np.eye(4)
        t[:3, 3] = x, y, z
        return t

    pose = np.eye(4)
    for (a, d, alpha), theta in zip(mjcf.PANDA_DH, q, strict=True):
        pose = pose @ rot_x(alpha) @ trans(a, 0, 0) @ rot_z(theta) @ trans(0, 0, d)
    return pose @ trans(0, 0, mjcf.PANDA_FLANGE)


def test_arm_matches_panda_dh_kinematics(sc):
    m = sc.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    hand_yaw = np.array([[0.5**0.5, 0.5**0.5, 0], [-(0.5**0.5), 0.5**0.5, 0], [0, 0, 1]])
    for _ in range(5):
        q = rng.uniform(sc.arm_limits[:, 0], sc.arm_limits[:, 1])
        d.qpos[sc.arm_qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        flange = _dh_flange(q)
        np.testing.assert_allclose(d.xpos[sc.hand_body], flange[:3, 3], atol=1e-6)
        # The hand is turned -45 deg about the flange axis, as on the Panda.
        rot = d.xmat[sc.hand_body].reshape(3, 3)
        np.testing.assert_allclose(rot, flange[:3, :3] @ hand_yaw, atol=1e-6)
    np.testing.assert_allclose(
        m.jnt_range[m.jnt_qposadr.searchsorted(sc.arm_qpos_adr)],
        mjcf.PANDA_JOINT_LIMITS,
        atol=1e-6,
    )


def test_home_pose_points_down_above_table(sc):
    m = sc.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_kinematics(m, d)
    pos, rot = d.site_xpos[sc.ee_site], d.site_xmat[sc.ee_site].reshape(3, 3)
    assert 0.3 < pos[0] < 0.6 and abs(pos[1]) < 1e-6 and 0.3 < pos[2] < 0.5, pos
    np.testing.assert_allclose(rot[:, 2], [0, 0, -1], atol=1e-6)  # fingers point down
    np.testing.assert_allclose(np.abs(rot[:, 1]), [0, 1, 0], atol=1e-5)  # close along world y
    np.testing.assert_allclose(d.qpos[sc.finger_qpos_adr], [mjcf.FINGER_TRAVEL] * 2)


def test_contact_pairs_are_few_and_supported(sc):
    m = sc.mj_model
    pairs = scene.contact_pairs(m)
    slots, capped = scene.contact_slots(m, capped=False), scene.contact_slots(m)
    print(
        f"\n{sc.name}: {len(pairs)} candidate geom pairs, {slots} contact slots, capped to {capped}"
    )
    assert len(pairs) <= MAX_PAIRS[sc.name] and slots <= MAX_SLOTS[sc.name]
    assert capped == min(slots, sc.options.max_contact_points)
    robot_links = {m.geom(g).name for g in np.flatnonzero(sc.geom_object == 1)}
    pads = {"pad_left", "pad_right"}
    for g1, g2 in pairs:
        t = frozenset([m.geom_type[m.geom(g1).id], m.geom_type[m.geom(g2).id]])
        assert t in _ALLOWED, (g1, g2)
        assert not ({g1, g2} & (robot_links - pads)), f"arm link in a contact pair: {g1, g2}"
    named = {frozenset(p) for p in pairs}
    objects = [o for o in sc.object_bodies if o != "umbrella"]
    for obj in objects:  # every free object rests on the table
        body = m.body(obj).id
        assert any(
            frozenset(["table", m.geom(g).name]) in named
            for g in range(m.ngeom)
            if m.geom_bodyid[g] == body
        ), obj
    assert frozenset(["table", "pad_left"]) in named
    if sc.name == "playtable":
        for obj in sc.object_bodies:
            assert frozenset(["pad_left", obj]) in named and frozenset(["pad_right", obj]) in named
        for handle in ("drawer_handle", "slider_handle", "button", "switch"):
            assert frozenset(["pad_left", handle]) in named
        assert frozenset(["red_block", "blue_block"]) in named
    else:
        assert frozenset(["knife_handle", "chopping_board"]) in named
        assert frozenset(["umbrella_canopy", "umbrella_stand0"]) in named
        assert frozenset(["pad_right", "target_cup_wall0"]) in named


def test_segmentation_ids(sc):
    m = sc.mj_model
    assert sc.geom_object.shape == (m.ngeom,) and sc.geom_object.dtype == np.int32
    assert sc.object_names[:2] == ("background", "robot")
    assert set(np.unique(sc.geom_object)) == set(range(len(sc.object_names)))
    for g in ("floor", "table", "pad_left", "hand", "link3_0"):
        expected = 0 if g in ("floor", "table") else 1
        assert sc.geom_object[sc.geom_id(g)] == expected
    for name in sc.object_bodies:
        body = sc.object_bodies[name]
        assert np.all(sc.geom_object[m.geom_bodyid == body] == sc.seg_id(name))
    if sc.name == "playtable":
        assert sc.geom_object[sc.geom_id("led")] == sc.seg_id("led")
        assert sc.geom_object[sc.geom_id("lightbulb")] == sc.seg_id("lightbulb")
        assert sc.geom_object[sc.geom_id("drawer_handle")] == sc.seg_id("drawer")
    with pytest.raises(KeyError, match="not in scene"):
        sc.seg_id("no_such_object")


def test_unknown_scene_and_bad_options_raise():
    with pytest.raises(ValueError, match="unknown scene"):
        scene.load_scene("kitchen")
    with pytest.raises(ValueError, match="solver"):
        mjcf.PhysicsOptions(solver="PGS")


def test_load_scene_is_cached():
    assert scene.load_scene("playtable") is scene.load_scene("playtable")


# ----------------------------------------------------------------------------------------------
# Physics, in MJX, through the shared batched control step
# ----------------------------------------------------------------------------------------------


def _batch(d, n):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), d)


def _set_world(data, i, **fields):
    return data.replace(**{k: getattr(data, k).at[i].set(v) for k, v in fields.items()})


def _run(sc, data, actions):
    """actions: [T, B, 7] -> final data (each control step is one call of the shared program)."""
    step = control.batched_control_step(sc, CFG)
    for a in actions:
        data = step(data, a)
    return data


def _pick(home, grasp, yaw=0.0, lift=0.1, steps=3 * STEPS_1S):
    """Absolute actions [steps, 7]: above `grasp`, down, close, lift by `lift` (linear ramps)."""
    out = np.zeros((steps, 7), np.float32)
    above = np.array([grasp[0], grasp[1], grasp[2] + 0.15])
    rot_from, rot_to = home[3:6], np.array([math.pi, 0.0, yaw])
    for t in range(steps):
        if t < 20:
            a = t / 20
            pos, rot, grip = home[:3] * (1 - a) + above * a, rot_from * (1 - a) + rot_to * a, 1.0
        elif t < 45:
            a = (t - 20) / 25
            pos, rot, grip = above * (1 - a) + np.asarray(grasp) * a, rot_to, 1.0
        elif t < 60:
            pos, rot, grip = np.asarray(grasp), rot_to, 0.0
        else:
            pos = np.asarray(grasp) + [0, 0, lift * min(1.0, (t - 60) / 20)]
            rot, grip = rot_to, 0.0
        out[t, :3], out[t, 3:6], out[t, 6] = pos, rot, grip
    return out


def _touching(data, world, geom_a, geoms_b):
    """Whether geom_a is in contact (dist < 1 mm) with any of geoms_b in `world`."""
    con = data._impl.contact
    g1, g2, dist = (np.asarray(x[world]) for x in (con.geom1, con.geom2, con.dist))
    hit = (g1 == geom_a) & np.isin(g2, geoms_b) | (g2 == geom_a) & np.isin(g1, geoms_b)
    return bool(np.any(hit & (dist < 1e-3)))


@pytest.fixture(scope="module")
def playtable_run():
    """Three playtable worlds, 3 s each: 0 holds home; 1 pushes every fixture with a constant
    generalised force; 2 picks the red block and lifts it 10 cm. Returns (scene, [state per s])."""
    sc = scene.load_scene("playtable")
    m = sc.mj_model
    home = control.home_action(sc)
    start = scene.home_data(sc)
    data = _batch(start, 3)
    qfrc = np.zeros(m.nv)
    for name, force in (("drawer", 15.0), ("slider", 15.0), ("button", -3.0), ("switch", 0.05)):
        qfrc[m.jnt_dofadr[m.joint(name).id]] = force
    data = _set_world(data, 1, qfrc_applied=jnp.asarray(qfrc, jnp.float32))
    red = np.asarray(start.qpos)[sc.object_qpos_adr["red_block"] :][:3]
    actions = np.broadcast_to(home, (3 * STEPS_1S, 3, 7)).copy()
    actions[:, 2] = _pick(home, red)
    states = []
    for t0 in range(0, len(actions), STEPS_1S):
        data = _run(sc, data, jnp.asarray(actions[t0 : t0 + STEPS_1S]))
        states.append(jax.device_get(data))
    return sc, states


def test_arm_holds_home_and_blocks_rest(playtable_run):
    sc, states = playtable_run
    start = scene.home_data(sc)
    for d in states:
        q = np.asarray(d.qpos[0])
        assert np.all(np.isfinite(q))
        np.testing.assert_allclose(q[sc.arm_qpos_adr], start.qpos[sc.arm_qpos_adr], atol=2e-3)
        for name in ("red_block", "blue_block", "pink_block"):
            a = sc.object_qpos_adr[name]
            half = sc.mj_model.geom_size[sc.geom_id(name)][2]
            drift = np.abs(q[a : a + 2] - np.asarray(start.qpos[a : a + 2])).max()
            assert drift < 1e-3, (name, drift)
            # Resting on the table plane z = 0: penetration under 1 mm.
            assert abs(q[a + 2] - half) < 1e-3, (name, q[a + 2], half)


def test_fixtures_move_when_pushed(playtable_run):
    sc, states = playtable_run
    q = np.asarray(states[0].qpos[1])  # after 1 s of pushing
    adr = sc.fixture_qpos_adr
    assert q[adr["drawer"]] > 0.1, q[adr["drawer"]]  # opened (toward the robot)
    assert q[adr["slider"]] > 0.1, q[adr["slider"]]
    assert q[adr["button"]] < -0.01, q[adr["button"]]  # pressed against its spring
    assert q[adr["switch"]] > 0.2, q[adr["switch"]]
    # Joint ranges hold: nothing overshoots past its limit by more than a few millimetres.
    q_end = np.asarray(states[-1].qpos[1])
    for name, (lo, hi) in sc.fixture_ranges.items():
        assert lo - 5e-3 < q_end[adr[name]] < hi + 5e-3, name
    # Unpushed worlds keep their fixtures where they were.
    q0 = np.asarray(states[-1].qpos[0])
    for name in adr:
        assert abs(q0[adr[name]]) < 1e-3, name


def test_pads_close_on_block_and_lift_it(playtable_run):
    sc, states = playtable_run
    d = states[-1]
    q = np.asarray(d.qpos[2])
    a = sc.object_qpos_adr["red_block"]
    assert q[a + 2] > 0.025 + 0.08, f"red block not lifted: z = {q[a + 2]:.3f}"
    # Both pads touch the block, and the fingers stopped at the block's half width (2.5 cm).
    for pad in sc.finger_pad_geoms:
        assert _touching(d, 2, pad, [sc.geom_id("red_block")]), f"pad {pad} misses the block"
    np.testing.assert_allclose(q[sc.finger_qpos_adr], [0.025, 0.025], atol=3e-3)
    for d in states:
        assert np.all(np.isfinite(np.asarray(d.qpos))) and np.all(np.isfinite(np.asarray(d.qvel)))


@pytest.fixture(scope="module")
def rlbench_run():
    """Four rlbench worlds: 1 s settling, then 3 s in which world 0 holds home, 1 grasps the
    target cup by a wall, 2 lifts the umbrella out of its stand by the handle, 3 lifts the knife."""
    sc = scene.load_scene("rlbench")
    home = control.home_action(sc)
    data = _batch(scene.home_data(sc), 4)
    data = _run(sc, data, jnp.broadcast_to(jnp.asarray(home), (STEPS_1S, 4, 7)))
    settled = jax.device_get(data)
    q = np.asarray(settled.qpos[2])
    cup = q[sc.object_qpos_adr["target_cup"] :][:3]
    wall = [cup[0], cup[1] + mjcf.CUP_HALF - mjcf.CUP_WALL, 0.06]  # the +y wall's top band
    a = sc.object_qpos_adr["umbrella"]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, q[a + 3 : a + 7].astype(np.float64))
    handle = q[a : a + 3] + rot.reshape(3, 3) @ np.array([0, 0, 0.3175])
    knife = q[sc.object_qpos_adr["knife"] :][:3]
    actions = np.broadcast_to(home, (3 * STEPS_1S, 4, 7)).copy()
    actions[:, 1] = _pick(home, wall, lift=0.1)
    actions[:, 2] = _pick(home, handle, lift=0.2)
    actions[:, 3] = _pick(home, [knife[0], knife[1], 0.012], yaw=0.3, lift=0.08)
    data = _run(sc, data, jnp.asarray(actions))
    return sc, settled, jax.device_get(data)


def test_rlbench_objects_rest_nan_free(rlbench_run):
    sc, settled, d = rlbench_run
    start = scene.home_data(sc)
    for state in (settled, d):
        assert np.all(np.isfinite(np.asarray(state.qpos)))
        assert np.all(np.isfinite(np.asarray(state.qvel)))
    q = np.asarray(d.qpos[0])
    for name in ("target_cup", "distractor_cup", "knife"):
        a = sc.object_qpos_adr[name]
        drift = np.abs(q[a : a + 3] - np.asarray(start.qpos[a : a + 3])).max()
        assert drift < 2e-3, (name, drift)
    # The umbrella leans in its stand but stays inside it.
    a = sc.object_qpos_adr["umbrella"]
    stand = np.asarray(start.mocap_pos[sc.mocap_ids["umbrella_stand"]])
    assert np.abs(q[a : a + 2] - stand[:2]).max() < 0.05 and q[a + 2] > -0.01


def test_rlbench_objects_can_be_grasped(rlbench_run):
    sc, settled, d = rlbench_run
    q0, q = np.asarray(settled.qpos), np.asarray(d.qpos)
    cup, umbrella, knife = (sc.object_qpos_adr[n] for n in ("target_cup", "umbrella", "knife"))
    walls = [sc.geom_id(f"target_cup_wall{k}") for k in range(4)]
    assert q[1, cup + 2] - q0[1, cup + 2] > 0.08, "cup not lifted"
    assert all(_touching(d, 1, pad, walls) for pad in sc.finger_pad_geoms)
    assert q[2, umbrella + 2] > mjcf.UMBRELLA_STAND_HEIGHT, "umbrella still in its stand"
    assert q[3, knife + 2] - q0[3, knife + 2] > 0.06, "knife not lifted"
    assert _touching(d, 3, sc.finger_pad_geoms[0], [sc.geom_id("knife_handle")])


@pytest.mark.parametrize("name", scene.SCENE_NAMES)
def test_the_sim_workspace_holds_every_object_and_fixture(name):
    """The `<loc>` / cloud / encoder workspace of the sim data is the controller's target box,
    and every geom but the arm's, the table's and the floor's lies inside it."""
    from vla3d_jax.data.sim import SIM_ACTION_BOUNDS, SIM_WORKSPACE

    cfg = control.ControlConfig()
    assert SIM_WORKSPACE.lo == cfg.workspace_low and SIM_WORKSPACE.hi == cfg.workspace_high
    assert (SIM_ACTION_BOUNDS.xyz_lo, SIM_ACTION_BOUNDS.xyz_hi) == (
        SIM_WORKSPACE.lo,
        SIM_WORKSPACE.hi,
    )
    m = scene.load_scene(name).mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    arm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "link0")
    lo, hi = np.asarray(SIM_WORKSPACE.lo), np.asarray(SIM_WORKSPACE.hi)
    checked = 0
    for g in range(m.ngeom):
        body = m.geom_bodyid[g]
        if body == 0 or m.body_rootid[body] == arm:
            continue  # the world's geoms (floor, table) and the arm
        half = (
            np.abs(d.geom_xmat[g].reshape(3, 3)) @ m.geom_size[g]
            if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
            else np.full(3, m.geom_rbound[g])
        )
        name_g = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
        assert (d.geom_xpos[g] - half >= lo - 1e-3).all(), name_g
        assert (d.geom_xpos[g] + half <= hi + 1e-3).all(), name_g
        checked += 1
    assert checked >= 10
