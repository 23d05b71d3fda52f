"""The PyBullet world: a Franka Panda on a table, boxes and bins, EEF-delta control, rendering, snapshots."""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from foresight_pl.errors import ConfigError

# imported lazily by `connect` so that `foresight data --help` works without the `sim` extra
TIME_STEP = 1.0 / 240.0  # physics step (s)
SUBSTEPS = 8  # physics steps per action: 30 Hz control
SOLVER_ITERATIONS = 50
FRICTION = 1.5  # lateral friction of objects and fingers (a cube held at 1.5 does not slip)
ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
EEF_LINK = 11  # panda_grasptarget: the point between the fingertips
ARM_FORCES = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # the Panda's joint torque limits (N m)
FINGER_FORCE = 30.0  # N per finger
FINGER_OPEN = 0.04  # m per finger (8 cm opening)
REST_Q = (0.0, -0.35, 0.0, -2.3, 0.0, 1.95, math.pi / 4)
JOINT_LO = (-2.9, -1.76, -2.9, -3.07, -2.9, -0.02, -2.9)
JOINT_HI = (2.9, 1.76, 2.9, -0.07, 2.9, 3.75, 2.9)
JOINT_RANGE = tuple(h - lo for lo, h in zip(JOINT_LO, JOINT_HI))
TABLE_HALF = (0.42, 0.55)  # table top half size (x, y) around TABLE_CENTRE; its top is z = 0
TABLE_CENTRE = (0.5, 0.0)
TABLE_HEIGHT = 0.6  # the floor is this far below the table top
WORKSPACE_LO = np.array((0.2, -0.45, 0.0))  # commanded EEF targets are clipped to this box
WORKSPACE_HI = np.array((0.85, 0.45, 0.5))
MAX_LAG = 0.03  # the commanded target never runs further than this ahead of the measured EEF
HOME = np.array((0.4, 0.0, 0.3))
STATE_DIM = 16  # 7 joint angles, 2 finger positions, EEF xyz, EEF quaternion (xyzw)

Vec3 = tuple[float, float, float]
# name -> (eye, target, fov in degrees, up vector) of the scene camera. The up vector must not be parallel
# to the view direction (eye -> target), or the view matrix is degenerate and every frame renders blank.
CAMERAS: dict[str, tuple[Vec3, Vec3, float, Vec3]] = {
    "front": ((0.9, 0.0, 0.7), (0.45, 0.0, 0.02), 44.0, (0, 0, 1)),  # facing the robot across the table
    "side": ((0.5, -1.0, 0.7), (0.5, 0.0, 0.02), 50.0, (0, 0, 1)),  # from the robot's right
    "top": ((0.5, 0.0, 1.3), (0.5, 0.0, 0.0), 50.0, (-1, 0, 0)),  # straight down, the robot's base at the top
}

TABLE_RGBA = (0.80, 0.70, 0.55, 1.0)
FLOOR_RGBA = (0.35, 0.36, 0.40, 1.0)


@dataclass(frozen=True)
class Box:
    """One movable box: half extents (m), colour, mass, initial pose (xyz of its centre, yaw)."""

    half: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    pos: tuple[float, float, float]
    yaw: float = 0.0
    mass: float = 0.1


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level prints on fd 1 (PyBullet prints its build time and argv[0] on import and connect)."""
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        with contextlib.suppress(OSError, AttributeError):  # flush C stdio while it points at /dev/null
            ctypes.CDLL(None).fflush(None)
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def _pb():
    try:
        with _quiet_stdout():
            # deferred: the optional extra foresight-pl[sim]
            import pybullet
            import pybullet_data
            from pybullet_utils import bullet_client
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ConfigError(
            f"simulated rollouts need PyBullet: pip install 'foresight-pl[sim]' (or foresight demo --data "
            f"synthetic); import failed: {err}"
        ) from None
    return pybullet, pybullet_data, bullet_client


LINK_RGBA = (0.93, 0.93, 0.95, 1.0)  # the Panda's white shells
DARK_RGBA = (0.22, 0.22, 0.25, 1.0)  # joints 7 and 8 and the fingers
_DARK_LINKS = (6, 7, 9, 10)


def low_poly_panda(data_dir: str, cache_dir: str) -> str:
    """A copy of pybullet_data's panda.urdf whose visuals are its collision meshes (3.5k instead of 100k
    triangles: the CPU renderer draws a 64 px frame about 10x faster); returns the file path."""
    src = os.path.join(data_dir, "franka_panda", "panda.urdf")
    meshes = os.path.join(data_dir, "franka_panda", "meshes")
    out = os.path.join(cache_dir, "panda_low_poly.urdf")
    if not os.path.isfile(out):
        text = Path(src).read_text()
        text = text.replace("package://meshes/visual/", "package://meshes/collision/")
        text = text.replace("package://meshes/", meshes + "/")
        tmp = f"{out}.{os.getpid()}.tmp"
        Path(tmp).write_text(text)
        os.replace(tmp, out)  # atomic: parallel workers may write it at the same time
    return out


def require_pybullet() -> None:
    """Raise ConfigError (with the install command) if PyBullet cannot be imported."""
    _pb()


class World:
    """One PyBullet physics client (DIRECT, CPU) holding the Panda, the table and the task's bodies."""

    def __init__(self, size: int = 64, camera: str = "front", orient: bool = False):
        pb, data, bc = _pb()
        self.pb = pb
        with _quiet_stdout():
            self.c = bc.BulletClient(connection_mode=pb.DIRECT)
        self.c.setAdditionalSearchPath(data.getDataPath())

        cache = os.path.join(tempfile.gettempdir(), f"foresight-sim-{os.getuid()}")
        os.makedirs(cache, exist_ok=True)
        self.urdf = low_poly_panda(data.getDataPath(), cache)
        self.size = size
        self.orient = orient  # 7-D delta pose actions (else orientation stays pointing down, yaw fixed)
        eye, target, fov, up = CAMERAS[camera]
        self.view = self.c.computeViewMatrix(eye, target, up)
        self.proj = self.c.computeProjectionMatrixFOV(fov, 1.0, 0.05, 4.0)
        self.bodies: list[int] = []

    # ------------------------------------------------------------------ building the scene
    def reset(self) -> None:
        """Empty world with the table, the floor and the Panda at its rest pose, fingers open."""
        c = self.c
        c.resetSimulation()
        c.setGravity(0, 0, -9.81)
        c.setPhysicsEngineParameter(
            fixedTimeStep=TIME_STEP, numSolverIterations=SOLVER_ITERATIONS, deterministicOverlappingPairs=1
        )
        floor = c.loadURDF("plane.urdf", (0, 0, -TABLE_HEIGHT))
        c.changeVisualShape(floor, -1, rgbaColor=FLOOR_RGBA)
        half = (TABLE_HALF[0], TABLE_HALF[1], TABLE_HEIGHT / 2)
        self.table = self._static_box(half, (*TABLE_CENTRE, -TABLE_HEIGHT / 2), TABLE_RGBA)
        self.robot = c.loadURDF(self.urdf, (0, 0, 0), useFixedBase=True)
        for link in range(-1, c.getNumJoints(self.robot)):
            c.changeVisualShape(self.robot, link, rgbaColor=DARK_RGBA if link in _DARK_LINKS else LINK_RGBA)
        for j, q in zip(ARM_JOINTS, REST_Q):
            c.resetJointState(self.robot, j, q)
        for j in FINGER_JOINTS:
            c.resetJointState(self.robot, j, FINGER_OPEN)
            c.changeDynamics(self.robot, j, lateralFriction=FRICTION)
        # the real hand couples its fingers mechanically; without this a grasped cube slides between them
        gear = c.createConstraint(
            self.robot, FINGER_JOINTS[0], self.robot, FINGER_JOINTS[1], self.pb.JOINT_GEAR, (1, 0, 0), (0, 0, 0),
            (0, 0, 0),
        )  # fmt: skip
        c.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50)
        self.bodies = []
        pos, _ = self.eef_pose()
        self.target = np.array(pos)
        self.target_yaw = 0.0
        self.down = c.getQuaternionFromEuler((math.pi, 0.0, 0.0))
        self.grip_cmd = -1.0
        self.finger_force = FINGER_FORCE  # lowered by the slip perturbation
        self._command()

    def _static_box(self, half, pos, rgba, collide: bool = True) -> int:
        c = self.c
        col = c.createCollisionShape(self.pb.GEOM_BOX, halfExtents=half) if collide else -1
        vis = c.createVisualShape(self.pb.GEOM_BOX, halfExtents=half, rgbaColor=rgba)
        return c.createMultiBody(0, col, vis, basePosition=pos)

    def add_pad(self, xy: tuple[float, float], half: float, rgba) -> int:
        """A flat coloured square on the table (visual only: nothing collides with it)."""
        return self._static_box((half, half, 0.0008), (xy[0], xy[1], 0.0008), rgba, collide=False)

    def add_box(self, box: Box) -> int:
        """A movable box; returns its body id (also appended to `bodies`)."""
        c = self.c
        col = c.createCollisionShape(self.pb.GEOM_BOX, halfExtents=box.half)
        vis = c.createVisualShape(self.pb.GEOM_BOX, halfExtents=box.half, rgbaColor=box.rgba)
        orn = c.getQuaternionFromEuler((0, 0, box.yaw))
        b = c.createMultiBody(box.mass, col, vis, basePosition=box.pos, baseOrientation=orn)
        c.changeDynamics(b, -1, lateralFriction=FRICTION, spinningFriction=0.001, rollingFriction=0.0001)
        self.bodies.append(b)
        return b

    def add_bin(self, xy: tuple[float, float], inner: float, wall_h: float, rgba) -> int:
        """An open square bin (floor + four walls, static) with inner half size `inner`."""
        c, t = self.c, 0.005
        halves = [(inner + t, inner + t, t / 2)]
        offs = [(0, 0, t / 2)]
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            halves.append((t, inner + t, wall_h / 2) if sx else (inner + t, t, wall_h / 2))
            offs.append((sx * (inner + t / 2), sy * (inner + t / 2), wall_h / 2))
        n = len(halves)
        col = c.createCollisionShapeArray([self.pb.GEOM_BOX] * n, halfExtents=halves, collisionFramePositions=offs)
        vis = c.createVisualShapeArray(
            [self.pb.GEOM_BOX] * n, halfExtents=halves, visualFramePositions=offs, rgbaColors=[rgba] * n
        )
        b = c.createMultiBody(0, col, vis, basePosition=(xy[0], xy[1], 0.0))
        c.changeDynamics(b, -1, lateralFriction=0.8)
        return b

    # ------------------------------------------------------------------ state
    def eef_pose(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """Measured EEF (grasp target) position and orientation quaternion (xyzw)."""
        s = self.c.getLinkState(self.robot, EEF_LINK, computeForwardKinematics=1)
        return s[4], s[5]

    def eef_yaw(self) -> float:
        """Yaw of the measured EEF about the vertical axis (rad)."""
        _, orn = self.eef_pose()
        m = self.c.getMatrixFromQuaternion(orn)
        return math.atan2(m[3], m[0])

    def proprio(self) -> np.ndarray:
        """Proprioceptive state: 7 joint angles, 2 finger positions, EEF xyz, EEF quaternion -> float32 (16,)."""
        joints = self.c.getJointStates(self.robot, (*ARM_JOINTS, *FINGER_JOINTS))
        pos, orn = self.eef_pose()
        return np.array([s[0] for s in joints] + list(pos) + list(orn), np.float32)

    def body_pose(self, b: int) -> tuple[np.ndarray, tuple[float, float, float, float]]:
        """Position (3,) and quaternion of a body."""
        pos, orn = self.c.getBasePositionAndOrientation(b)
        return np.array(pos), orn

    def tilt(self, b: int) -> float:
        """Angle (rad) between the body's z axis and the vertical."""
        m = self.c.getMatrixFromQuaternion(self.c.getBasePositionAndOrientation(b)[1])
        return math.acos(max(-1.0, min(1.0, m[8])))

    def speed(self, b: int) -> float:
        """Linear speed (m/s) of a body."""
        v, _ = self.c.getBaseVelocity(b)
        return math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)

    def held(self) -> int | None:
        """The body both fingers touch (the grasped object), else None."""
        left = {pt[2] for pt in self.c.getContactPoints(bodyA=self.robot, linkIndexA=FINGER_JOINTS[0])}
        right = {pt[2] for pt in self.c.getContactPoints(bodyA=self.robot, linkIndexA=FINGER_JOINTS[1])}
        both = [b for b in self.bodies if b in left and b in right]
        return both[0] if both else None

    def touching(self, a: int, b: int) -> bool:
        """Whether bodies a and b are in contact."""
        return len(self.c.getContactPoints(bodyA=a, bodyB=b)) > 0

    # ------------------------------------------------------------------ acting
    def _command(self) -> None:
        c = self.c
        orn = self.down
        if self.orient:
            orn = c.getQuaternionFromEuler((math.pi, 0.0, -self.target_yaw))
        q = c.calculateInverseKinematics(
            self.robot, EEF_LINK, self.target.tolist(), orn, JOINT_LO, JOINT_HI, JOINT_RANGE, REST_Q,
            maxNumIterations=20,
        )  # fmt: skip
        c.setJointMotorControlArray(
            self.robot, ARM_JOINTS, self.pb.POSITION_CONTROL, targetPositions=q[:7], forces=ARM_FORCES,
            positionGains=[0.3] * 7,
        )  # fmt: skip
        width = 0.0 if self.grip_cmd > 0 else FINGER_OPEN
        c.setJointMotorControlArray(
            self.robot, FINGER_JOINTS, self.pb.POSITION_CONTROL, targetPositions=[width, width],
            forces=[self.finger_force] * 2,
        )  # fmt: skip

    def act(self, action: np.ndarray) -> None:
        """Execute one action: (dx, dy, dz, grip) or (dx, dy, dz, droll, dpitch, dyaw, grip); grip > 0 closes.

        The delta moves the commanded EEF target (clipped to the workspace, and held within MAX_LAG of the
        measured EEF so a blocked arm does not wind up); roll and pitch deltas are ignored (the gripper
        points down).
        """
        a = np.asarray(action, np.float64)
        pos = np.array(self.eef_pose()[0])
        tgt = np.clip(self.target + a[:3], WORKSPACE_LO, WORKSPACE_HI)
        lag = tgt - pos
        n = float(np.linalg.norm(lag))
        if n > MAX_LAG:
            tgt = pos + lag * (MAX_LAG / n)
        self.target = tgt
        if self.orient and a.shape[0] == 7:
            self.target_yaw = float(np.clip(self.target_yaw + a[5], -math.pi / 2, math.pi / 2))
        self.grip_cmd = float(a[-1])
        self._command()
        for _ in range(SUBSTEPS):
            self.c.stepSimulation()

    def settle(self, steps: int) -> None:
        """Run the physics with the last commands for `steps` physics steps."""
        for _ in range(steps):
            self.c.stepSimulation()

    # ------------------------------------------------------------------ observing
    def render(self, wrist: bool = False) -> np.ndarray:
        """The scene (or wrist) camera image: uint8 (size, size, 3), ER_TINY_RENDERER (CPU)."""
        view, proj = self.view, self.proj
        if wrist:
            pos, orn = self.eef_pose()
            m = np.array(self.c.getMatrixFromQuaternion(orn)).reshape(3, 3)
            # a camera on the hand, beside the fingers, looking down past the fingertips
            eye = np.array(pos) - 0.1 * m[:, 2] + 0.08 * m[:, 0]
            view = self.c.computeViewMatrix(eye.tolist(), (np.array(pos) + 0.15 * m[:, 2]).tolist(), m[:, 0].tolist())
            proj = self.c.computeProjectionMatrixFOV(80.0, 1.0, 0.01, 2.0)
        img = self.c.getCameraImage(
            self.size, self.size, view, proj, renderer=self.pb.ER_TINY_RENDERER, flags=self.pb.ER_NO_SEGMENTATION_MASK
        )[2]
        return np.asarray(img, np.uint8).reshape(self.size, self.size, 4)[:, :, :3].copy()

    # ------------------------------------------------------------------ snapshots
    def save(self) -> tuple[int, np.ndarray, float, float]:
        """Snapshot of the physics and of the controller's commanded target."""
        return self.c.saveState(), self.target.copy(), self.target_yaw, self.grip_cmd

    def restore(self, snap: tuple[int, np.ndarray, float, float]) -> None:
        """Go back to a snapshot taken by `save` (in this world)."""
        self.c.restoreState(snap[0])
        self.target, self.target_yaw, self.grip_cmd = snap[1].copy(), snap[2], snap[3]
        self._command()

    def drop_snapshots(self, snaps) -> None:
        """Free the memory of snapshots."""
        for s in snaps:
            self.c.removeState(s[0])

    def close(self) -> None:
        """Disconnect the physics client."""
        self.c.disconnect()
