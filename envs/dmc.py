"""DeepMind Control suite tasks with video backgrounds (Denoised MDP / DBC protocol).

    env = envs.make("dmc-cheetah_run-video", seed=0)          # 64x64, camera 0, action repeat 2
    env = envs.make("dmc-walker_walk-video_noisy_sensor", seed=0, video_source="clips/*.mp4")

Variants
- `noiseless`: the plain task as dm_control renders it.
- `video`: the background is a grayscale video frame broadcast to RGB. Background = the sky, plus the
  floor where the protocol replaces it (walker: floor; reacher: the whole arena; cheetah keeps its
  floor, as in DBC where the cheetah floor survives the colour key). The agent is never replaced.
- `video_noisy_sensor`: as `video`, and the reward-relevant quantity is perturbed by the background:
  noise = mean(frame[H/8:3H/8, W/8:3W/8]) / 255 - 0.5; cheetah speed += 10 noise, walker torso
  height += 1.2 noise, reacher finger-target distance += radii noise; the reward is recomputed with
  dm_control's own `rewards.tolerance` terms, so the reward depends on the video (an `nr` factor).
- `video_camera_jitter`: as `video`, then the frame is shifted by a smooth seeded random walk
  (up to ±9 px at 64x64, scaled with image_size), black borders.

How the background is found, in one render: instead of a colour key on the natural colours (the
protocol's blue-dominance test, which on current dm_control would also eat the blue floor, walls and
reacher base) or a second segmentation pass (it costs as much as the RGB render), the video
variants render a copy of the look in which the background is made unmistakable: the skybox texture
is filled with pure blue (the skybox is drawn unlit, so it renders exactly as (0, 0, 255)), and
background geoms are moved to a hidden geom group so the sky shows through where they were. Agent
pixels render exactly as in `noiseless` (checked by tests, `fast` profile; with `faithful`'s MSAA
the edge pixels blend with the key and are unmixed, see `composite`). Compositing costs ~10 µs per
frame (measured overhead over the bare render: 2-3%). Only visual fields change, so the physics,
and hence the reward of `noiseless` and `video`, equal the plain dm_control task's.

The video advances one frame per env (control) step and keeps playing across episodes; each reset
jumps to a seeded random frame. Frames come from `envs.video.load_video` (procedural by default).

Shapes: S = image_size; obs (S, S, 3) uint8; video (T, S, S) uint8, T = n_video_frames.
"""

from __future__ import annotations

import functools

# isort: off
from envs import rendering  # selects the GL backend; must precede mujoco/dm_control
# isort: on

import cv2
import gymnasium as gym
import mujoco
import numpy as np
from dm_control import suite
from dm_control.suite import cheetah, walker
from dm_control.utils import rewards

from envs.base import PixelEnv
from envs.registry import DMC_VARIANTS
from envs.video import PROCEDURAL, load_video

CAMERA_ID = 0
HIDDEN_GEOM_GROUP = 5  # mjvOption shows geom groups 0-2 by default
KEY_RGB = (0, 0, 255)
# Tolerance around the key: exact in the `fast` profile; with MSAA (`faithful`) a pixel that is at
# least ~80% sky is replaced and agent edges keep a thin blue fringe.
_KEY_LO = np.array([0, 0, 192], np.uint8)
_KEY_HI = np.array([48, 48, 255], np.uint8)
JITTER_PX_AT_64 = 9.0

# Geoms replaced by the video, per domain (the skybox always is).
BACKGROUND_GEOMS = {
    "cheetah": (),
    "walker": ("floor",),
    "reacher": ("ground", "wall_x", "wall_y", "wall_neg_x", "wall_neg_y"),
}


# ------------------------------------------------------------------ noisy-sensor rewards (pure)


def cheetah_run_reward(physics, noise: float) -> float:
    speed = physics.speed() + 10.0 * noise
    return float(rewards.tolerance(speed, bounds=(cheetah._RUN_SPEED, float("inf")),
                                   margin=cheetah._RUN_SPEED, value_at_margin=0, sigmoid="linear"))


def walker_reward(physics, noise: float, move_speed: float) -> float:
    height = physics.torso_height() + 1.2 * noise
    standing = rewards.tolerance(height, bounds=(walker._STAND_HEIGHT, float("inf")),
                                 margin=walker._STAND_HEIGHT / 2)
    upright = (1 + physics.torso_upright()) / 2
    stand_reward = (3 * standing + upright) / 4
    if move_speed == 0:
        return float(stand_reward)
    move_reward = rewards.tolerance(physics.horizontal_velocity(), bounds=(move_speed, float("inf")),
                                    margin=move_speed / 2, value_at_margin=0.5, sigmoid="linear")
    return float(stand_reward * (5 * move_reward + 1) / 6)


def reacher_reward(physics, noise: float) -> float:
    radii = physics.named.model.geom_size[["target", "finger"], 0].sum()
    return float(rewards.tolerance(physics.finger_to_target_dist() + radii * noise, (0, radii)))


# (domain, task) -> reward(physics, noise); noise = 0 gives exactly the task's own reward.
NOISY_SENSOR_REWARDS = {
    ("cheetah", "run"): cheetah_run_reward,
    ("walker", "stand"): functools.partial(walker_reward, move_speed=0.0),
    ("walker", "walk"): functools.partial(walker_reward, move_speed=walker._WALK_SPEED),
    ("walker", "run"): functools.partial(walker_reward, move_speed=walker._RUN_SPEED),
    ("reacher", "easy"): reacher_reward,
    ("reacher", "hard"): reacher_reward,
}


def sensor_patch(size: int) -> slice:
    """Rows (and cols) [S/8, 3S/8) of the background whose mean brightness is the sensor noise."""
    return slice(size // 8, 3 * size // 8)


def key_background(model: mujoco.MjModel, domain: str) -> None:
    """Make the background of `model` render as KEY_RGB: skybox texture filled with the key,
    background geoms hidden (the sky shows through). Visual fields only."""
    sky = [i for i in range(model.ntex) if model.tex_type[i] == mujoco.mjtTexture.mjTEXTURE_SKYBOX]
    if not sky:
        raise ValueError(f"dm_control domain {domain!r} has no skybox texture to key")
    for i in sky:
        n_texels = int(model.tex_width[i] * model.tex_height[i])
        channels = int(model.tex_nchannel[i])
        start = model.tex_adr[i]
        texels = model.tex_data[start:start + n_texels * channels].reshape(n_texels, channels)
        texels[:] = 255 if channels == 4 else 0
        texels[:, :3] = KEY_RGB
    for name in BACKGROUND_GEOMS[domain]:
        geom_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if geom_id < 0:
            raise ValueError(f"dm_control domain {domain!r} has no geom {name!r} (BACKGROUND_GEOMS is stale)")
        model.geom_group[geom_id] = HIDDEN_GEOM_GROUP


def composite(frame: np.ndarray, background: np.ndarray, soft_edges: bool = False) -> np.ndarray:
    """In place: key-coloured pixels of `frame` (S, S, 3) become the grayscale `background` (S, S).
    Returns the background mask (S, S) bool.

    soft_edges: with MSAA a pixel on an agent edge is a blend a*KEY + (1-a)*agent. Next to the
    key, a blue excess B - max(R, G) > 0 (agent colours here are not blue-dominant) estimates a
    (from below), and that share of the key is swapped for the background: no blue fringe.
    """
    background = cv2.cvtColor(background, cv2.COLOR_GRAY2RGB)  # (S, S, 3)
    mask = cv2.inRange(frame, _KEY_LO, _KEY_HI)  # (S, S) 0/255
    if soft_edges:
        near_key = cv2.dilate(mask, np.ones((3, 3), np.uint8)) > 0
        f = frame.astype(np.int16)
        alpha = np.clip(f[..., 2] - np.maximum(f[..., 0], f[..., 1]), 0, 255) * near_key / 255.0  # (S, S)
        blended = f + alpha[..., None] * (background.astype(np.int16) - np.array(KEY_RGB, np.int16))
        frame[:] = np.clip(np.rint(blended), 0, 255).astype(np.uint8)
    cv2.copyTo(background, mask, frame)  # frame[mask] = background
    return mask > 0


class DMCVideoEnv(PixelEnv):
    """dm_control `domain`-`task` from pixels with a `variant` background (see module doc)."""

    def __init__(self, seed: int | None = None, domain: str = "cheetah", task: str = "run",
                 variant: str = "video", image_size: int = 64, render_profile: str | None = None,
                 action_repeat: int = 2, episode_length: int = 1000, video_source: str = PROCEDURAL,
                 n_video_frames: int = 1000):
        if variant not in DMC_VARIANTS:
            raise ValueError(f"unknown DMC variant {variant!r}; valid choices: {', '.join(DMC_VARIANTS)}")
        if domain not in BACKGROUND_GEOMS:
            raise ValueError(
                f"unsupported dm_control domain {domain!r}; valid: {', '.join(BACKGROUND_GEOMS)}")
        if (domain, task) not in suite.ALL_TASKS:
            tasks = sorted(t for d, t in suite.ALL_TASKS if d == domain)
            raise ValueError(f"unknown {domain} task {task!r}; valid: {', '.join(tasks)}")
        if variant == "video_noisy_sensor" and (domain, task) not in NOISY_SENSOR_REWARDS:
            raise ValueError(f"no noisy-sensor reward for {domain}-{task}; valid: "
                             + ", ".join(f"{d}-{t}" for d, t in NOISY_SENSOR_REWARDS))
        super().__init__(seed, image_size, render_profile, action_repeat, episode_length, min_image_size=16)
        self.domain, self.task_name, self.variant = domain, task, variant

        # The task's RandomState is reseeded in place on seeded resets (dm_control keeps the object).
        self._task_random = np.random.RandomState(0)
        dm_env = suite.load(domain, task, task_kwargs={"random": self._task_random})
        self.physics, self.task = dm_env.physics, dm_env.task
        self._n_sub_steps = int(round(dm_env.control_timestep() / self.physics.timestep()))
        spec = dm_env.action_spec()
        self._action_low, self._action_high = spec.minimum.astype(np.float64), spec.maximum.astype(np.float64)

        self.uses_video = variant != "noiseless"
        if self.uses_video:
            key_background(self.physics.model.ptr, domain)
            video_seed = int(np.random.default_rng(
                np.random.SeedSequence(self.seed_sequence.entropy, spawn_key=(3,))).integers(2 ** 31))
            s = self.image_size
            self._video = load_video(video_source, int(n_video_frames), (s, s), seed=video_seed)  # (T, S, S)
            patch = sensor_patch(s)
            self._frame_brightness = self._video.mean(axis=(1, 2), dtype=np.float64) / 255.0  # (T,)
            self._frame_patch = self._video[:, patch, patch].mean(axis=(1, 2), dtype=np.float64) / 255.0
        noisy, jitter = variant == "video_noisy_sensor", variant == "video_camera_jitter"
        self._noisy_reward = NOISY_SENSOR_REWARDS[(domain, task)] if noisy else None
        self._jitter_px = JITTER_PX_AT_64 * self.image_size / 64.0 if jitter else 0.0
        self._renderer = rendering.Renderer(self.physics.model.ptr, self.image_size, self.image_size,
                                            self.render_profile)

        self.action_space = gym.spaces.Box(-1.0, 1.0, spec.shape, np.float32)
        self.factor_categories = {"body": "ar"}
        if domain == "reacher":
            self.factor_categories["target"] = "nr"  # placed at random each episode, drives the reward
        if self.uses_video:
            video_category = "nr" if self._noisy_reward is not None else "nn"
            self.factor_categories["background_brightness"] = video_category
            self.factor_categories["background_patch"] = video_category
        if self._jitter_px:
            self.factor_categories["camera_shift"] = "nn"

        self._make_generators()
        self._t = 0
        self._video_index = 0
        self._shift = np.zeros(2)  # jitter position in units of the max shift, in [-1, 1]
        self._shift_velocity = np.zeros(2)
        self._last_mask = np.zeros(self.observation_space.shape[:2], bool)

    # ------------------------------------------------------------------------------ gym API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if self._seed_reset(seed):
            self._make_generators()
        with self.physics.reset_context():
            self.task.initialize_episode(self.physics)
        self._t = 0
        if self.uses_video:
            self._video_index = int(self._video_rng.integers(len(self._video)))
        if self._jitter_px:
            self._shift = self._jitter_rng.uniform(-0.5, 0.5, 2)
            self._shift_velocity = np.zeros(2)
        self._frame = self._observe()
        return self._frame.copy(), self._info()

    def step(self, action):
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        action = self._action_low + (action + 1.0) * 0.5 * (self._action_high - self._action_low)
        reward, terminated = 0.0, False
        for _ in range(self.action_repeat):
            self.task.before_step(action, self.physics)
            self.physics.step(self._n_sub_steps)
            self.task.after_step(self.physics)
            self._t += 1
            if self.uses_video:
                self._video_index = (self._video_index + 1) % len(self._video)
            if self._jitter_px:
                self._advance_jitter()
            if self._noisy_reward is None:
                reward += float(self.task.get_reward(self.physics))
            else:
                reward += self._noisy_reward(self.physics, self.sensor_noise())
            terminated = self.task.get_termination(self.physics) is not None  # a discount: episode ended
            if terminated or self._t >= self.episode_length:
                break
        truncated = not terminated and self._t >= self.episode_length
        self._frame = self._observe()
        return self._frame.copy(), reward, terminated, truncated, self._info()

    def background_mask(self) -> np.ndarray:
        """(S, S) bool: pixels of the last frame that show the video (before any camera jitter)."""
        if not self.uses_video:
            raise ValueError(f"variant {self.variant!r} has no video background")
        return self._last_mask.copy()

    # ------------------------------------------------------------------------------ internals

    def _make_generators(self) -> None:
        """Generators of the episode random sources, derived from the current seed."""
        self._task_random.seed(int(self.spawn_rng(0).integers(2 ** 32)))
        self._video_rng = self.spawn_rng(1)
        self._jitter_rng = self.spawn_rng(2)

    def sensor_noise(self) -> float:
        """The background's current perturbation of the reward sensor, in [-0.5, 0.5]."""
        return float(self._frame_patch[self._video_index] - 0.5)

    def _advance_jitter(self) -> None:
        # Smooth walk: a slowly varying velocity (AR(1)), reflected at the bounds.
        self._shift_velocity = 0.95 * self._shift_velocity + 0.006 * self._jitter_rng.standard_normal(2)
        self._shift = self._shift + self._shift_velocity
        over = np.abs(self._shift) > 1.0
        self._shift[over] = np.sign(self._shift[over]) * 2.0 - self._shift[over]
        self._shift_velocity[over] *= -1.0

    def _observe(self) -> np.ndarray:
        frame = self._renderer.render(self.physics.data.ptr, CAMERA_ID)  # a fresh (S, S, 3) array
        if not self.uses_video:
            return frame
        soft = self._renderer.profile == "faithful"
        self._last_mask = composite(frame, self._video[self._video_index], soft_edges=soft)
        if self._jitter_px:
            dx, dy = self._shift * self._jitter_px
            shift = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]], np.float32)
            s = self.image_size
            frame = cv2.warpAffine(frame, shift, (s, s), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        return frame

    def _info(self) -> dict:
        physics = self.physics
        factors = {"body": np.concatenate([physics.data.qpos, physics.data.qvel]).astype(np.float32)}
        if self.domain == "reacher":
            factors["target"] = physics.named.model.geom_pos["target", :2].astype(np.float32)
        if self.uses_video:
            i = self._video_index
            factors["background_brightness"] = np.array([self._frame_brightness[i]], np.float32)
            factors["background_patch"] = np.array([self._frame_patch[i]], np.float32)
        if self._jitter_px:
            factors["camera_shift"] = (self._shift * self._jitter_px).astype(np.float32)
        return {"factors": factors}
