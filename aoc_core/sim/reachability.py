"""Which camera poses an arm with a camera on its end effector can reach (PyBullet).

:class:`Arm` loads any URDF (a path, or one of ``pybullet_data``'s); :func:`Panda` is the default,
a Franka Panda (``pybullet_data/franka_panda/panda.urdf``). The robot stands on the table top
(``z = 0``) at ``base_xyz`` facing the object; the camera is fixed to the end-effector link (the
Panda's flange, ``panda_link8``) at ``camera_xyz`` and ``camera_rpy_deg`` (its +z = the optical
axis, OpenCV axes). A pose is
reachable when inverse kinematics (several restarts) finds joints within their limits whose
forward kinematics put the camera within ``pos_tol_m`` and ``rot_tol_deg`` of the pose, with no
collision of the arm with itself, the table or the object's bounding box. The view a camera gets
from a viewpoint does not depend on its roll about the optical axis, except for an in-plane
rotation of the image (which the codebooks and classifiers are trained with), so
:meth:`Panda.reach_any_roll` also tries the pose turned about that axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

PANDA_URDF, PANDA_FLANGE = "franka_panda/panda.urdf", "panda_link8"
PANDA_HOME = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8)  # joints 1-7, rad; the fingers at 0.02 m


def resolve_urdf(path: str):
    """The URDF file of ``path``: as given (absolute, or from the current folder), else in pybullet_data."""
    from pathlib import Path

    import pybullet_data

    for candidate in (Path(path).expanduser(), Path(pybullet_data.getDataPath()) / path):
        if candidate.is_file():
            return candidate.resolve()
    raise FileNotFoundError(f"active.robot.urdf: no URDF file {path} (nor in pybullet_data)")


@dataclass
class Reach:
    ok: bool
    q: np.ndarray  # (7,) joint angles, rad
    pos_err_m: float
    rot_err_deg: float
    reason: str  # "ok", "ik", "limits", "self-collision", "table", "object"


class Arm:
    """A fixed-base arm of a URDF: ``ee_link`` carries the camera; ``home`` (rad, one per movable
    joint) is the first IK start and the pose of joints IK does not move (default: the Panda's for
    the Panda, else zeros within the limits). IK moves the revolute joints, which come first."""

    def __init__(
        self,
        urdf: str = PANDA_URDF,
        ee_link: str = PANDA_FLANGE,
        home=None,
        base_xyz=(-0.6, 0.0, 0.0),
        base_yaw_deg: float = 0.0,
        camera_xyz=(0.0, -0.06, 0.03),
        camera_rpy_deg=(0.0, 0.0, 0.0),
        object_box: tuple | None = None,
        pos_tol_m: float = 0.01,
        rot_tol_deg: float = 3.0,
        restarts: int = 4,
        seed: int = 0,
    ):
        import pybullet as p
        import pybullet_data

        self.p = p
        self.cid = p.connect(p.DIRECT)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.cid)
        orn = p.getQuaternionFromEuler([0, 0, np.radians(base_yaw_deg)])
        path = str(resolve_urdf(urdf))
        try:
            self.robot = p.loadURDF(path, list(base_xyz), orn, useFixedBase=True, physicsClientId=self.cid)
        except p.error as e:
            p.disconnect(physicsClientId=self.cid)
            raise ValueError(f"active.robot.urdf: PyBullet cannot load {path} ({e})") from e
        info = [
            p.getJointInfo(self.robot, j, physicsClientId=self.cid)
            for j in range(p.getNumJoints(self.robot, physicsClientId=self.cid))
        ]
        links = {i[12].decode(): j for j, i in enumerate(info)}  # link j is the child of joint j
        if ee_link not in links:
            p.disconnect(physicsClientId=self.cid)
            raise ValueError(f"active.robot.ee_link: {ee_link!r} is not a link of {path}; its links: {sorted(links)}")
        self.ee = links[ee_link]
        self.movable = [j for j, i in enumerate(info) if i[2] != p.JOINT_FIXED]
        kinds = [info[j][2] for j in self.movable]
        self.n = kinds.index(p.JOINT_PRISMATIC) if p.JOINT_PRISMATIC in kinds else len(kinds)  # the arm's joints
        if not self.n or any(k != p.JOINT_REVOLUTE for k in kinds[: self.n]):
            p.disconnect(physicsClientId=self.cid)
            raise ValueError(f"{path}: the arm's revolute joints must come first among its movable joints")
        self.lower = np.array([info[j][8] for j in self.movable])
        self.upper = np.array([info[j][9] for j in self.movable])
        table = p.createCollisionShape(p.GEOM_BOX, halfExtents=[2, 2, 0.01], physicsClientId=self.cid)
        self.table = p.createMultiBody(0, table, basePosition=[0, 0, -0.011], physicsClientId=self.cid)
        self.object = None
        if object_box is not None:  # (centre (3,), half extents (3,)) of the object, world
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(object_box[1]), physicsClientId=self.cid)
            self.object = p.createMultiBody(0, shape, basePosition=list(object_box[0]), physicsClientId=self.cid)
        R = Rotation.from_euler("xyz", camera_rpy_deg, degrees=True).as_matrix()
        self.T_flange_cam = np.eye(4)
        self.T_flange_cam[:3, :3], self.T_flange_cam[:3, 3] = R, camera_xyz
        self.pos_tol, self.rot_tol, self.restarts = pos_tol_m, rot_tol_deg, restarts
        self.rng = np.random.default_rng(seed)
        if home is None and urdf == PANDA_URDF:
            home = [*PANDA_HOME, *[0.02] * (len(self.movable) - 7)]
        self.home = np.clip(
            np.zeros(len(self.movable)) if home is None else np.asarray(home, float), self.lower, self.upper
        )
        if len(self.home) != len(self.movable):
            raise ValueError(f"active.robot.home: {len(self.movable)} joint angles for {path}, got {len(self.home)}")
        links = list(range(-1, p.getNumJoints(self.robot, physicsClientId=self.cid)))
        self._set(self.home)
        touching_at_home = {(a, b) for a in links for b in links if a < b and self._touch(self.robot, self.robot, a, b)}
        # pairs that touch in the home pose are neighbours by construction (e.g. the hand and its fingers)
        self.pairs = [(a, b) for a in links for b in links if b > a + 1 and (a, b) not in touching_at_home]

    def _set(self, q) -> None:
        for j, v in zip(self.movable, q):
            self.p.resetJointState(self.robot, j, float(v), physicsClientId=self.cid)

    def _touch(self, A, B, la=-1, lb=-1, margin: float = 0.0) -> bool:
        kw = {"linkIndexA": la, "linkIndexB": lb} if A == B or la != -1 or lb != -1 else {}
        return bool(self.p.getClosestPoints(A, B, margin, physicsClientId=self.cid, **kw))

    def camera_pose(self, q) -> np.ndarray:
        """World pose ``(4, 4)`` of the camera for the arm's joint angles ``q``."""
        self._set(np.concatenate([q, self.home[self.n :]]))
        s = self.p.getLinkState(self.robot, self.ee, computeForwardKinematics=True, physicsClientId=self.cid)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(s[5]).as_matrix()  # the URDF link frame
        T[:3, 3] = s[4]
        return T @ self.T_flange_cam

    def reach(self, R_w2c: np.ndarray, t_w2c: np.ndarray) -> Reach:
        """Can the camera be put at the world-to-camera pose ``R_w2c, t_w2c``?"""
        T_wc = np.eye(4)
        T_wc[:3, :3], T_wc[:3, 3] = R_w2c.T, -R_w2c.T @ t_w2c
        T_wf = T_wc @ np.linalg.inv(self.T_flange_cam)
        target_pos, target_orn = T_wf[:3, 3].tolist(), Rotation.from_matrix(T_wf[:3, :3]).as_quat().tolist()
        best = None
        for attempt in range(self.restarts):
            rest = self.home if attempt == 0 else self.rng.uniform(self.lower, self.upper)
            self._set(rest)
            q = np.array(
                self.p.calculateInverseKinematics(
                    self.robot,
                    self.ee,
                    target_pos,
                    target_orn,
                    lowerLimits=self.lower.tolist(),
                    upperLimits=self.upper.tolist(),
                    jointRanges=(self.upper - self.lower).tolist(),
                    restPoses=rest.tolist(),
                    maxNumIterations=200,
                    residualThreshold=1e-5,
                    physicsClientId=self.cid,
                )
            )[: self.n]
            r = self._check(q, T_wc)
            if r.ok:
                return r
            if best is None or (r.pos_err_m, r.rot_err_deg) < (best.pos_err_m, best.rot_err_deg):
                best = r
        return best

    def reach_any_roll(self, R_w2c: np.ndarray, t_w2c: np.ndarray, rolls: int = 1):
        """The pose, or the pose turned about its optical axis in ``360 / rolls`` degree steps (the
        smallest turns first: 0, +step, -step, +2 step, ...), whichever the robot reaches first.
        Returns ``(Reach, R_w2c, t_w2c, roll_deg)`` of that pose, else of the unturned one."""
        steps = [0] + [s for k in range(1, rolls // 2 + 1) for s in (k, -k)][: max(rolls, 1) - 1]
        first = None
        for k in steps:
            roll = 360.0 * k / rolls
            Rz = Rotation.from_euler("z", roll, degrees=True).as_matrix()
            R, t = Rz @ R_w2c, Rz @ t_w2c  # the same camera centre and optical axis
            r = self.reach(R, t)
            if r.ok:
                return r, R, t, roll
            first = first or (r, R, t, roll)
        return first

    def _check(self, q, T_wc) -> Reach:
        T = self.camera_pose(q)
        pos = float(np.linalg.norm(T[:3, 3] - T_wc[:3, 3]))
        rot = float(np.degrees(Rotation.from_matrix(T[:3, :3].T @ T_wc[:3, :3]).magnitude()))
        if pos > self.pos_tol or rot > self.rot_tol:
            return Reach(False, q, pos, rot, "ik")
        if (q < self.lower[: self.n] - 1e-6).any() or (q > self.upper[: self.n] + 1e-6).any():
            return Reach(False, q, pos, rot, "limits")
        self.p.performCollisionDetection(physicsClientId=self.cid)
        if any(self._touch(self.robot, self.robot, a, b) for a, b in self.pairs):
            return Reach(False, q, pos, rot, "self-collision")
        links = range(1, self.p.getNumJoints(self.robot, physicsClientId=self.cid))  # link0 stands on the table
        if any(
            self.p.getClosestPoints(self.robot, self.table, 0.0, linkIndexA=l, physicsClientId=self.cid) for l in links
        ):
            return Reach(False, q, pos, rot, "table")
        if self.object is not None and self.p.getClosestPoints(self.robot, self.object, 0.0, physicsClientId=self.cid):
            return Reach(False, q, pos, rot, "object")
        return Reach(True, q, pos, rot, "ok")

    def close(self) -> None:
        self.p.disconnect(physicsClientId=self.cid)


def Panda(**options) -> Arm:
    """The Franka Panda of pybullet_data, the camera on its flange."""
    return Arm(PANDA_URDF, PANDA_FLANGE, None, **options)
