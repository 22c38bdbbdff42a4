"""Stage ``reachability``: which candidate camera poses the robot can reach, per object.

Candidates are camera poses on circles of constant elevation around the object's centre
(``active.candidates``), plus every pose of the recorded ``test_active`` scenes. With
``active.robot.kind=panda`` a Franka Panda in PyBullet decides (IK within joint limits, pose
error under tolerance, no collision with itself, the table or the object's box), trying each
candidate also turned about its optical axis (``active.robot.rolls`` angles; the view is the same
but for an in-plane rotation); with ``kind=workspace`` elevation and azimuth limits do. Writes
``<object>/reach.zarr`` (``R_w2c``, ``t_w2c`` of the pose reached, ``roll_deg``,
``elevation_deg``, ``azimuth_deg``, ``reachable``, ``q``) and
``recorded.zarr`` (``scene``, ``im_id``, ``reachable``, ``q`` of the recorded poses), and
``reach.png`` (reachable candidates over elevation x azimuth).
"""

import numpy as np
from tqdm import tqdm

from aoc_core.active import nbv
from aoc_core.data import artifacts, bop, report, store
from aoc_core.sim import reachability

NAME = "reachability"
VERSION = 1
PARAMS = ["active.candidates", "active.robot", "seed"]
OUTPUTS = ["*/reach.zarr", "recorded.zarr", "reach.png"]  # what the runner checks before it publishes


def key_material(params: dict) -> dict:
    """A user's arm is keyed by the content of its URDF file, not by where it lies."""
    robot = params["active"]["robot"]
    if robot.get("kind") != "urdf":
        return params
    path = reachability.resolve_urdf(robot["urdf"])
    return params | {"urdf_file": store.file_digest(path)}


def object_box(cleanup_dir, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half extents of the object standing upright at the world origin."""
    extent = np.array(artifacts.meshes(cleanup_dir)[name]["extent_m"])
    return np.array([0.0, 0.0, extent[2] / 2]), extent / 2


def checker(robot, box, seed: int, rolls: int = 1):
    """A function candidates -> (list of Reach, the candidates as reached: turned about their
    optical axis by up to ``rolls`` angles, and the roll of each in degrees), and a function
    releasing the robot model. ``box``: (centre, half extents) of the object in the world."""
    if robot.kind in ("panda", "urdf"):
        arm = (robot.urdf, robot.ee_link, robot.get("home")) if robot.kind == "urdf" else ()
        panda = reachability.Arm(
            *arm,
            base_xyz=tuple(robot.base_xyz),
            base_yaw_deg=robot.base_yaw_deg,
            camera_xyz=tuple(robot.camera_xyz),
            camera_rpy_deg=tuple(robot.camera_rpy_deg),
            object_box=box,
            pos_tol_m=robot.pos_tol_m,
            rot_tol_deg=robot.rot_tol_deg,
            restarts=robot.restarts,
            seed=seed,
        )

        def check(c):
            res = [panda.reach_any_roll(R, t, rolls) for R, t in zip(c.R_w2c, c.t_w2c)]
            turned = nbv.Candidates(
                np.stack([r[1] for r in res]), np.stack([r[2] for r in res]), c.elevation_deg, c.azimuth_deg
            )
            return [r[0] for r in res], turned, np.array([r[3] for r in res])

        return check, panda.close

    def check(c):  # "workspace" (the schema allows no other kind)
        ok = nbv.geometric_workspace(c, tuple(robot.elevation_deg), tuple(robot.azimuth_deg))
        return (
            [reachability.Reach(bool(o), np.zeros(7), 0.0, 0.0, "ok" if o else "workspace") for o in ok],
            c,
            np.zeros(len(c)),
        )

    return check, lambda: None


def run(ctx) -> dict:
    c, robot = ctx.cfg.active.candidates, ctx.cfg.active.robot
    listing = artifacts.objects(ctx.inputs["cleanup"])
    summary = {}
    for obj in listing:
        centre, half = object_box(ctx.inputs["cleanup"], obj["name"])
        check, close = checker(robot, (centre, half), ctx.cfg.seed, robot.rolls)
        res, cand, roll = check(nbv.sphere_candidates(centre, c.radius_m, list(c.elevations_deg), c.azimuths))
        close()
        g = artifacts.reach(ctx.out, obj["name"], "w")
        for key, value in {
            "R_w2c": cand.R_w2c,
            "t_w2c": cand.t_w2c,
            "roll_deg": roll,
            "elevation_deg": cand.elevation_deg,
            "azimuth_deg": cand.azimuth_deg,
            "reachable": np.array([r.ok for r in res]),
            "q": np.stack([r.q for r in res]),
        }.items():
            g.create_array(key, data=value)
        reasons = {}
        for r in res:
            reasons[r.reason] = reasons.get(r.reason, 0) + 1
        summary[obj["name"]] = {
            "candidates": len(cand),
            "reachable": int(sum(r.ok for r in res)),
            "reachable_unturned": int(sum(r.ok for r, t in zip(res, roll) if t == 0)),
            "reasons": reasons,
        }
    summary["recorded"] = recorded(ctx, listing, robot)
    reach = {}
    for o in listing:
        g = artifacts.reach(ctx.out, o["name"])
        reach[o["name"]] = (g["reachable"][:], g["elevation_deg"][:], g["azimuth_deg"][:])
    report.reach_figure(reach, ctx.out / "reach.png")
    return summary


def recorded(ctx, listing, robot) -> dict:
    """Reachability of every pose of the recorded active-vision scenes (placed objects, world frame)."""
    root = artifacts.bop_root(ctx.inputs["record"])
    scenes = artifacts.recorded_scenes(ctx.inputs["record"])
    rows = {"scene": [], "im_id": [], "reachable": [], "q": []}
    bar = tqdm(total=sum(len(s["images"]) for s in scenes.values()), desc="reach (recorded)", disable=not ctx.progress)
    for sid, info in scenes.items():
        sc = bop.BopScene(bop.scene_folder(root, "test_active", sid))
        _, half = object_box(ctx.inputs["cleanup"], info["object"])
        centre = sc.frame(sc.im_ids[0]).object_position()  # from the first frame's poses
        check, close = checker(robot, (centre, half), ctx.cfg.seed)
        poses = nbv.Candidates.from_scene(sc)
        if robot.kind == "workspace":  # elevation/azimuth of the recorded poses about the object
            d = poses.centres - centre
            poses.elevation_deg = np.degrees(np.arctan2(d[:, 2], np.linalg.norm(d[:, :2], axis=1)))
            poses.azimuth_deg = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360.0
        res = check(poses)[0]  # as recorded: no turn about the optical axis
        close()
        rows["scene"] += [int(sid)] * len(res)
        rows["im_id"] += list(sc.im_ids)
        rows["reachable"] += [r.ok for r in res]
        rows["q"] += [r.q for r in res]
        bar.update(len(res))
    bar.close()
    g = artifacts.recorded_reach(ctx.out, "w")
    for key, value in rows.items():
        g.create_array(key, data=np.asarray(value))
    return {"poses": len(rows["scene"]), "reachable": int(np.sum(rows["reachable"]))}
