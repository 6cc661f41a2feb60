"""Robot models and their kinematics in JAX.

    robot = kinematics.load_panda()
    T_world_link = robot.link_poses(q)      # (n_links, 4, 4)
    T_world_cam = robot.camera_pose(q)      # (4, 4), camera +z = optical axis
    J = robot.camera_jacobian(q)            # (6, 7): (v; omega) in the world frame

The pure single-configuration functions (for use inside jit/vmap/grad) are in `kinematics.fk` and
`kinematics.jacobians`; the methods of `Robot` add input checks, batching over leading axes and jit.
"""

from kinematics import fk, jacobians
from kinematics.api import check_q
from kinematics.model import PANDA_MJCF, PANDA_SPHERES, Robot, load_panda, load_robot

__all__ = ["PANDA_MJCF", "PANDA_SPHERES", "Robot", "check_q", "fk", "jacobians", "load_panda", "load_robot"]
