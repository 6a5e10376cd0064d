"""Off-screen MuJoCo rendering: backend selection and render profiles (fast: no shadows, MSAA or
reflections, ~20x the dm_control defaults' frame rate in software rendering; faithful: the defaults).

The GL backend must be fixed before `mujoco` is imported anywhere, so every env module imports
this module first. When MUJOCO_GL is unset we probe egl, then osmesa, each in a subprocess (a
failed GL init can abort the process), and keep the first that creates a context.
"""

from __future__ import annotations

import atexit
import os
import subprocess
import sys

from envs.errors import EnvError

BACKENDS = ("egl", "osmesa")
RENDER_PROFILES = ("fast", "faithful")
_PROBE = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"


class RendererUnavailableError(EnvError, RuntimeError):
    """No off-screen GL backend works; the message names the packages to install."""


def _probe(backend: str) -> tuple[bool, str]:
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True,
                             timeout=60)
    except subprocess.TimeoutExpired:
        return False, "timed out"
    return out.returncode == 0, (out.stderr.strip().splitlines() or ["ok"])[-1]


_PROBED: str | None = None  # the backend this process chose by probing (None: MUJOCO_GL was set)


def select_backend(verbose: bool = False) -> str:
    """Choose the off-screen GL backend (egl, then osmesa) and export it; idempotent. `verbose`
    prints the choice, and whether it was probed or set by MUJOCO_GL, as one line on stderr."""
    global _PROBED
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        if chosen not in BACKENDS + ("glfw",):
            raise RendererUnavailableError(
                f"MUJOCO_GL={chosen!r} is not an off-screen backend; valid choices: {', '.join(BACKENDS)}")
    else:
        errors = {}
        for backend in BACKENDS:
            ok, msg = _probe(backend)
            if ok:
                chosen = backend
                break
            errors[backend] = msg
        if chosen is None:
            detail = "; ".join(f"{b}: {m}" for b, m in errors.items())
            raise RendererUnavailableError(
                "No off-screen MuJoCo renderer works (" + detail + "). Fix: install Mesa EGL "
                "(apt-get install libegl1 libgl1-mesa-dri) or OSMesa (apt-get install libosmesa6), "
                "or set MUJOCO_GL to a working backend.")
        os.environ["MUJOCO_GL"] = _PROBED = chosen
    os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    # llvmpipe: 0 = render on the calling thread; threads only add overhead at 64x64.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    if verbose:
        how = ("the first that works of egl, osmesa; MUJOCO_GL=... forces one" if _PROBED == chosen
               else "MUJOCO_GL")
        print(f"[latent-ecl] rendering off-screen with MuJoCo's {chosen} backend ({how})", file=sys.stderr)
    return chosen


def backend() -> str:
    """The backend in use (selecting one if needed)."""
    return select_backend()


select_backend()

import mujoco  # noqa: E402  (must follow backend selection)
import numpy as np  # noqa: E402


def check_profile(profile: str) -> str:
    if profile not in RENDER_PROFILES:
        raise ValueError(f"unknown render_profile {profile!r}; valid choices: {', '.join(RENDER_PROFILES)}")
    return profile


def default_profile() -> str:
    """`fast` on CPU (software GL); override with LATENT_ECL_RENDER_PROFILE."""
    return check_profile(os.environ.get("LATENT_ECL_RENDER_PROFILE", "fast"))


def apply_model_profile(model: mujoco.MjModel, profile: str) -> None:
    """Model-side quality settings; must run before a Renderer is created for `model`."""
    if check_profile(profile) == "fast":
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0


_OPEN_RENDERERS: list = []
_EXIT_HOOK_REGISTERED = False


class Renderer:
    """A mujoco.Renderer with a render profile: `fast` = no shadow map, no MSAA, no reflections;
    `faithful` = the model's own settings (dm_control defaults)."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int, profile: str = "fast"):
        self.profile = check_profile(profile)
        apply_model_profile(model, profile)
        self.model = model
        self._renderer = mujoco.Renderer(model, height, width)
        if profile == "fast":
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._segmentation = None
        _OPEN_RENDERERS.append(self)
        global _EXIT_HOOK_REGISTERED
        if not _EXIT_HOOK_REGISTERED:
            # Registered after mujoco's GL backend registers its own terminate hook, so ours runs
            # first at exit (atexit is LIFO) and closes contexts while the display still exists.
            atexit.register(_close_all)
            _EXIT_HOOK_REGISTERED = True

    @property
    def scene(self) -> mujoco.MjvScene:
        return self._renderer.scene

    def render(self, data: mujoco.MjData, camera: int | str = 0,
               scene_option: mujoco.MjvOption | None = None) -> np.ndarray:
        """RGB frame (H, W, 3) uint8."""
        self._renderer.update_scene(data, camera=camera, scene_option=scene_option)
        return self._renderer.render()

    def upload_texture(self, texture_id: int) -> None:
        """Send `model.tex_data` of one texture (changed in place, e.g. a video frame) to GL."""
        gl_context = self._renderer._gl_context  # mujoco.Renderer has no public upload hook
        if gl_context is not None:
            gl_context.make_current()
        mujoco.mjr_uploadTexture(self.model, self._renderer._mjr_context, texture_id)

    def render_segmentation(self, data: mujoco.MjData, camera: int | str = 0) -> np.ndarray:
        """(H, W, 2) int32: object id and object type per pixel (mjtObj), -1 for background."""
        self._renderer.enable_segmentation_rendering()
        try:
            self._renderer.update_scene(data, camera=camera)
            return self._renderer.render()
        finally:
            self._renderer.disable_segmentation_rendering()

    def close(self) -> None:
        if self._renderer is not None:
            try:
                self._renderer.close()
            except Exception:  # GL teardown errors at exit are harmless
                pass
            self._renderer = None
        if self in _OPEN_RENDERERS:
            _OPEN_RENDERERS.remove(self)


def _close_all() -> None:
    # Close renderers while the GL library is still loaded (avoids EGL errors at interpreter exit).
    for r in list(_OPEN_RENDERERS):
        r.close()
