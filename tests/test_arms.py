"""Your own arm: ``active.robot.kind=urdf`` with a second arm that pybullet_data ships (KUKA iiwa).
Its reachable set differs from the Panda's, and every pose it reaches passes the same pose-error
and collision checks again."""

import numpy as np
import pytest

from aoc_core.data import artifacts
from aoc_core.sim import reachability

IIWA = ("active.robot.kind=urdf", "active.robot.urdf=kuka_iiwa/model.urdf", "active.robot.ee_link=lbr_iiwa_link_7")


def test_a_second_arm_reaches_its_own_set_and_each_pose_passes_the_checks(shared):
    from stages.reachability import object_box

    panda = {o.stage: o for o in shared("reachability")}["reachability"]
    outs = {o.stage: o for o in shared("reachability", *IIWA, "active.robot.camera_xyz=[0,0,0.05]")}
    iiwa = outs["reachability"]
    assert iiwa.path != panda.path  # its own artifact
    differ = 0
    for name in ("strawberry", "blueberry"):
        a, b = artifacts.reach(panda.path, name), artifacts.reach(iiwa.path, name)
        ok_a, ok_b = a["reachable"][:], b["reachable"][:]
        assert ok_b.any() and not ok_b.all()
        differ += int((ok_a != ok_b).sum())
        box = object_box(outs["cleanup"].path, name)
        arm = reachability.Arm("kuka_iiwa/model.urdf", "lbr_iiwa_link_7", None, camera_xyz=(0, 0, 0.05), object_box=box)
        R, t, q = b["R_w2c"][:], b["t_w2c"][:], b["q"][:]
        for i in np.flatnonzero(ok_b):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R[i].T, -R[i].T @ t[i]
            again = arm._check(q[i], T)
            assert again.ok and again.pos_err_m <= 0.01 and again.rot_err_deg <= 3.0, (name, i, again.reason)
        arm.close()
    assert differ > 0  # the arms reach different poses


def test_a_link_the_urdf_lacks_is_named_with_the_links_it_has():
    with pytest.raises(
        ValueError, match=r"ee_link: 'hand' is not a link of .*model.urdf; its links: \['lbr_iiwa_link_1'"
    ):
        reachability.Arm("kuka_iiwa/model.urdf", "hand")
    with pytest.raises(FileNotFoundError, match="no URDF file /nowhere/arm.urdf"):
        reachability.Arm("/nowhere/arm.urdf", "hand")
