"""Every task's fixed camera shows the gripper from the home pose to the goal, the object, the goal
and, at success, the evidence; frames change when the arm moves (issue 12).

One report per task (``franka_pref_envs.bench.camera_report``: 50 seeded resets, the scripted
expert for a whole episode, 40 random actions from the same resets), shared by the tests of that
task. The gripper centre is projected through the camera model (``Camera.project``: pose, fovy,
image size); ``test_camera_model_matches_mujoco`` checks that model against what MuJoCo draws.
"""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import franka_pref_envs  # noqa: F401  (registers the ids)
from franka_pref_envs import bench
from franka_pref_envs.tasks import TASK_IDS

RESETS = 50
SEED = 0
GRIPPER_MARGIN = 8  # px between the gripper centre's projection and the image border
APPROACH_MAD = 3.0  # of 255: reset frame vs the last frame of the approach, every env
RANDOM_MAD = 1.0  # of 255: reset frame vs after 40 random actions, mean over envs
OBJECT_PX, GOAL_PX = 40, 300  # pixels at reset, every env
EVIDENCE_VISIBLE = 0.5  # share of the evidence pixels the arm leaves visible at success
EVIDENCE_PX = 15  # evidence pixels (without the arm) at success


@pytest.fixture(scope="module", params=TASK_IDS)
def report(request):
    return bench.camera_report(request.param, num_envs=RESETS, seed=SEED)


def test_gripper_projects_inside_the_image(report):
    # the expert must solve (nearly) every reset, or its trajectory would not reach the goal
    assert report["expert_success"] >= 0.9, report
    assert report["home_margin"] >= GRIPPER_MARGIN, report
    assert report["min_margin"] >= GRIPPER_MARGIN, report


def test_object_and_goal_inside_the_frame_and_large_enough(report):
    assert report["object_goal_margin"] >= 0, report
    assert report["object_px"][0] >= OBJECT_PX, report
    assert report["goal_px"][0] >= GOAL_PX, report


def test_arm_leaves_the_evidence_visible_at_success(report):
    assert report["evidence_visible"][0] is not None, "no success frame was looked at"
    assert report["evidence_visible"][0] >= EVIDENCE_VISIBLE, report
    assert report["evidence_px"][0] >= EVIDENCE_PX, report


def test_frame_changes_along_the_approach(report):
    assert report["approach_mad"][0] >= APPROACH_MAD, report


def test_random_actions_change_the_frame(report):
    assert report["random_mad"][1] >= RANDOM_MAD, report
    assert report["random_mad"][0] > 0.25 * RANDOM_MAD, report


@pytest.mark.parametrize("task_id", ["FrankaSoccer-v0", "FrankaSweepInto-v0", "FrankaOpenDrawer-v0"])
def test_camera_model_matches_mujoco(task_id):
    """The camera MuJoCo renders is the one ``Camera.project`` models: same pose and fovy, and the
    pixels MuJoCo draws for the task's object lie where the model projects it."""
    env = gym.make_vec(task_id, num_envs=8, render_mode="rgb_array")
    env.reset(seed=SEED)
    venv = env.unwrapped
    m, cam, W, H = venv.model, venv.task.camera, venv.width, venv.height
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "task_cam")
    d0 = venv._datas[0]
    right, up, fwd = cam.axes()
    np.testing.assert_allclose(d0.cam_xpos[cid], cam.pos, atol=1e-4)
    np.testing.assert_allclose(d0.cam_xmat[cid].reshape(3, 3), np.stack([right, up, -fwd], 1), atol=1e-4)
    assert m.cam_fovy[cid] == pytest.approx(cam.fovy)
    obj = venv.task.view_geoms(m)["object"]
    seg = bench.SegmentationCamera(m, W, H)
    rows, cols = np.mgrid[0:H, 0:W]
    try:
        for d in venv._datas:
            mask = np.isin(seg(d), obj)
            assert mask.sum() > 20
            # every object pixel lies inside the projected bounding box of the object
            col, row, depth = cam.project(bench.geom_corners(m, d, obj), W, H)
            assert (depth > 0).all()
            assert cols[mask].min() >= np.floor(col.min()) - 1 and cols[mask].max() <= np.ceil(col.max()) + 1
            assert rows[mask].min() >= np.floor(row.min()) - 1 and rows[mask].max() <= np.ceil(row.max()) + 1
            # for a ball or a cube (a convex body seen whole), its centre projects onto its pixels,
            # near their centroid (an error in the pose, fovy or image axes would move it away)
            if task_id != "FrankaOpenDrawer-v0":
                c, r, _ = cam.project(d.geom_xpos[obj[0]], W, H)
                assert mask[int(r), int(c)]
                assert abs(cols[mask].mean() + 0.5 - c) < 1.5 and abs(rows[mask].mean() + 0.5 - r) < 1.5
        # the gripper centre at home: the fingers are drawn around its projection
        robot = np.flatnonzero(m.body_rootid[m.geom_bodyid] == m.body("panda_base").id)
        c, r, _ = cam.project(venv.state().ee[0], W, H)
        near = seg(d0)[max(0, int(r) - 6) : int(r) + 7, max(0, int(c) - 6) : int(c) + 7]
        assert np.isin(near, robot).any()
    finally:
        seg.close()
        env.close()


def test_projection_and_margin():
    """``Camera.project``: the look-at point lands in the image centre, a point to the right of it
    (seen from the camera) right of the centre, a point above it higher up; points behind the camera
    get a margin of -inf."""
    from franka_pref_envs.tasks.base import Camera

    cam = Camera((1.0, 0.0, 0.5), (0.0, 0.0, 0.5), 60.0)
    right, up, fwd = cam.axes()
    np.testing.assert_allclose(fwd, [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(right, [0, 1, 0], atol=1e-12)  # looking along -x, +y is to the right
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-12)
    col, row, depth = cam.project(np.array([[0.0, 0.0, 0.5], [0.0, 0.1, 0.5], [0.0, 0.0, 0.6]]), 64, 48)
    np.testing.assert_allclose([col[0], row[0], depth[0]], [32, 24, 1.0])
    f = 24 / np.tan(np.deg2rad(30))
    np.testing.assert_allclose([col[1], row[2]], [32 + 0.1 * f, 24 - 0.1 * f])
    assert cam.margin(np.array([0.0, 0.0, 0.5]), 64, 48) == pytest.approx(24)
    assert cam.margin(np.array([2.0, 0.0, 0.5]), 64, 48) == -np.inf
