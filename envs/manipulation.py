"""CDL's causal manipulation setting rebuilt on robosuite 1.5.2: reach / pick / stack.

Scene: a 0.8 x 1.2 m table (top at z = 0.8, centre at the world origin), a Panda arm under
robosuite's OSC_POSITION controller at 10 Hz (50 physics substeps of 2 ms per agent step; the
controller runs every `controller_period` = 5 substeps, i.e. 100 Hz, torques held in between —
`controller_period=1` is robosuite's own 500 Hz and ~3x slower), and six bodies whose positions
form the state:
  movable    4 cm cube with a free joint (density 1000): the only object the arm can move;
  unmovable  4 cm jointless (welded) box; solid, so it can stop the arm and the cube (stack target);
  random     4 cm jointless box moved kinematically each agent step by N(0, 2 mm) xy + N(0, 1 deg) yaw
             noise from the env RNG; visual only (no contacts), so nothing else depends on it;
  marker0-2  visual discs placed at reset and then static: the spurious variables. `ood_scale`
             multiplies their world positions (x, y, z) for the out-of-distribution env.

State (23 scalars, obs order): eef x/y/z, gripper finger q0/q1, then x/y/z of movable, unmovable,
random, marker0, marker1, marker2 (world frame, metres, not normalised). `goal_in_obs=True` appends
the task goal (3 more static variables) for agents whose reward model must see it.
Action Box(-1, 1, (4,)): end-effector displacement x 0.05 m (the commanded target is clipped to
WORKSPACE_LOW/HIGH) and the gripper command (+1 closes, -1 opens).

Everything random is drawn from the env RNG (`self.np_random`): object/marker/goal placement, the
robot's initial joint noise (robosuite's `rng` is pointed at it) and the random block's walk.
robosuite's placement samplers are not used.

`true_graph` (see `build_true_graph`) follows the contacts as built: eef, gripper and cube form one
contact cluster that also depends on the (solid) unmovable block and on the action; the unmovable
block, the random block and the markers depend only on themselves.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any

# isort: off
from envs import rendering  # noqa: F401  (selects the GL backend; must precede mujoco)
from envs import robosuite_quiet  # noqa: F401  (filters robosuite's start-up log; must precede it)
# isort: on
import gymnasium as gym
import numpy as np
import robosuite  # noqa: F401  (registers robots / grippers / controllers)
from robosuite.controllers import load_composite_controller_config, load_part_controller_config
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv as RobosuiteManipulationEnv
from robosuite.models.arenas import TableArena
from robosuite.models.objects import BoxObject, CylinderObject
from robosuite.models.tasks import ManipulationTask

from envs.base import SeededEnv, continuous

TASKS = ("reach", "pick", "stack")
# robot -> gripper. Only the Panda is offered: the UR5e (CDL's arm, with RethinkGripper) was tried and
# got stuck short of parts of the workspace near the table (fingers dragging on it).
ROBOTS = {"Panda": "default"}

TABLE_FULL_SIZE = (0.8, 1.2, 0.05)
TABLE_TOP_Z = 0.8
CONTROL_FREQ = 10
ACTION_SCALE = 0.05  # metres of commanded end-effector displacement per unit action
# Box the commanded end-effector target is clipped to. CDL's is x in [-0.3, 0.3]; the Panda at
# robosuite's table mount cannot hold x > 0.15 near the table edges (the OSC drifts off when the
# target is out of reach), so x stops at 0.15 (checked on a grid of targets, eef error < 1.2 cm).
WORKSPACE_LOW = np.array([-0.3, -0.4, TABLE_TOP_Z + 0.01])
WORKSPACE_HIGH = np.array([0.15, 0.4, TABLE_TOP_Z + 0.2])

CUBE_HALF = 0.02
CUBE_XY_RANGE = ((-0.25, 0.1), (-0.3, 0.3))
UNMOVABLE_XY_RANGE = ((-0.2, 0.1), (0.1, 0.3))
RANDOM_XY_RANGE = ((0.2, 0.3), (-0.1, 0.1))
RANDOM_POS_STD = 0.002
RANDOM_YAW_STD = math.radians(1.0)
MARKER_XY_RANGE = ((-0.35, 0.35), (-0.5, 0.5))
MARKER_RADIUS = 0.02
N_MARKERS = 3
GOAL_Z_RANGE = (TABLE_TOP_Z + 0.02, TABLE_TOP_Z + 0.2)
SUCCESS_DIST = 0.05
MIN_CUBE_BLOCK_XY = 0.08  # cube and unmovable block never start touching

STACK_LIFT_Z = 0.95  # the stack task's lift stage pulls the cube to this height above the block
STACK_DZ = (0.035, 0.05)  # z_cube - z_block when the cube rests on the block (both 4 cm)

OBJECTS = ("mov", "unmov", "rand", "marker0", "marker1", "marker2")


# ---------------------------------------------------------------------------------------------------
# Rewards: pure functions of positions (metres), the grasp flag and the gripper command.
# ---------------------------------------------------------------------------------------------------

def _dist(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b))


def reach_reward(eef: np.ndarray, goal: np.ndarray) -> tuple[float, bool]:
    d = _dist(eef, goal)
    return 1.0 - math.tanh(10.0 * d), d < SUCCESS_DIST


def pick_reward(eef: np.ndarray, cube: np.ndarray, goal: np.ndarray, grasped: bool) -> tuple[float, bool]:
    d_cube_goal = _dist(cube, goal)
    reward = (0.1 * (1.0 - math.tanh(5.0 * _dist(eef, cube))) + 0.35 * float(grasped)
              + 0.5 * (1.0 - math.tanh(5.0 * d_cube_goal))) / 0.95
    return reward, d_cube_goal < SUCCESS_DIST


def stack_reward(eef: np.ndarray, cube: np.ndarray, block: np.ndarray, grasped: bool,
                 gripper_command: float) -> tuple[float, bool]:
    """Staged reward (summed): reach 0.1, grasp 0.35, lift 1.0, stack 2.0 (CDL's ground-truth reward).

    "Closing" / "open" is the sign of the gripper command; `grasped` is robosuite's contact check
    (both finger pads touch the cube). Success: the cube rests on the block and is not grasped.
    """
    closing = gripper_command > 0.0
    reach = 0.1 * (1.0 - math.tanh(5.0 * _dist(eef, cube))) * float(not closing)
    grasp = 0.35 * float(np.abs(eef - cube).sum() < 0.02 and closing)
    lift_target = np.array([block[0], block[1], STACK_LIFT_Z])
    lift = 1.0 * (1.0 - math.tanh(5.0 * _dist(cube, lift_target))) * float(grasped)
    dz = cube[2] - block[2]
    on_block = bool(np.abs(cube[:2] - block[:2]).sum() < 0.01 and STACK_DZ[0] < dz < STACK_DZ[1])
    stack = 2.0 * float(on_block and not closing)
    return reach + grasp + lift + stack, on_block and not grasped


# ---------------------------------------------------------------------------------------------------
# The robosuite scene
# ---------------------------------------------------------------------------------------------------

def osc_position_config(robot: str) -> dict[str, Any]:
    """robosuite 1.5 composite config: the robot's default one with its arm swapped to OSC_POSITION."""
    config = load_composite_controller_config(robot=robot)
    arm = load_part_controller_config(default_controller="OSC_POSITION")
    for part, part_config in config["body_parts"].items():
        if "gripper" in part_config:  # the arm part(s): keep their gripper controller
            config["body_parts"][part] = dict(arm, gripper=part_config["gripper"])
    return config


class _CausalTableScene(RobosuiteManipulationEnv):
    """robosuite env holding the arm, table and the six bodies; the gym env drives it.

    Observables are disabled (the gym env reads MuJoCo data directly; robosuite's per-substep
    observable updates are pure overhead here) and the reward is computed by the gym env.
    """

    def __init__(self, robot: str, controller_period: int):
        self.controller_period = controller_period
        self._substep = 0
        super().__init__(
            robots=robot, controller_configs=osc_position_config(robot), gripper_types=ROBOTS[robot],
            initialization_noise="default", use_camera_obs=False, has_renderer=False,
            has_offscreen_renderer=False, renderer="mujoco", control_freq=CONTROL_FREQ, lite_physics=True,
            horizon=10**9, ignore_done=True, hard_reset=False, seed=None)

    def _load_model(self):
        super()._load_model()
        robot_model = self.robots[0].robot_model
        robot_model.set_base_xpos(robot_model.base_xpos_offset["table"](TABLE_FULL_SIZE[0]))
        arena = TableArena(table_full_size=TABLE_FULL_SIZE, table_offset=(0.0, 0.0, TABLE_TOP_Z))
        arena.set_origin([0, 0, 0])
        size = [CUBE_HALF] * 3
        self.movable = BoxObject("movable", size=size, density=1000.0, rgba=[1, 0, 0, 1])
        self.unmovable = BoxObject("unmovable", size=size, rgba=[0, 1, 0, 1], joints=None)
        self.random_block = BoxObject("random", size=size, rgba=[0, 0, 1, 1], joints=None, obj_type="visual")
        self.markers = [CylinderObject(f"marker{i}", size=[MARKER_RADIUS, 0.001], rgba=[1, 1, 1, 1],
                                       joints=None, obj_type="visual") for i in range(N_MARKERS)]
        self.model = ManipulationTask(
            mujoco_arena=arena, mujoco_robots=[robot_model],
            mujoco_objects=[self.movable, self.unmovable, self.random_block, *self.markers])

    def _setup_references(self):
        super()._setup_references()
        body_id = self.sim.model.body_name2id
        self.movable_body = body_id(self.movable.root_body)
        self.movable_qpos = self.sim.model.get_joint_qpos_addr(self.movable.joints[0])[0]
        self.movable_qvel = self.sim.model.get_joint_qvel_addr(self.movable.joints[0])[0]
        # Jointless bodies: their pose lives in model.body_pos/body_quat (kinematic placement).
        self.unmovable_body = body_id(self.unmovable.root_body)
        self.random_body = body_id(self.random_block.root_body)
        self.marker_bodies = np.array([body_id(m.root_body) for m in self.markers])
        robot = self.robots[0]
        self.eef_site = robot.eef_site_id["right"]
        self.gripper_qpos = np.asarray(robot._ref_gripper_joint_pos_indexes["right"])
        if self.gripper_qpos.shape != (2,):
            raise ValueError(f"gripper must have 2 finger joints, got {self.gripper_qpos.shape[0]}")
        self.object_bodies = np.array([self.movable_body, self.unmovable_body, self.random_body,
                                       *self.marker_bodies])

    def _setup_observables(self):
        return OrderedDict()

    def _pre_action(self, action, policy_step=False):
        # Run robosuite's controllers every `controller_period` physics substeps and hold the torques
        # in between (zero-order hold): the Python OSC, not MuJoCo, dominates the step time.
        if policy_step:
            self._substep = 0
        if self._substep % self.controller_period == 0:
            super()._pre_action(action, policy_step)
        self._substep += 1

    def reward(self, action=None):
        return 0.0

    def grasped(self) -> bool:
        return bool(self._check_grasp(gripper=self.robots[0].gripper["right"], object_geoms=self.movable))

    def state(self) -> np.ndarray:
        """(23,) float64: eef xyz, gripper q0 q1, then xyz of the six bodies (OBJECTS order)."""
        data = self.sim.data
        return np.concatenate([data.site_xpos[self.eef_site], data.qpos[self.gripper_qpos],
                               data.xpos[self.object_bodies].reshape(-1)])


# ---------------------------------------------------------------------------------------------------
# The gym env
# ---------------------------------------------------------------------------------------------------

def _variable_names() -> list[str]:
    names = ["eef_x", "eef_y", "eef_z", "gripper_q0", "gripper_q1"]
    return names + [f"{obj}_{axis}" for obj in OBJECTS for axis in "xyz"]


def _group_slices(goal_in_obs: bool) -> dict[str, slice]:
    groups = {"eef": slice(0, 3), "gripper": slice(3, 5)}
    for k, obj in enumerate(OBJECTS):
        groups[obj] = slice(5 + 3 * k, 8 + 3 * k)
    if goal_in_obs:
        groups["goal"] = slice(23, 26)
    return groups


def build_true_graph(goal_in_obs: bool = False) -> np.ndarray:
    """(n, n + 1) uint8 one-step dependency of s_{t+1} on (s_t, a_t); last column = action.

    Contact cluster {eef, gripper, movable}: each depends on all three (the arm pushes / holds the
    cube, the fingers stop on it, its weight and contacts load the hand), on the unmovable block
    (solid: it can stop the arm, the fingers and the cube, and carries the stacked cube) and on the
    action (one agent step = 50 physics substeps, so a_t moves the eef, the fingers and a touched
    cube within the step). Coordinates inside a group are fully coupled (arm dynamics / contacts).
    Unmovable block, markers and goal are static and the random block's walk is per-coordinate
    (xy noise, constant z) and contact-free: each of their coordinates depends only on itself.
    """
    groups = _group_slices(goal_in_obs)
    n = groups["goal"].stop if goal_in_obs else 23
    graph = np.zeros((n, n + 1), dtype=np.uint8)
    np.fill_diagonal(graph, 1)
    cluster = ("eef", "gripper", "mov")
    for child in cluster:
        for parent in (*cluster, "unmov"):
            graph[groups[child], groups[parent]] = 1
        graph[groups[child], n] = 1
    return graph


class ManipulationEnv(SeededEnv):
    """Causal manipulation (reach / pick / stack) on robosuite; state obs, see the module docstring."""

    metadata = {"render_modes": []}

    def __init__(self, seed: int | None = None, task: str = "reach", ood_scale: float = 1.0,
                 episode_length: int = 250, robot: str = "Panda", goal_in_obs: bool = False,
                 controller_period: int = 5):
        super().__init__(seed)
        if task not in TASKS:
            raise ValueError(f"unknown manipulation task {task!r}; valid: {', '.join(TASKS)}")
        if robot not in ROBOTS:
            raise ValueError(f"unsupported robot {robot!r}; valid: {', '.join(ROBOTS)}")
        if not (isinstance(ood_scale, (int, float)) and math.isfinite(ood_scale) and ood_scale > 0):
            raise ValueError(f"ood_scale must be a positive finite number, got {ood_scale!r}")
        if not (isinstance(episode_length, int) and episode_length >= 1):
            raise ValueError(f"episode_length must be a positive int, got {episode_length!r}")
        if not (isinstance(controller_period, int) and controller_period >= 1):
            raise ValueError(f"controller_period must be a positive int, got {controller_period!r}")
        self.task, self.ood_scale, self.episode_length = task, float(ood_scale), episode_length
        self.robot, self.goal_in_obs = robot, bool(goal_in_obs)

        self._scene = _CausalTableScene(robot, controller_period)
        names = _variable_names() + (["goal_x", "goal_y", "goal_z"] if goal_in_obs else [])
        self.variables = [continuous(name, 1) for name in names]
        self.action_variables = [continuous("action", 4)]
        self.true_graph = build_true_graph(goal_in_obs)
        bound = 10.0 * max(1.0, self.ood_scale)  # world positions in metres; markers scale with ood_scale
        self.observation_space = gym.spaces.Box(-bound, bound, (len(names),), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.goal = np.zeros(3)
        self._steps = 0

    # --- placement -------------------------------------------------------------------------------

    def _uniform_xy(self, xy_range) -> np.ndarray:
        (x0, x1), (y0, y1) = xy_range
        return self.np_random.uniform((x0, y0), (x1, y1))

    def _place_objects(self) -> None:
        scene, rng = self._scene, self.np_random
        model, data = scene.sim.model, scene.sim.data
        z_rest = TABLE_TOP_Z + CUBE_HALF
        block_xy = self._uniform_xy(UNMOVABLE_XY_RANGE)
        model.body_pos[scene.unmovable_body] = (*block_xy, z_rest)
        model.body_quat[scene.unmovable_body] = _yaw_quat(rng.uniform(-np.pi, np.pi))
        cube_xy = self._uniform_xy(CUBE_XY_RANGE)
        while np.linalg.norm(cube_xy - block_xy) < MIN_CUBE_BLOCK_XY:
            cube_xy = self._uniform_xy(CUBE_XY_RANGE)
        qpos = scene.movable_qpos
        data.qpos[qpos:qpos + 7] = (*cube_xy, z_rest, *_yaw_quat(rng.uniform(-np.pi, np.pi)))
        data.qvel[scene.movable_qvel:scene.movable_qvel + 6] = 0.0
        model.body_pos[scene.random_body] = (*self._uniform_xy(RANDOM_XY_RANGE), z_rest)
        model.body_quat[scene.random_body] = _yaw_quat(rng.uniform(-np.pi, np.pi))
        for body in scene.marker_bodies:
            position = np.array([*self._uniform_xy(MARKER_XY_RANGE), TABLE_TOP_Z + 0.001])
            model.body_pos[body] = self.ood_scale * position

    def _sample_goal(self) -> np.ndarray:
        if self.task == "stack":  # the cube's resting position on top of the unmovable block
            block = self._scene.sim.data.xpos[self._scene.unmovable_body]
            return block + np.array([0.0, 0.0, 2 * CUBE_HALF])
        low = np.array([WORKSPACE_LOW[0], WORKSPACE_LOW[1], GOAL_Z_RANGE[0]])
        high = np.array([WORKSPACE_HIGH[0], WORKSPACE_HIGH[1], GOAL_Z_RANGE[1]])
        return self.np_random.uniform(low, high)

    def _walk_random_block(self) -> None:
        scene, rng = self._scene, self.np_random
        model = scene.sim.model
        (x0, x1), (y0, y1) = RANDOM_XY_RANGE
        xy = model.body_pos[scene.random_body, :2] + rng.normal(0.0, RANDOM_POS_STD, 2)
        model.body_pos[scene.random_body, :2] = np.clip(xy, (x0, y0), (x1, y1))
        model.body_quat[scene.random_body] = _quat_mul(_yaw_quat(rng.normal(0.0, RANDOM_YAW_STD)),
                                                       model.body_quat[scene.random_body])

    # --- gym API ---------------------------------------------------------------------------------

    def _obs(self) -> np.ndarray:
        state = self._scene.state()
        if self.goal_in_obs:
            state = np.concatenate([state, self.goal])
        return state.astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._seed_reset(seed)
        scene = self._scene
        scene.rng = self.np_random  # robosuite draws the robot's initial joint noise from scene.rng
        scene.reset()
        self._place_objects()
        scene.sim.forward()
        self.goal = self._sample_goal()
        self._steps = 0
        obs = self._obs()
        state = obs[:23].astype(np.float64)
        _, success = self._reward(state, np.zeros(4), False)
        return obs, self._info(success, False)

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(4), -1.0, 1.0)
        scene = self._scene
        eef = scene.sim.data.site_xpos[scene.eef_site]
        target = np.clip(eef + ACTION_SCALE * action[:3], WORKSPACE_LOW, WORKSPACE_HIGH)
        command = np.concatenate([(target - eef) / ACTION_SCALE, action[3:]])
        self._walk_random_block()
        scene.step(command)
        scene.sim.forward()  # positions of the final substep (robosuite leaves them one substep stale)
        self._steps += 1
        obs = self._obs()
        grasped = scene.grasped()
        reward, success = self._reward(obs[:23].astype(np.float64), action, grasped)
        truncated = self._steps >= self.episode_length
        return obs, float(reward), False, truncated, self._info(success, grasped)

    def _reward(self, state: np.ndarray, action: np.ndarray, grasped: bool) -> tuple[float, bool]:
        eef, cube, block = state[0:3], state[5:8], state[8:11]
        if self.task == "reach":
            return reach_reward(eef, self.goal)
        if self.task == "pick":
            return pick_reward(eef, cube, self.goal, grasped)
        return stack_reward(eef, cube, block, grasped, float(action[3]))

    def _info(self, success: bool, grasped: bool) -> dict[str, Any]:
        return {"success": bool(success), "grasped": bool(grasped), "goal": self.goal.astype(np.float32)}

    def close(self):
        self._scene.close()


def _yaw_quat(angle: float) -> np.ndarray:
    """MuJoCo (w, x, y, z) quaternion of a rotation by `angle` about z."""
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])
