"""RoboDesk-style TV desk, task `tv_green_hue` (Denoised MDP's RoboDeskWithTV).

One MuJoCo model (`assets/robodesk_tv.xml`, our own MJCF) holds a desk, a 5-joint arm with a
two-finger gripper, a TV and a spring-loaded green button, lit by three lamps. The image shows:
- the arm, driven by a 5-D end-effector action                        -> factor `arm_end_effector` ("ar");
- the green button (its press depth)                                  -> factor `button` ("ar");
- the TV hue: the green blend w = clip(0.75 · noisy button reading, 0, 1) is laid onto the green
  channel of the TV picture (green <- green · (1 - w) + 255 · w)      -> factor `tv_hue` ("ar");
- the TV picture itself, a seeded video (`envs.video.load_video`) that plays one frame per env step
  from a random frame at each reset; its brightness moves the reward  -> factor `video_brightness` ("nr");
- three lamps that swing and flicker (seeded), reward-irrelevant      -> factor `light` ("nn");
- a small smooth camera jitter (seeded), reward-irrelevant            -> factor `camera` ("nn").

Action (5,) in [-1, 1]: Δx, Δy, Δz of the end-effector target (× 3 cm per env step, clipped to the
reachable workspace), Δ wrist roll (× 0.1 rad), gripper opening (-1 closed .. +1 open). The joint
targets come from closed-form inverse kinematics (gripper kept pointing down) and are tracked by
position actuators over 10 physics steps of 2 ms per env step, as RoboDesk does.

Reward of an env step, in [0, 1] (Denoised MDP's dense `tv_green_hue`):
  0.5 · mean TV green / 255 + 0.25 · (1 - tanh(DIST_SHARPNESS · |gripper - button top|)) + 0.25 · [pressed]
where "pressed" is the true cap depth ≥ half its travel. The button *reading* that drives the TV is
the true depth fraction plus AR(1) sensor noise c_t = 0.98 c_{t-1} + 0.02 ε_t, scaled by 0.295, plus
0.0125 iid noise (Denoised MDP's constants).

The TV picture is uploaded as the screen's texture every frame (`Renderer.upload_texture`), so the
arm occludes it and the camera jitter moves it like any other surface. `episode_length` counts env
steps (500); `action_repeat` env steps per agent step, rewards summed (default 1).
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
from envs.video import load_video

ASSET = Path(__file__).with_name("assets") / "robodesk_tv.xml"

FACTOR_CATEGORIES = {"arm_end_effector": "ar", "button": "ar", "tv_hue": "ar",
                     "video_brightness": "nr", "light": "nn", "camera": "nn"}

# --- arm (must match the MJCF) ------------------------------------------------------------------
ARM_JOINTS = ("yaw", "shoulder", "elbow", "wrist_pitch", "wrist_roll")
FINGER_JOINTS = ("finger_left", "finger_right")
SHOULDER_HEIGHT = 0.18  # above the desk, at the arm base's xy
UPPER_ARM, FOREARM = 0.3, 0.3
WRIST_TO_TIP = 0.16  # wrist pitch axis to the end-effector site between the fingertips
FINGER_TRAVEL = 0.04
SUBSTEPS = 10  # physics steps of 2 ms per env step
MAX_DELTA = 0.03  # metres of end-effector target motion per env step at |action| = 1
ROLL_DELTA = 0.1  # radians of wrist roll per env step at |action| = 1
ROLL_LIMIT = 1.5
WORKSPACE_LOW = np.array([-0.5, -0.33, 0.01])
WORKSPACE_HIGH = np.array([0.55, 0.22, 0.45])
HOME = np.array([-0.05, -0.02, 0.25])  # end-effector target at reset (± HOME_NOISE)
HOME_NOISE = np.array([0.08, 0.06, 0.05])
MIN_RADIUS = 0.12  # keep the wrist off the base axis (yaw is undefined there)
MAX_REACH = UPPER_ARM + FOREARM - 0.015

# --- button, TV, reward ---------------------------------------------------------------------
BUTTON_TRAVEL = 0.02
PRESSED_FRACTION = 0.5
SENSOR_AR, SENSOR_INNOVATION, SENSOR_SCALE, SENSOR_IID = 0.98, 0.02, 0.295, 0.0125
TV_BLEND_GAIN = 0.75
DIST_SHARPNESS = 3.0  # 1 - tanh(3 d): 0.71 at 10 cm, 0.10 at 50 cm
TV_SIZE = (60, 80)  # (H, W) of the screen texture; must match the MJCF texture "tv_screen"
VIDEO_FRAMES = 1000

# --- distractors ----------------------------------------------------------------------------
LAMPS = ("lamp_left", "lamp_centre", "lamp_right")
LAMP_BASE = 0.5  # mean diffuse intensity
LAMP_FLICKER_AMP, LAMP_FLICKER_NOISE = 0.15, 0.06  # slow sine + iid flicker, per env step
LAMP_SWING_AMP = (0.2, 0.5)  # rad, uniform range of each lamp's pendulum amplitude
LAMP_SWING_PERIOD = (60.0, 200.0)  # env steps
LAMP_FLICKER_PERIOD = (20.0, 80.0)
# Camera: free camera looking at the desk; offsets o (6,) follow a smooth seeded walk
# o <- CAM_DECAY o + CAM_GAIN s, s <- CAM_SMOOTH s + sqrt(1 - CAM_SMOOTH^2) ε (|o| ~ 0.5),
# scaled by CAM_SCALE per component (lookat xyz [m], distance [m], azimuth, elevation [deg]).
CAM_LOOKAT = np.array([0.06, 0.08, 0.08])
CAM_DISTANCE, CAM_AZIMUTH, CAM_ELEVATION = 1.55, 90.0, -42.0
CAM_DECAY, CAM_GAIN, CAM_SMOOTH = 0.98, 0.02, 0.95
CAM_SCALE = np.array([0.02, 0.02, 0.015, 0.03, 2.5, 2.0])


def dist_reward(distance: float) -> float:
    """Tanh-shaped closeness of the gripper to the button in [0, 1]: 1 at contact."""
    return 1.0 - math.tanh(DIST_SHARPNESS * distance)


class TVDeskEnv(PixelEnv):
    """Pixels (S, S, 3) uint8 of the TV desk; action (5,) in [-1, 1]; reward in [0, 1] per env step.

    `info` also carries `button_reading` (the noisy sensor value), `tv_green` (mean green of the
    TV picture, 0..255) and `pressed`. `button_top` is the world position the distance reward uses.
    """

    def __init__(self, seed: int | None = None, image_size: int = 64, render_profile: str | None = None,
                 action_repeat: int = 1, episode_length: int = 500, video_source: str = "procedural"):
        super().__init__(seed, image_size, render_profile, action_repeat, episode_length)
        self.video_source = video_source
        self._video_seed: int | None = None
        self._load_video(int(self.seed_sequence.generate_state(1)[0]))  # a bad source fails here
        self.factor_categories = dict(FACTOR_CATEGORIES)

        s = self.image_size
        self.action_space = gym.spaces.Box(-1.0, 1.0, (5,), np.float32)

        self.model = m = mujoco.MjModel.from_xml_path(str(ASSET))
        self.data = mujoco.MjData(m)
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, s)
        m.vis.global_.offheight = max(m.vis.global_.offheight, s)
        self._renderer = rendering.Renderer(m, s, s, self.render_profile)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE

        def ids(kind, names):
            return np.array([mujoco.mj_name2id(m, kind, n) for n in names])

        arm_joints = ids(mujoco.mjtObj.mjOBJ_JOINT, ARM_JOINTS)
        self._arm_qpos = m.jnt_qposadr[arm_joints]
        self._finger_qpos = m.jnt_qposadr[ids(mujoco.mjtObj.mjOBJ_JOINT, FINGER_JOINTS)]
        self._arm_act = ids(mujoco.mjtObj.mjOBJ_ACTUATOR, ARM_JOINTS)
        self._finger_act = ids(mujoco.mjtObj.mjOBJ_ACTUATOR, FINGER_JOINTS)
        self._button_qpos = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "green_button")]
        self._button_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "green_button")
        self._ee_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
        self._lamps = ids(mujoco.mjtObj.mjOBJ_LIGHT, LAMPS)
        self._lamp_dir0 = m.light_dir[self._lamps].copy()  # (3 lamps, 3)
        base_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "arm_base")
        self._shoulder = m.body_pos[base_body] + np.array([0.0, 0.0, SHOULDER_HEIGHT])
        tex = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXTURE, "tv_screen")
        if (m.tex_height[tex], m.tex_width[tex], m.tex_nchannel[tex]) != (*TV_SIZE, 3):
            raise RuntimeError(f"{ASSET.name}: texture tv_screen must be {TV_SIZE[1]}x{TV_SIZE[0]} RGB")
        self._tv_texture = tex
        adr = m.tex_adr[tex]
        self._tv_pixels = m.tex_data[adr:adr + TV_SIZE[0] * TV_SIZE[1] * 3].reshape(*TV_SIZE, 3)

        self._rngs: dict[str, np.random.Generator] | None = None
        self._t = 0

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if self._seed_reset(seed) or self._rngs is None:
            # One generator per random source, kept across episodes, so no source shifts another.
            self._rngs = {name: self.spawn_rng(i) for i, name in
                          enumerate(("init", "sensor", "lamps", "camera", "video"))}
            self._load_video(int(self.seed_sequence.generate_state(1)[0]))
        m, d, rng = self.model, self.data, self._rngs["init"]
        mujoco.mj_resetData(m, d)
        self._t = 0

        # Arm: at rest at a random end-effector target near HOME, gripper half open.
        self._target = self._reachable(HOME + rng.uniform(-1.0, 1.0, 3) * HOME_NOISE)
        self._roll = 0.0
        self._grip = 0.5 * FINGER_TRAVEL
        joints = self._inverse_kinematics(self._target, self._roll)
        d.qpos[self._arm_qpos] = joints
        d.qpos[self._finger_qpos] = self._grip
        d.ctrl[self._arm_act] = joints
        d.ctrl[self._finger_act] = self._grip

        # Button sensor noise from its stationary distribution.
        stationary_std = SENSOR_INNOVATION / math.sqrt(1.0 - SENSOR_AR ** 2)
        self._sensor_ar = stationary_std * self._rngs["sensor"].standard_normal()
        self._sensor_iid = SENSOR_IID * self._rngs["sensor"].standard_normal()

        # Lamps: each a pendulum swing and a slow flicker with seeded amplitude, period and phase.
        lrng = self._rngs["lamps"]
        self._lamp_swing_amp = lrng.uniform(*LAMP_SWING_AMP, 3)
        self._lamp_swing_freq = 2 * np.pi / lrng.uniform(*LAMP_SWING_PERIOD, 3)
        self._lamp_flicker_freq = 2 * np.pi / lrng.uniform(*LAMP_FLICKER_PERIOD, 3)
        self._lamp_phase = lrng.uniform(0.0, 2 * np.pi, (2, 3))
        swing_heading = lrng.uniform(0.0, np.pi, 3)
        self._lamp_axis = np.stack([np.cos(swing_heading), np.sin(swing_heading), np.zeros(3)], 1)
        self._lamp_time = 0
        self._update_lamps()

        # Camera walk starts from its stationary spread; the video from a random frame.
        crng = self._rngs["camera"]
        self._cam_smooth = crng.standard_normal(6)
        self._cam_offset = 0.5 * crng.standard_normal(6)
        self._update_camera()
        self._video_frame = int(self._rngs["video"].integers(len(self._video)))

        self._settle()
        return self._observe(), self._info()

    def step(self, action):
        if self._rngs is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (5,):
            raise ValueError(f"action must have shape (5,), got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a}")
        a = np.clip(a, -1.0, 1.0)
        m, d = self.model, self.data
        n_sub = min(self.action_repeat, self.episode_length - self._t)
        reward = 0.0
        for _ in range(n_sub):
            self._target = self._reachable(self._target + MAX_DELTA * a[:3])
            self._roll = min(ROLL_LIMIT, max(-ROLL_LIMIT, self._roll + ROLL_DELTA * a[3]))
            self._grip = 0.5 * (a[4] + 1.0) * FINGER_TRAVEL
            d.ctrl[self._arm_act] = self._inverse_kinematics(self._target, self._roll)
            d.ctrl[self._finger_act] = self._grip
            mujoco.mj_step(m, d, nstep=SUBSTEPS)
            self._advance_distractors()
            self._settle()
            reward += self._reward()
        self._t += n_sub
        truncated = self._t >= self.episode_length
        return self._observe(), reward, False, truncated, self._info()

    # ------------------------------------------------------------------ state read-outs
    @property
    def button_top(self) -> np.ndarray:
        """World position (3,) of the centre of the button cap's top face."""
        m, d = self.model, self.data
        return d.geom_xpos[self._button_geom] + np.array([0.0, 0.0, m.geom_size[self._button_geom, 1]])

    def end_effector(self) -> np.ndarray:
        return self.data.site_xpos[self._ee_site].copy()

    def button_depth(self) -> float:
        """True press depth as a fraction of the cap's travel, in [0, 1]."""
        return min(1.0, max(0.0, -float(self.data.qpos[self._button_qpos]) / BUTTON_TRAVEL))

    def button_reading(self) -> float:
        """What the noisy sensor reports: depth + AR(1) drift + iid noise (not clipped)."""
        return self.button_depth() + SENSOR_SCALE * self._sensor_ar + self._sensor_iid

    def tv_blend(self) -> float:
        return min(1.0, max(0.0, TV_BLEND_GAIN * self.button_reading()))

    def tv_green(self) -> float:
        """Mean green level (0..255) of the TV picture after the blend."""
        w = self.tv_blend()
        return float(self._video_green[self._video_frame]) * (1.0 - w) + 255.0 * w

    def tv_picture(self) -> np.ndarray:
        """The TV picture (H, W, 3) uint8 now on screen: the video frame with the green blend."""
        w = self.tv_blend()
        picture = self._video[self._video_frame].copy()
        picture[..., 1] = np.rint(picture[..., 1] * (1.0 - w) + 255.0 * w).astype(np.uint8)
        return picture

    def factors(self) -> dict[str, np.ndarray]:
        """Ground-truth factors of the current state (float32 1-D arrays)."""
        f32 = np.float32
        intensity = self.model.light_diffuse[self._lamps, 0]
        return {"arm_end_effector": self.end_effector().astype(f32),
                "button": np.array([self.button_depth()], f32),
                "tv_hue": np.array([self.tv_blend()], f32),
                "video_brightness": np.array([self._video_brightness[self._video_frame]], f32),
                "light": np.concatenate([intensity, self._lamp_angle]).astype(f32),
                "camera": self._cam_offset.astype(f32)}

    # ------------------------------------------------------------------ internals
    def _load_video(self, seed: int) -> None:
        if seed == self._video_seed:
            return
        frames = load_video(self.video_source, n_frames=VIDEO_FRAMES, size=TV_SIZE, seed=seed,
                            grayscale=False)
        self._video = frames  # (T, 60, 80, 3) uint8, read-only
        self._video_green = frames[..., 1].mean(axis=(1, 2))  # (T,)
        self._video_brightness = frames.mean(axis=(1, 2, 3)) / 255.0  # (T,)
        self._video_seed = seed

    def _reachable(self, target: np.ndarray) -> np.ndarray:
        """Clip an end-effector target to the workspace box and to what the arm can reach."""
        target = np.clip(target, WORKSPACE_LOW, WORKSPACE_HIGH)
        wrist = target + np.array([0.0, 0.0, WRIST_TO_TIP])
        offset = wrist - self._shoulder
        horizontal = math.hypot(offset[0], offset[1])
        if horizontal < MIN_RADIUS:  # push radially out (along +x if exactly on the axis)
            direction = offset[:2] / horizontal if horizontal > 1e-9 else np.array([1.0, 0.0])
            offset[:2] = direction * MIN_RADIUS
        reach = float(np.linalg.norm(offset))
        if reach > MAX_REACH:
            offset *= MAX_REACH / reach
        return self._shoulder + offset - np.array([0.0, 0.0, WRIST_TO_TIP])

    def _inverse_kinematics(self, target: np.ndarray, roll: float) -> np.ndarray:
        """Joint angles (yaw, shoulder, elbow, wrist pitch, wrist roll) placing the end-effector at a
        reachable `target` with the gripper pointing straight down, elbow up. Angles are measured
        from the horizontal, positive = up (the pitch axes are -y in the MJCF)."""
        dx, dy = target[0] - self._shoulder[0], target[1] - self._shoulder[1]
        height = target[2] + WRIST_TO_TIP - self._shoulder[2]
        radius = math.hypot(dx, dy)
        yaw = math.atan2(dy, dx)
        reach2 = radius * radius + height * height
        cos_elbow = (reach2 - UPPER_ARM ** 2 - FOREARM ** 2) / (2.0 * UPPER_ARM * FOREARM)
        elbow = -math.acos(min(1.0, max(-1.0, cos_elbow)))
        shoulder = math.atan2(height, radius) + math.atan2(FOREARM * math.sin(-elbow),
                                                           UPPER_ARM + FOREARM * math.cos(elbow))
        return np.array([yaw, shoulder, elbow, -(shoulder + elbow), roll])

    def _settle(self) -> None:
        # Body/site poses and lamp directions for the current qpos (mj_step leaves them one step old).
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def _advance_distractors(self) -> None:
        srng = self._rngs["sensor"]
        self._sensor_ar = SENSOR_AR * self._sensor_ar + SENSOR_INNOVATION * srng.standard_normal()
        self._sensor_iid = SENSOR_IID * srng.standard_normal()
        self._lamp_time += 1
        self._update_lamps()
        self._cam_smooth = CAM_SMOOTH * self._cam_smooth + math.sqrt(1.0 - CAM_SMOOTH ** 2) * \
            self._rngs["camera"].standard_normal(6)
        self._cam_offset = CAM_DECAY * self._cam_offset + CAM_GAIN * self._cam_smooth
        self._update_camera()
        self._video_frame = (self._video_frame + 1) % len(self._video)

    def _update_lamps(self) -> None:
        """Swing each lamp's direction about its horizontal axis and set its flickering intensity."""
        t = self._lamp_time
        self._lamp_angle = self._lamp_swing_amp * np.sin(self._lamp_swing_freq * t + self._lamp_phase[0])
        flicker = LAMP_FLICKER_AMP * np.sin(self._lamp_flicker_freq * t + self._lamp_phase[1])
        noise = LAMP_FLICKER_NOISE * self._rngs["lamps"].standard_normal(3)
        intensity = np.clip(LAMP_BASE + flicker + noise, 0.05, 1.0)
        self.model.light_diffuse[self._lamps] = intensity[:, None]
        # Rodrigues rotation of the rest direction about the lamp's swing axis (both unit, (3, 3)).
        k, v, angle = self._lamp_axis, self._lamp_dir0, self._lamp_angle[:, None]
        rotated = (v * np.cos(angle) + np.cross(k, v) * np.sin(angle)
                   + k * np.sum(k * v, axis=1, keepdims=True) * (1.0 - np.cos(angle)))
        self.model.light_dir[self._lamps] = rotated

    def _update_camera(self) -> None:
        o = self._cam_offset * CAM_SCALE
        cam = self._camera
        cam.lookat[:] = CAM_LOOKAT + o[:3]
        cam.distance = CAM_DISTANCE + o[3]
        cam.azimuth = CAM_AZIMUTH + o[4]
        cam.elevation = CAM_ELEVATION + o[5]

    def _reward(self) -> float:
        distance = float(np.linalg.norm(self.end_effector() - self.button_top))
        pressed = self.button_depth() >= PRESSED_FRACTION
        return 0.5 * self.tv_green() / 255.0 + 0.25 * dist_reward(distance) + 0.25 * float(pressed)

    def _info(self) -> dict:
        return {"factors": self.factors(), "button_reading": self.button_reading(),
                "tv_green": self.tv_green(), "pressed": self.button_depth() >= PRESSED_FRACTION}

    def _observe(self) -> np.ndarray:
        self._tv_pixels[:] = self.tv_picture()
        self._renderer.upload_texture(self._tv_texture)
        self._frame = self._renderer.render(self.data, self._camera)
        return self._frame.copy()
