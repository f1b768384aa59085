"""Scene options of the envs (``hide_robot``, ``randomize_objects``, ``home_noise``,
``gripper_marker``, ``hide_arm``, ``home_pose``), on the real
MuJoCo simulation: the CPU backend for every task, the warp backend on warp's CPU device."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import franka_pref_envs  # noqa: F401
from franka_pref_envs import bench, panda
from franka_pref_envs.tasks import TASK_IDS, get_task
from franka_pref_envs.vector_env import HAND_BODY, HIDDEN_GROUP, ROBOT_ROOT_BODY

N = 3
OTHER_POSE = np.array([0.5, 0.3, -0.4, -1.6, 0.6, 1.6, 0.0])  # an arm pose far from home


@pytest.fixture(params=TASK_IDS)
def task_id(request):
    return request.param


def make(task_id, n=N, **kw):
    return gym.make_vec(task_id, num_envs=n, **kw)


def robot_geoms(m):
    return np.flatnonzero(m.body_rootid[m.geom_bodyid] == m.body(ROBOT_ROOT_BODY).id)


def qpos(env):
    return np.stack([d.qpos.copy() for d in env.unwrapped._datas])


def arm_qpos(env):
    return qpos(env)[:, env.unwrapped._arm_qadr]


def pose_arm(env, q):
    """Put every env's arm at joint angles ``q`` (kinematics only, nothing else moves)."""
    u = env.unwrapped
    for d in u._datas:
        d.qpos[u._arm_qadr] = q
        mujoco.mj_forward(u.model, d)


def frames(env):
    return np.array(env.unwrapped.render_batch())


def dilate(mask):
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= out[:, :-1].copy()
    out[:, :-1] |= out[:, 1:].copy()
    return out


# ------------------------------------------------------------------------------------- hide_robot
def test_hide_robot_frames_show_no_robot(task_id):
    """With hide_robot, moving the arm changes no pixel; without it, it does. Hidden and visible
    frames of the same state differ only where the visible frame shows the robot, the robot's
    drawn geoms sit in HIDDEN_GROUP, and the task's object is still drawn."""
    hid = make(task_id, 2, render_mode="rgb_array", hide_robot=True)
    vis = make(task_id, 2, render_mode="rgb_array")
    try:
        hid.reset(seed=4)
        vis.reset(seed=4)
        m_h, m_v = hid.unwrapped.model, vis.unwrapped.model
        robot = robot_geoms(m_v)
        assert (m_v.geom_group[robot] <= 2).any()  # the robot is drawn by default
        drawn = robot[m_v.geom_group[robot] <= 2]
        assert (m_h.geom_group[drawn] == HIDDEN_GROUP).all()
        others = np.setdiff1d(np.arange(m_v.ngeom), robot)
        np.testing.assert_array_equal(m_h.geom_group[others], m_v.geom_group[others])
        for f in ("geom_contype", "geom_conaffinity", "geom_rgba", "geom_size"):
            np.testing.assert_array_equal(getattr(m_h, f), getattr(m_v, f))

        fh, fv = frames(hid), frames(vis)
        # visible vs hidden, same state: they differ, and only on (or next to) robot pixels
        seg = bench.SegmentationCamera(m_v, 128, 128)
        try:
            for i, d in enumerate(vis.unwrapped._datas):
                robot_px = dilate(np.isin(seg(d), robot))
                differ = (fh[i] != fv[i]).any(-1)
                assert differ.sum() > 100
                assert not (differ & ~robot_px).any()
        finally:
            seg.close()
        # the task's object is still in the hidden frames, and no robot geom is drawn
        seg = bench.SegmentationCamera(m_h, 128, 128)
        try:
            obj = hid.unwrapped.task.view_geoms(m_h)["object"]
            for d in hid.unwrapped._datas:
                ids = seg(d)
                assert np.isin(ids, obj).sum() > 20
                assert not np.isin(ids, robot).any()
        finally:
            seg.close()

        # another arm pose: no pixel changes with hide_robot, many without
        pose_arm(hid, OTHER_POSE)
        pose_arm(vis, OTHER_POSE)
        np.testing.assert_array_equal(frames(hid), fh)
        assert ((frames(vis) != fv).any(-1).sum(axis=(1, 2)) > 100).all()
    finally:
        hid.close(), vis.close()


def test_hide_robot_keeps_the_object_colour():
    """Push Button: the red button is in the hidden frame, where its segmentation says."""
    env = make("FrankaPushButton-v0", 1, render_mode="rgb_array", hide_robot=True)
    try:
        env.reset(seed=0)
        f = frames(env)[0].astype(int)
        u = env.unwrapped
        seg = bench.SegmentationCamera(u.model, 128, 128)
        try:
            ids = seg(u._datas[0])
        finally:
            seg.close()
        button = np.isin(ids, get_task("push_button").view_geoms(u.model)["object"])
        red = (f[..., 0] > 120) & (f[..., 0] > f[..., 1] + 60) & (f[..., 0] > f[..., 2] + 60)
        assert button.sum() > 20 and (red & button).sum() > 0.8 * button.sum()
    finally:
        env.close()


@pytest.mark.parametrize("tid, option", [("FrankaSoccer-v0", "hide_robot"), ("FrankaOpenDrawer-v0", "hide_robot"),
                                         ("FrankaOpenDrawer-v0", "hide_arm")])
def test_what_the_camera_draws_leaves_the_physics_alone(tid, option):
    """hide_robot / hide_arm: the same seed and actions give bit-identical observations, success,
    progress and states, with frames rendered in between."""
    a = np.random.default_rng(1).uniform(-1, 1, (12, N, 8)).astype(np.float32)
    envs = [make(tid, render_mode="rgb_array", **{option: h}) for h in (False, True)]
    try:
        outs = [e.reset(seed=9) for e in envs]
        np.testing.assert_array_equal(outs[0][0], outs[1][0])
        for t in range(len(a)):
            outs = [e.step(a[t]) for e in envs]
            if t % 4 == 0:
                for e in envs:
                    e.unwrapped.render_batch()  # rendering does not touch the physics
            (o0, _, _, _, i0), (o1, _, _, _, i1) = outs
            np.testing.assert_array_equal(o0, o1)
            np.testing.assert_array_equal(i0["success"], i1["success"])
            np.testing.assert_array_equal(i0["progress"], i1["progress"])
        np.testing.assert_array_equal(qpos(envs[0]), qpos(envs[1]))
        assert np.abs(qpos(envs[0]) - qpos(envs[0])[:1]).max() > 1e-3  # the envs did move apart
    finally:
        for e in envs:
            e.close()


# --------------------------------------------------------------------------------- gripper_marker
def green(f):
    """Pixels of the marker's green (0.1, 0.85, 0.2), lit or shaded: green well above red and blue."""
    f = f.astype(int)
    return (f[..., 1] > 80) & (f[..., 1] > f[..., 0] + 50) & (f[..., 1] > f[..., 2] + 50)


def test_gripper_marker_shows_where_the_gripper_is():
    """hide_robot + gripper_marker: the frames hold a green blob where grip_site projects, it moves
    with the arm, nothing else of the robot is drawn; without the marker there is no green."""
    tid = "FrankaOpenDrawer-v0"
    env = make(tid, 2, render_mode="rgb_array", hide_robot=True, gripper_marker=True, randomize_objects=False)
    bare = make(tid, 2, render_mode="rgb_array", hide_robot=True, randomize_objects=False)
    try:
        u = env.unwrapped
        assert u.metadata["scene"]["gripper_marker"] is True
        m = u.model
        g = m.geom("grip_marker")
        assert m.geom_group[g.id] == 0 and m.geom_contype[g.id] == 0 and m.geom_conaffinity[g.id] == 0
        assert (m.geom_group[robot_geoms(m)] == HIDDEN_GROUP).sum() == len(robot_geoms(m)) - 1
        env.reset(seed=0), bare.reset(seed=0)
        f, fb = frames(env), frames(bare)
        assert green(fb).sum() == 0
        cam = u.task.camera
        for k in range(2):
            mask = green(f[k])
            assert mask.sum() >= 4, mask.sum()
            ys, xs = np.nonzero(mask)
            site = u._datas[k].site_xpos[u._grip_site]
            col, row, _ = cam.project(site, u.width, u.height)
            assert abs(xs.mean() + 0.5 - col) < 3 and abs(ys.mean() + 0.5 - row) < 3, (xs.mean(), ys.mean(), col, row)
            # away from the marker the two cameras draw the same scene
            np.testing.assert_array_equal(f[k][~dilate(dilate(mask))], fb[k][~dilate(dilate(mask))])
        before = green(f[0])
        pose_arm(env, OTHER_POSE)
        assert (green(frames(env)[0]) != before).sum() > 4      # the marker follows the arm
    finally:
        env.close(), bare.close()


def test_gripper_marker_physics_identical():
    """The marker has no contact and no mass: the same seed and actions give bit-identical states."""
    a = np.random.default_rng(2).uniform(-1, 1, (12, N, 8)).astype(np.float32)
    envs = [make("FrankaPushButton-v0", home_noise=0.1, gripper_marker=g) for g in (False, True)]
    try:
        outs = [e.reset(seed=4) for e in envs]
        np.testing.assert_array_equal(outs[0][0], outs[1][0])
        for t in range(len(a)):
            (o0, *_), (o1, *_) = [e.step(a[t]) for e in envs]
            np.testing.assert_array_equal(o0, o1)
        np.testing.assert_array_equal(qpos(envs[0]), qpos(envs[1]))
        assert envs[1].unwrapped.model.nbody == envs[0].unwrapped.model.nbody
        np.testing.assert_array_equal(envs[1].unwrapped.model.body_mass, envs[0].unwrapped.model.body_mass)
    finally:
        for e in envs:
            e.close()


# --------------------------------------------------------------------------------------- hide_arm
def hand_geoms(m):
    hand = m.body(HAND_BODY).id
    ids = []
    for g in range(m.ngeom):
        b = m.geom_bodyid[g]
        while b not in (0, hand):
            b = m.body_parentid[b]
        if b == hand:
            ids.append(g)
    return np.array(ids)


@pytest.mark.parametrize("tid", ["FrankaOpenDrawer-v0", "FrankaPushButton-v0"])
def test_hide_arm_draws_the_hand_only(tid):
    """hide_arm: the arm's links are in HIDDEN_GROUP, the hand's geoms keep their groups; the
    camera shows hand pixels and no arm pixel; the frame differs from the full robot's only on
    robot pixels; moving the arm moves the hand in the frame."""
    env = make(tid, 2, render_mode="rgb_array", hide_arm=True, randomize_objects=False)
    vis = make(tid, 2, render_mode="rgb_array", randomize_objects=False)
    try:
        assert env.unwrapped.metadata["scene"]["hide_arm"] is True
        m, mv = env.unwrapped.model, vis.unwrapped.model
        robot, hand = robot_geoms(mv), hand_geoms(mv)
        arm = np.setdiff1d(robot, hand)
        assert len(hand) > 2 and len(arm) > 5
        assert (m.geom_group[arm] == HIDDEN_GROUP).all()
        np.testing.assert_array_equal(m.geom_group[hand], mv.geom_group[hand])
        assert (mv.geom_group[hand] <= 2).any()
        others = np.setdiff1d(np.arange(mv.ngeom), arm)
        np.testing.assert_array_equal(m.geom_group[others], mv.geom_group[others])
        env.reset(seed=1), vis.reset(seed=1)
        pose_arm(env, OTHER_POSE), pose_arm(vis, OTHER_POSE)   # the hand in view, over the table
        f, fv = frames(env), frames(vis)
        seg_v = bench.SegmentationCamera(mv, 128, 128)
        seg = bench.SegmentationCamera(m, 128, 128)
        try:
            for i in range(2):
                ids, ids_v = seg(env.unwrapped._datas[i]), seg_v(vis.unwrapped._datas[i])
                assert np.isin(ids, hand).sum() > 30
                assert not np.isin(ids, arm).any()
                assert np.isin(ids_v, arm).sum() > 40           # the full robot shows its arm
                differ = (f[i] != fv[i]).any(-1)
                assert differ.sum() > 40
                assert not (differ & ~dilate(np.isin(ids_v, robot))).any()
        finally:
            seg.close(), seg_v.close()
        pose_arm(env, panda.HOME_QPOS)
        assert ((frames(env) != f).any(-1).sum(axis=(1, 2)) > 30).all()
    finally:
        env.close(), vis.close()


# ------------------------------------------------------------------------------ randomize_objects
def test_randomize_objects_false_fixes_the_placement(task_id):
    """Every env and every reset (any seed) starts from one state: arm at home, objects at the
    task's nominal pose; with randomization (the default) the envs differ."""
    env = make(task_id, randomize_objects=False)
    rnd = make(task_id)
    try:
        states, obs = [], []
        for seed in (0, 1, None):
            o, _ = env.reset(seed=seed)
            obs.append(o)
            states.append(qpos(env))
        obs, states = np.concatenate(obs), np.concatenate(states)
        np.testing.assert_array_equal(obs, np.broadcast_to(obs[0], obs.shape))
        np.testing.assert_array_equal(states, np.broadcast_to(states[0], states.shape))
        goals = env.unwrapped._goal
        np.testing.assert_array_equal(goals, np.broadcast_to(goals[0], goals.shape))
        np.testing.assert_array_equal(arm_qpos(env)[0], panda.HOME_QPOS)
        o, _ = rnd.reset(seed=0)
        assert np.abs(o[1:, 18:] - o[0, 18:]).max() > 1e-3
    finally:
        env.close(), rnd.close()


def test_nominal_placements():
    """The centres of the sampling ranges, the identity orientation for free bodies, the
    minimum distances kept, and no draw from the generator."""
    from franka_pref_envs.tasks import soccer, sweep_into

    expected = {
        "open_drawer": ("mocap", "cabinet", (0.0, 0.74, 0.0)),
        "open_window": ("mocap", "window", (0.0, 0.68, 0.0)),
        "push_button": ("mocap", "button_box", (0.0, 0.65, 0.0)),
        "soccer": ("free", "ball_free", (0.0, 0.49, soccer.BALL_R, 1.0, 0.0, 0.0, 0.0)),
        "sweep_into": ("free", "cube_free", (0.0, 0.47, sweep_into.CUBE_HALF, 1.0, 0.0, 0.0, 0.0)),
    }
    for name, (kind, key, value) in expected.items():
        rng = np.random.default_rng(0)
        before = rng.bit_generator.state
        cfg = get_task(name).sample(rng, randomize=False)
        assert rng.bit_generator.state == before
        np.testing.assert_allclose(cfg[kind][key], value, atol=1e-12)
    cfg = get_task("soccer").sample(None, randomize=False)
    ball, goal = np.array(cfg["free"]["ball_free"][:2]), np.array(cfg["mocap"]["goal"][:2])
    np.testing.assert_allclose(goal, [0.0, 0.69], atol=1e-12)
    assert np.linalg.norm(ball - goal) >= soccer.MIN_DIST
    cfg = get_task("sweep_into").sample(None, randomize=False)
    cube = np.array(cfg["free"]["cube_free"][:2])
    assert np.linalg.norm(cube - [sweep_into.HOLE_X, sweep_into.HOLE_Y]) >= sweep_into.MIN_DIST


def test_default_resets_unchanged():
    """randomize=True draws exactly what the samplers drew before the option (spot values of
    seeded resets), and home_noise=0 draws nothing more."""
    env = make("FrankaSoccer-v0", home_noise=0.0, randomize_objects=True)
    try:
        o, _ = env.reset(seed=5)
        np.testing.assert_allclose(o[:, 18:20], [[-0.07534232, 0.49649933], [-0.04936923, 0.4473899],
                                                 [0.0267459, 0.46927947]], atol=1e-7)
        np.testing.assert_allclose(o[:, 21:23], [[-0.07340499, 0.67038643], [0.06387553, 0.69611186],
                                                 [0.00382929, 0.7293229]], atol=1e-7)
        np.testing.assert_array_equal(arm_qpos(env), np.broadcast_to(panda.HOME_QPOS, (N, 7)))
    finally:
        env.close()


# ------------------------------------------------------------------------------------- home_noise
def test_home_noise():
    noise = 0.1
    env = make("FrankaPushButton-v0", 4, home_noise=noise, randomize_objects=False)
    twin = make("FrankaPushButton-v0", 4, home_noise=noise, randomize_objects=False)
    plain = make("FrankaPushButton-v0", 4)
    try:
        o, _ = env.reset(seed=2)
        q = arm_qpos(env)
        assert (np.abs(q - panda.HOME_QPOS) <= noise).all()
        assert np.abs(q - panda.HOME_QPOS).max() > 0.3 * noise
        assert np.abs(q[1:] - q[0]).min(axis=1).min() > 0  # every env its own start
        assert len({tuple(r) for r in np.round(q, 9)}) == 4
        u = env.unwrapped
        np.testing.assert_array_equal(np.stack([d.ctrl[:7] for d in u._datas]), q)
        np.testing.assert_array_equal(np.stack([d.qvel for d in u._datas]), 0.0)
        np.testing.assert_allclose(o[:, :7], q, atol=1e-6)  # observed as it is
        # reproducible with the seed; another seed, another start; the next reset draws anew
        twin.reset(seed=2)
        np.testing.assert_array_equal(arm_qpos(twin), q)
        twin.reset(seed=3)
        assert np.abs(arm_qpos(twin) - q).max() > 1e-3
        env.reset()
        assert np.abs(arm_qpos(env) - q).max() > 1e-3
        # the objects are drawn first: with randomized objects, the same placement as noise 0
        a = make("FrankaPushButton-v0", 4, home_noise=noise)
        try:
            a.reset(seed=2)
            plain.reset(seed=2)
            obj = a.unwrapped._task_qadr
            np.testing.assert_array_equal(a.unwrapped._goal, plain.unwrapped._goal)
            np.testing.assert_array_equal(qpos(a)[:, obj], qpos(plain)[:, obj])
            np.testing.assert_array_equal(np.stack([d.mocap_pos for d in a.unwrapped._datas]),
                                          np.stack([d.mocap_pos for d in plain.unwrapped._datas]))
        finally:
            a.close()
        # 0: exactly home, the targets too
        np.testing.assert_array_equal(arm_qpos(plain), np.broadcast_to(panda.HOME_QPOS, (4, 7)))
        np.testing.assert_array_equal(np.stack([d.ctrl[:7] for d in plain.unwrapped._datas]),
                                      np.broadcast_to(panda.HOME_QPOS, (4, 7)))
        # the arm holds the noisy start pose with zero-velocity targets there (a step of the
        # action that commands that pose keeps it there)
        env.reset(seed=2)
        env.step(u.actions_for(q, -np.ones(4)))
        assert np.abs(arm_qpos(env) - q).max() < 0.02
    finally:
        env.close(), twin.close(), plain.close()


def test_home_noise_is_clipped_to_the_joint_range():
    env = make("FrankaOpenDrawer-v0", 8, home_noise=5.0)
    try:
        env.reset(seed=0)
        u = env.unwrapped
        q = arm_qpos(env)
        assert (q >= u._q_lo).all() and (q <= u._q_hi).all()
        assert np.isclose(q, u._q_lo).any() or np.isclose(q, u._q_hi).any()
        np.testing.assert_array_equal(np.stack([d.ctrl[:7] for d in u._datas]), q)
    finally:
        env.close()


# ------------------------------------------------------------------------------ kwargs, metadata
def test_metadata_and_single_env():
    env = make("FrankaPushButton-v0", 2, hide_robot=True, randomize_objects=False, home_noise=0.1)
    assert env.unwrapped.metadata["scene"] == {"hide_robot": True, "randomize_objects": False,
                                               "home_noise": 0.1, "gripper_marker": False, "hide_arm": False,
                                               "home_pose": "standard"}
    env.close()
    env = make("FrankaPushButton-v0", 2)
    assert env.unwrapped.metadata["scene"] == {"hide_robot": False, "randomize_objects": True,
                                               "home_noise": 0.0, "gripper_marker": False, "hide_arm": False,
                                               "home_pose": "standard"}
    env.close()
    single = gym.make("FrankaSoccer-v0", hide_robot=True, randomize_objects=False, home_noise=0.05)
    try:
        assert single.unwrapped.metadata["scene"] == {"hide_robot": True, "randomize_objects": False,
                                                      "home_noise": 0.05, "gripper_marker": False,
                                                      "hide_arm": False, "home_pose": "standard"}
        o1, _ = single.reset(seed=0)
        o2, _ = single.reset(seed=1)
        np.testing.assert_array_equal(o1[18:], o2[18:])  # objects fixed
        assert np.abs(o1[:7] - o2[:7]).max() > 0  # the arm's start varies
        assert np.abs(o1[:7] - panda.HOME_QPOS).max() <= 0.05 + 1e-6
    finally:
        single.close()


@pytest.mark.parametrize("kw, err", [
    ({"hide_robot": 1}, TypeError),
    ({"hide_robot": "yes"}, TypeError),
    ({"randomize_objects": None}, TypeError),
    ({"gripper_marker": "on"}, TypeError),
    ({"hide_arm": 1}, TypeError),
    ({"hide_arm": True, "hide_robot": True}, ValueError),
    ({"home_noise": "0.1"}, TypeError),
    ({"home_noise": True}, TypeError),
    ({"home_noise": -0.1}, ValueError),
    ({"home_noise": float("nan")}, ValueError),
    ({"home_noise": float("inf")}, ValueError),
    ({"home_pose": "low"}, ValueError),
    ({"home_pose": None}, ValueError),
])
def test_bad_scene_kwargs(kw, err):
    with pytest.raises(err, match=next(iter(kw))):
        make("FrankaPushButton-v0", 1, **kw)


def test_unknown_kwarg_lists_the_scene_options():
    with pytest.raises(TypeError, match="hide_robot, randomize_objects, home_noise, gripper_marker, hide_arm, home_pose"):
        make("FrankaPushButton-v0", 1, hide_gripper=True)


def test_numpy_scalars_accepted():
    env = make("FrankaPushButton-v0", 1, hide_robot=np.bool_(True), home_noise=np.float32(0.1))
    assert env.unwrapped.metadata["scene"]["hide_robot"] is True
    assert env.unwrapped.metadata["scene"]["home_noise"] == pytest.approx(0.1)
    env.close()


def test_home_pose_near_puts_the_gripper_by_the_object(task_id):
    """home_pose="near": at reset the gripper centre sits at the object (nominal pose) plus the
    task's near_home_offset, pointing down; zero actions hold it there (the action mapping is
    centred on the new home); the standard home is unchanged."""
    t = get_task(task_id)
    env = make(task_id, 2, randomize_objects=False, home_pose="near")
    std = make(task_id, 1)
    try:
        u = env.unwrapped
        assert u.metadata["scene"]["home_pose"] == "near"
        np.testing.assert_array_equal(std.unwrapped.home_qpos, panda.HOME_QPOS)
        env.reset(seed=0)
        np.testing.assert_array_equal(arm_qpos(env), np.broadcast_to(u.home_qpos, (2, 7)))
        s = u.state()
        off = np.asarray(s.ee) - np.asarray(s.site_pos)[:, 0]
        np.testing.assert_allclose(off, np.broadcast_to(t.near_home_offset, (2, 3)), atol=1e-3)
        R = u._datas[0].site_xmat[u._grip_site].reshape(3, 3)
        assert R[2, 2] < -0.99                      # the gripper points down
        np.testing.assert_allclose(u.actions_for(u.home_qpos[None], np.zeros(1))[0, :7], 0.0, atol=1e-12)
        for _ in range(10):
            env.step(np.zeros((2, 8), np.float32))
        ee = np.asarray(u.state().ee)
        # held within 2 cm (the position actuators sag a little under gravity)
        assert np.linalg.norm(ee - (np.asarray(s.site_pos)[:, 0] + t.near_home_offset), axis=1).max() < 0.02
        # far nearer than from the standard home (25-33 cm)
        std.reset(seed=0)
        assert np.linalg.norm(np.asarray(std.unwrapped.state().ee) - np.asarray(std.unwrapped.state().site_pos)[:, 0]) > 0.2
    finally:
        env.close(), std.close()


@pytest.mark.parametrize("tid", ["FrankaOpenDrawer-v0", "FrankaPushButton-v0"])
def test_home_pose_near_random_actions_move_the_object(tid):
    """What the option is for: uniform random actions (the seed phase's) move the object from the
    near home within one episode, and not from the standard home (results/learning section 17)."""
    gains = {}
    for pose in ("standard", "near"):
        env = make(tid, 10, randomize_objects=False, home_noise=0.1, home_pose=pose)
        rng = np.random.default_rng(0)
        try:
            env.reset(seed=0)
            tp0 = np.asarray(env.unwrapped.visible_state()["task_progress"])
            gain = np.zeros(10)
            for _ in range(env.unwrapped.max_episode_steps):
                env.step(rng.uniform(-1, 1, (10, 8)).astype(np.float32))
                gain = np.maximum(gain, np.asarray(env.unwrapped.visible_state()["task_progress"]) - tp0)
            gains[pose] = gain
        finally:
            env.close()
    assert gains["standard"].max() < 1e-3, gains
    assert (gains["near"] > 0.05).sum() >= 1, gains


@pytest.mark.parametrize("tid", ["FrankaOpenDrawer-v0", "FrankaSoccer-v0"])
def test_expert_solves_from_the_near_home(tid):
    from franka_pref_envs.experts import expert_action
    env = make(tid, 2, randomize_objects=False, home_pose="near")
    try:
        env.reset(seed=0)
        done = np.zeros(2, bool)
        for _ in range(env.unwrapped.max_episode_steps):
            *_, info = env.step(expert_action(env))
            done |= np.asarray(info["success"], bool)
        assert done.all()
    finally:
        env.close()


# ------------------------------------------------------------------------------------------- warp
@pytest.mark.slow
def test_warp_backend_scene_options():
    """warp on its CPU device: hide_robot frames have no robot pixels (moving the arm changes
    nothing; it does without hide_robot), randomize_objects=False gives one placement, and the
    initial observations equal the CPU backend's for the same seed with home_noise > 0."""
    pytest.importorskip("mujoco_warp")
    torch = pytest.importorskip("torch")
    tid, n = "FrankaOpenDrawer-v0", 2
    kw = dict(render_mode="rgb_array", hide_robot=True, randomize_objects=False, home_noise=0.1)
    w = gym.make_vec(tid, num_envs=n, backend="warp", device="cpu", **kw)
    c = gym.make_vec(tid, num_envs=n, **kw)
    wv = gym.make_vec(tid, num_envs=n, backend="warp", device="cpu", **dict(kw, hide_robot=False))

    def pose_world_arms(env, q):
        u = env.unwrapped
        u._qpos[:, torch.as_tensor(u._arm_qadr)] = torch.tensor(np.array(q), dtype=torch.float32)
        with u._scoped():
            u._mjw.forward(u._m, u._d)

    try:
        assert w.unwrapped.metadata["scene"] == c.unwrapped.metadata["scene"]
        ow, _ = w.reset(seed=7)
        oc, _ = c.reset(seed=7)
        np.testing.assert_allclose(ow.numpy(), oc, atol=1e-5)
        q = oc[:, :7]
        assert np.abs(q[0] - q[1]).max() > 0 and (np.abs(q - panda.HOME_QPOS) <= 0.1 + 1e-6).all()
        np.testing.assert_allclose(w.unwrapped._ctrl[:, :7].numpy(), q, atol=1e-6)
        # fixed placement: the same objects in every world and after another seeded reset
        obj = ow.numpy()[:, 18:-8]
        ow2, _ = w.reset(seed=8)
        np.testing.assert_array_equal(np.concatenate([obj, ow2.numpy()[:, 18:-8]]),
                                      np.broadcast_to(obj[0], (2 * n, obj.shape[1])))
        oc2, _ = c.reset(seed=8)
        np.testing.assert_allclose(ow2.numpy(), oc2, atol=1e-5)
        # no robot pixels: moving the arm changes no pixel; the frames match the CPU camera's
        f0 = w.unwrapped.render_batch().numpy().copy()
        mad = np.abs(f0.astype(int) - np.array(c.unwrapped.render_batch()).astype(int)).mean()
        assert mad < 3.0, mad
        pose_world_arms(w, np.broadcast_to(OTHER_POSE, (n, 7)))
        np.testing.assert_array_equal(w.unwrapped.render_batch().numpy(), f0)
        # without hide_robot (same state) the warp camera draws the arm
        ov, _ = wv.reset(seed=8)
        np.testing.assert_array_equal(ov.numpy(), ow2.numpy())
        g0 = wv.unwrapped.render_batch().numpy().copy()
        assert ((g0 != f0).any(-1).sum(axis=(1, 2)) > 100).all()
        pose_world_arms(wv, np.broadcast_to(OTHER_POSE, (n, 7)))
        assert ((wv.unwrapped.render_batch().numpy() != g0).any(-1).sum(axis=(1, 2)) > 100).all()
    finally:
        w.close(), c.close(), wv.close()


@pytest.mark.slow
def test_warp_backend_draws_the_gripper_marker():
    """warp on its CPU device, hide_robot + gripper_marker: the marker's pixels sit where the CPU
    camera draws them, and the frames agree elsewhere too."""
    pytest.importorskip("mujoco_warp")
    pytest.importorskip("torch")
    kw = dict(render_mode="rgb_array", hide_robot=True, randomize_objects=False, home_noise=0.1, gripper_marker=True)
    w = gym.make_vec("FrankaOpenDrawer-v0", num_envs=2, backend="warp", device="cpu", **kw)
    c = gym.make_vec("FrankaOpenDrawer-v0", num_envs=2, **kw)
    try:
        assert w.unwrapped.metadata["scene"] == c.unwrapped.metadata["scene"]
        w.reset(seed=7), c.reset(seed=7)
        fw, fc = w.unwrapped.render_batch().numpy(), frames(c)
        assert np.abs(fw.astype(int) - fc.astype(int)).mean() < 3.0
        for k in range(2):
            mw, mc = green(fw[k]), green(fc[k])
            assert mw.sum() >= 4 and mc.sum() >= 4
            for axis in (0, 1):
                assert abs(np.nonzero(mw)[axis].mean() - np.nonzero(mc)[axis].mean()) < 1.5
    finally:
        w.close(), c.close()


@pytest.mark.slow
def test_warp_backend_draws_the_hand_only():
    """warp on its CPU device, hide_arm: the frames match the CPU camera's, and they differ from
    the full robot's warp frames (the arm is not drawn)."""
    pytest.importorskip("mujoco_warp")
    pytest.importorskip("torch")
    kw = dict(render_mode="rgb_array", randomize_objects=False, home_noise=0.1)
    w = gym.make_vec("FrankaOpenDrawer-v0", num_envs=2, backend="warp", device="cpu", hide_arm=True, **kw)
    wv = gym.make_vec("FrankaOpenDrawer-v0", num_envs=2, backend="warp", device="cpu", **kw)
    c = gym.make_vec("FrankaOpenDrawer-v0", num_envs=2, hide_arm=True, **kw)
    try:
        assert w.unwrapped.metadata["scene"] == c.unwrapped.metadata["scene"]
        w.reset(seed=7), wv.reset(seed=7), c.reset(seed=7)
        fw, fv, fc = w.unwrapped.render_batch().numpy(), wv.unwrapped.render_batch().numpy(), frames(c)
        assert np.abs(fw.astype(int) - fc.astype(int)).mean() < 3.0
        assert (fw != fv).any(-1).sum() > 100          # the arm, where it is in view, is not drawn
    finally:
        w.close(), wv.close(), c.close()


@pytest.mark.slow
def test_warp_backend_home_pose_near():
    """warp on its CPU device with home_pose="near": the same home pose and initial observations
    as the CPU backend, and zero actions command that pose."""
    pytest.importorskip("mujoco_warp")
    pytest.importorskip("torch")
    kw = dict(randomize_objects=False, home_noise=0.1, home_pose="near")
    w = gym.make_vec("FrankaPushButton-v0", num_envs=2, backend="warp", device="cpu", **kw)
    c = gym.make_vec("FrankaPushButton-v0", num_envs=2, **kw)
    try:
        np.testing.assert_array_equal(w.unwrapped.home_qpos, c.unwrapped.home_qpos)
        assert w.unwrapped.metadata["scene"] == c.unwrapped.metadata["scene"]
        ow, _ = w.reset(seed=3)
        oc, _ = c.reset(seed=3)
        np.testing.assert_allclose(ow.numpy(), oc, atol=1e-5)
        z = np.zeros((2, 8), np.float32)
        np.testing.assert_allclose(w.unwrapped.joint_targets(w.unwrapped._torch.as_tensor(z)).numpy(),
                                   np.broadcast_to(c.unwrapped.home_qpos, (2, 7)), atol=1e-6)
    finally:
        w.close(), c.close()
