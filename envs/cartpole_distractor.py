"""Distractor Cartpole (IFactor, Liu et al. 2023): the scene with one factor of each kind.

One MuJoCo model (`assets/cartpole_distractor.xml`) holds
- the agent's cart-pole (middle of the image): dm_control cartpole-swingup physics and its smooth
  reward; the only thing the action drives physically            -> factor `target_cartpole` ("ar");
- a distractor cart-pole on a rail above it, pushed by its own seeded Ornstein-Uhlenbeck force,
  never by the agent                                              -> factor `distractor_cartpole` ("nn");
- a light below the agent's cart whose brightness b is a first-order filter of the action,
  b <- 0.9 b + 0.1 a per env step (b in [-1, 1]), drawn as a green box, dark at b = -1 and bright at
  b = +1; the reward never reads it                               -> factor `light` ("an").

Step timing follows dm_control: one env step = one physics step (0.01 s); the reward of an env step
is computed after it from the new state and the control applied; `action_repeat` env steps per
agent step, their rewards summed; `episode_length` counts env steps (DMC: 1000 = 10 s).

The two cart-poles share no joint, constraint or contact (contacts are off and MuJoCo's constraint
islands solve each cart's slider limit on its own), so the distractor's trajectory is a function of
the seed and episode index alone; tests check this bit for bit. (With islands disabled, the CG solver
couples the two slider limits at the 1e-5 level.)
"""

from __future__ import annotations

import math
from pathlib import Path

# isort: off
from envs import rendering  # selects the GL backend; must precede mujoco
# isort: on
import gymnasium as gym
import mujoco
import numpy as np

from envs.base import PixelEnv

ASSET = Path(__file__).with_name("assets") / "cartpole_distractor.xml"
CAMERA = "fixed"

FACTOR_CATEGORIES = {"target_cartpole": "ar", "light": "an", "distractor_cartpole": "nn"}

# Light: b_{t+1} = LIGHT_DECAY * b_t + (1 - LIGHT_DECAY) * a_t, per physics step (action_repeat of
# them per agent step).
LIGHT_DECAY = 0.9
# `intervene` moves the light to this many of its random-action stds, on the other side of 0: far from
# where it was, yet inside what a model trained on random-action data has seen.
LIGHT_INTERVENTION_STDS = 2.0
# Distractor force u (motor control in [-1, 1]), per env step: u <- (1 - θ) u + σ ε, ε ~ N(0, 1).
# θ = 0.05 (time constant 0.2 s) and σ give a stationary std of ~0.6: smooth pushes that swing the
# distractor's pole through large angles.
OU_THETA = 0.05
OU_SIGMA = 0.6 * math.sqrt(1.0 - (1.0 - OU_THETA) ** 2)

# dm_control rewards.tolerance constants (gaussian sigmoid, value 0.1 at the margin).
_GAUSS_SCALE = math.sqrt(-2.0 * math.log(0.1))
_CART_MARGIN = 2.0
_ANGULAR_VEL_MARGIN = 5.0


def swingup_reward(cart_pos: float, pole_cos: float, pole_angular_vel: float, control: float) -> float:
    """dm_control `cartpole` smooth swing-up reward, in [0, 1]:
    upright · centered · small_control · small_velocity, each as `Balance._get_reward` computes it."""
    upright = (pole_cos + 1.0) / 2.0
    # tolerance(x, margin=m) with the gaussian sigmoid = exp(-0.5 (|x| / m · scale)^2).
    centered = (1.0 + math.exp(-0.5 * (cart_pos / _CART_MARGIN * _GAUSS_SCALE) ** 2)) / 2.0
    # tolerance(u, margin=1, value_at_margin=0, sigmoid="quadratic") = 1 - u^2 inside |u| < 1, else 0.
    small_control = (4.0 + (1.0 - control * control if abs(control) < 1.0 else 0.0)) / 5.0
    small_velocity = math.exp(-0.5 * (pole_angular_vel / _ANGULAR_VEL_MARGIN * _GAUSS_SCALE) ** 2)
    small_velocity = (1.0 + small_velocity) / 2.0
    return upright * small_control * small_velocity * centered


def light_std_under_random_actions(action_repeat: int) -> float:
    """Stationary std of the light under uniform random actions in [-1, 1], each held for
    `action_repeat` physics steps: b <- d b + (1 - d) a per agent step with d = LIGHT_DECAY^repeat,
    so Var b = (1 - d)^2 Var a / (1 - d^2) = (1 - d) / (3 (1 + d)). About 0.19 at action repeat 2."""
    d = LIGHT_DECAY ** action_repeat
    return math.sqrt((1.0 - d) / (3.0 * (1.0 + d)))


class CartpoleDistractorEnv(PixelEnv):
    """Pixels (S, S, 3) uint8 of agent cart-pole + distractor cart-pole + light; action (1,) in [-1, 1].

    `info["factors"]`: `target_cartpole` and `distractor_cartpole` (cart pos, cos angle, sin angle,
    cart vel, angular vel; angle 0 = pole up), `light` (brightness b in [-1, 1]).
    `set_light(b)` and `set_distractor_state(qpos, qvel)` overwrite one factor's state; `intervene`
    changes one of `intervenable_factors` to a distant value that random-action data still holds, for
    the intervention test of the evaluation (does the model's response to it fall in the factor's own
    latent block?).
    """

    intervenable_factors = ("light", "distractor_cartpole")

    def __init__(self, seed: int | None = None, image_size: int = 64, render_profile: str | None = None,
                 action_repeat: int = 2, episode_length: int = 1000):
        super().__init__(seed, image_size, render_profile, action_repeat, episode_length)
        self.factor_categories = dict(FACTOR_CATEGORIES)

        s = self.image_size
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

        self.model = mujoco.MjModel.from_xml_path(str(ASSET))
        self.data = mujoco.MjData(self.model)
        self._renderer = rendering.Renderer(self.model, s, s, self.render_profile)
        self._camera = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)

        # Cached views into MuJoCo's buffers (each attribute access builds a new numpy view).
        m, d = self.model, self.data
        jnt = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
        self._qpos, self._qvel, self._ctrl, self._xmat = d.qpos, d.qvel, d.ctrl, d.xmat
        self._slider, self._hinge = m.jnt_qposadr[jnt("slider")], m.jnt_qposadr[jnt("hinge")]
        self._d_slider = m.jnt_qposadr[jnt("distractor_slider")]
        self._d_hinge = m.jnt_qposadr[jnt("distractor_hinge")]
        assert m.jnt_dofadr[jnt("slider")] == self._slider and m.jnt_dofadr[jnt("hinge")] == self._hinge
        self._pole, self._d_pole = body("pole"), body("distractor_pole")
        self._act = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "slide")
        self._d_act = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "distractor_slide")
        self._light_rgba = m.geom_rgba[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "light")]

        self._episode_seeds: np.random.Generator | None = None
        self._distractor_rng: np.random.Generator | None = None
        self._light = 0.0
        self._ou = 0.0
        self._t = 0

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if self._seed_reset(seed) or self._episode_seeds is None:
            self._episode_seeds = self.spawn_rng(0)
        # The distractor gets a fresh generator per episode, drawn before anything else, so its
        # whole trajectory depends on (seed, episode index) only.
        self._distractor_rng = np.random.default_rng(self._episode_seeds.integers(2**63))
        m, d, rng = self.model, self.data, self.np_random
        mujoco.mj_resetData(m, d)
        # Agent: dm_control swing-up init (cart near 0, pole down, small velocities).
        self._qpos[self._slider] = 0.01 * rng.standard_normal()
        self._qpos[self._hinge] = math.pi + 0.01 * rng.standard_normal()
        self._qvel[[self._slider, self._hinge]] = 0.01 * rng.standard_normal(2)
        # Distractor: anywhere on its rail, pole at any angle, resting force process.
        drng = self._distractor_rng
        self._qpos[self._d_slider] = drng.uniform(-1.0, 1.0)
        self._qpos[self._d_hinge] = drng.uniform(-math.pi, math.pi)
        self._qvel[[self._d_slider, self._d_hinge]] = 0.01 * drng.standard_normal(2)
        self._ou = 0.0
        self._light = 0.0
        self._t = 0
        mujoco.mj_forward(m, d)
        return self._observe(), {"factors": self.factors()}

    def step(self, action):
        if self._distractor_rng is None:
            raise RuntimeError("call reset() before step()")
        if self._t >= self.episode_length:
            raise RuntimeError(f"the episode ended after {self.episode_length} env steps; call reset()")
        a = np.asarray(action, dtype=np.float64)
        if a.size != 1:
            raise ValueError(f"action must have shape (1,), got shape {a.shape}")
        a = min(1.0, max(-1.0, float(a.reshape(()))))
        m, d, ctrl, qpos, qvel, xmat = self.model, self.data, self._ctrl, self._qpos, self._qvel, self._xmat
        n_sub = min(self.action_repeat, self.episode_length - self._t)  # the last step may be shorter
        reward = 0.0
        for _ in range(n_sub):
            self._ou = (1.0 - OU_THETA) * self._ou + OU_SIGMA * self._distractor_rng.standard_normal()
            ctrl[self._act] = a
            ctrl[self._d_act] = min(1.0, max(-1.0, self._ou))
            # As dm_control's Physics.step for RK4: mj_step, then mj_step1 so positions are current.
            mujoco.mj_step(m, d)
            mujoco.mj_step1(m, d)
            self._light = LIGHT_DECAY * self._light + (1.0 - LIGHT_DECAY) * a
            reward += swingup_reward(qpos[self._slider], xmat[self._pole, 8], qvel[self._hinge], a)
        self._t += n_sub
        truncated = self._t >= self.episode_length
        return self._observe(), reward, False, truncated, {"factors": self.factors()}

    # ------------------------------------------------------------------ factors and light
    def factors(self) -> dict[str, np.ndarray]:
        """Ground-truth factors of the current state (float32 1-D arrays)."""
        return {"target_cartpole": self._cartpole_state(self._slider, self._hinge, self._pole),
                "distractor_cartpole": self._cartpole_state(self._d_slider, self._d_hinge, self._d_pole),
                "light": np.array([self._light], np.float32)}

    def set_light(self, brightness: float) -> None:
        """Overwrite the light state b (clipped to [-1, 1]); the next frame shows it. The light feeds
        neither physics nor reward, so this changes only the light's pixels and factor."""
        self._light = min(1.0, max(-1.0, float(brightness)))
        if self._frame is not None:
            self._observe()

    def set_distractor_state(self, qpos, qvel) -> None:
        """Overwrite the distractor's (cart position, pole angle) and their velocities (angle 0 = pole
        up); the next frame shows it. Its force process runs on unchanged, and the two carts share no
        constraint, so the agent's cart-pole and the reward are untouched."""
        qpos, qvel = np.asarray(qpos, np.float64).reshape(2), np.asarray(qvel, np.float64).reshape(2)
        self._qpos[[self._d_slider, self._d_hinge]] = qpos
        self._qvel[[self._d_slider, self._d_hinge]] = qvel
        mujoco.mj_forward(self.model, self.data)  # the pole's orientation (a factor) and the frame follow
        if self._frame is not None:
            self._observe()

    def intervene(self, factor: str, rng: np.random.Generator) -> np.ndarray:
        """Change `factor` to a value far from its current one; the frame that shows it. The light
        jumps to LIGHT_INTERVENTION_STDS of its random-action std on the other side of 0 (±0.37 at
        action repeat 2; the ends of its range, ±1, lie 5 stds out, where random-action training data
        has almost no frames); the distractor gets a fresh state drawn as at reset. `rng` is the
        caller's: the env's own random streams, and so the rest of the episode, are kept."""
        if factor == "light":
            target = LIGHT_INTERVENTION_STDS * light_std_under_random_actions(self.action_repeat)
            self.set_light(-target if self._light >= 0 else target)
        elif factor == "distractor_cartpole":
            self.set_distractor_state([rng.uniform(-1.0, 1.0), rng.uniform(-math.pi, math.pi)],
                                      0.01 * rng.standard_normal(2))
        else:
            raise ValueError(f"cannot intervene on {factor!r}; valid: {', '.join(self.intervenable_factors)}")
        return self.render()

    # ------------------------------------------------------------------ internals
    def _cartpole_state(self, slider: int, hinge: int, pole: int) -> np.ndarray:
        # cos/sin from the pole's orientation matrix (zz, xz), as dm_control's bounded_position.
        xm = self._xmat[pole]
        return np.array([self._qpos[slider], xm[8], xm[2], self._qvel[slider], self._qvel[hinge]],
                        np.float32)

    def _observe(self) -> np.ndarray:
        level = 0.5 * (self._light + 1.0)  # 0 (dark) .. 1 (bright green)
        self._light_rgba[:3] = (0.05, 0.2 + 0.8 * level, 0.05)
        self._frame = self._renderer.render(self.data, self._camera)
        return self._frame.copy()
