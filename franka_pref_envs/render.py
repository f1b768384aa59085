"""The tiled camera of the CPU backend, and ``tile_images``.

All envs are drawn into one offscreen framebuffer, env ``i`` into its own ``width x height``
viewport tile, and the buffer is read back once per call (per chunk of at most ``MAX_TILES``
envs, so the framebuffer stays within what every OpenGL driver allows).

Headless by default: with no ``DISPLAY`` and no ``MUJOCO_GL`` set, EGL is used (Mesa's llvmpipe
on a machine without a GPU); ``MUJOCO_GL=osmesa`` or ``glfw`` are honoured.
"""

from __future__ import annotations

import atexit
import math
import os
import weakref

import mujoco
import numpy as np

MAX_TILES = 256  # per framebuffer read-back: 16 x 16 tiles of 128 px = 2048 x 2048
_LIVE = weakref.WeakSet()  # renderers to free before the interpreter tears OpenGL down


@atexit.register
def _close_all():
    for r in list(_LIVE):
        try:
            r.close()
        except Exception:
            pass


def gl_backend() -> str:
    """The OpenGL platform to render with: the user's ``MUJOCO_GL`` if set, else EGL when there
    is no display, else GLFW."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        return chosen
    return "glfw" if os.environ.get("DISPLAY") else "egl"


class OpenGLUnavailable(RuntimeError):
    """The CPU backend's camera found no working OpenGL (EGL, OSMesa or a display)."""


def gl_help(backend: str, error: BaseException | str) -> str:
    """What failed, which library is missing, and the ways out."""
    import ctypes.util

    missing = [name for lib, name in (("EGL", "libEGL.so.1"), ("OSMesa", "libOSMesa.so"))
               if not ctypes.util.find_library(lib)]
    lines = [f"the CPU camera could not start OpenGL with MUJOCO_GL={backend}: {error}"]
    if missing:
        lines.append(f"not found on this machine: {', '.join(missing)}")
    lines.append("fixes: install EGL (Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri; "
                 "MUJOCO_GL=egl, the default without a display), or OSMesa (apt-get install libosmesa6; "
                 "MUJOCO_GL=osmesa), or on a machine with a CUDA GPU use the warp backend, which renders "
                 "without OpenGL (gymnasium.make_vec(..., backend='warp'); train/: --backend warp)")
    return "; ".join(lines)


def _make_gl_context(width: int, height: int):
    backend = gl_backend()
    if backend not in ("egl", "osmesa", "glfw"):
        raise ValueError(f"MUJOCO_GL={backend!r}: expected one of egl, osmesa, glfw")
    try:
        if backend == "egl":
            os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
            from mujoco.osmesa import GLContext
        else:
            from mujoco.glfw import GLContext
        return GLContext(width, height)
    except Exception as exc:  # PyOpenGL without its library fails with AttributeError/ImportError
        raise OpenGLUnavailable(gl_help(backend, f"{type(exc).__name__}: {exc}")) from exc


def grid_shape(n: int) -> tuple[int, int]:
    """(rows, cols) of a near-square grid holding n tiles."""
    cols = max(1, math.ceil(math.sqrt(n)))
    rows = max(1, math.ceil(n / cols))
    return rows, cols


def tile_images(frames, cols: int | None = None, pad: int = 0) -> np.ndarray:
    """Arrange a batch of frames (N, H, W, 3) into one mosaic image (rows*H, cols*W, 3).

    Accepts numpy arrays or torch tensors (moved to the CPU); unused tiles are black."""
    if hasattr(frames, "detach"):
        frames = frames.detach().cpu().numpy()
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] not in (1, 3, 4):
        raise ValueError(f"tile_images expects (N, H, W, C) frames, got shape {frames.shape}")
    n, h, w, c = frames.shape
    if cols is None:
        rows, cols = grid_shape(n)
    else:
        rows = math.ceil(n / cols)
    out = np.zeros((rows * (h + pad) - pad, cols * (w + pad) - pad, c), dtype=frames.dtype)
    for i in range(n):
        r, k = divmod(i, cols)
        out[r * (h + pad) : r * (h + pad) + h, k * (w + pad) : k * (w + pad) + w] = frames[i]
    return out


class TiledRenderer:
    """Renders many MjData of one MjModel from one fixed camera into one buffer."""

    def __init__(self, model: mujoco.MjModel, num_envs: int, width: int, height: int, camera: str):
        self.model = model
        self.width, self.height = int(width), int(height)
        self.chunk = min(num_envs, MAX_TILES)
        self.rows, self.cols = grid_shape(self.chunk)
        buf_w, buf_h = self.cols * self.width, self.rows * self.height
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, buf_w)
        model.vis.global_.offheight = max(model.vis.global_.offheight, buf_h)
        self._gl = _make_gl_context(buf_w, buf_h)
        try:
            self._gl.make_current()
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        except Exception as exc:  # e.g. GLFW without a display: the context exists but is unusable
            raise OpenGLUnavailable(gl_help(gl_backend(), f"{type(exc).__name__}: {exc}")) from exc
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._scene = mujoco.MjvScene(model, maxgeom=max(200, 2 * model.ngeom))
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self._scene.flags[flag] = 0
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = 0
        self._opt.geomgroup[:3] = 1  # groups 0-2 visible; 3+ (markers) hidden
        self._opt.sitegroup[:] = 0
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self._cam.fixedcamid < 0:
            raise ValueError(f"camera {camera!r} not in the model")
        self._buf = np.empty((buf_h, buf_w, 3), dtype=np.uint8)
        self._cat = int(mujoco.mjtCatBit.mjCAT_ALL)
        _LIVE.add(self)

    def render(self, datas, out: np.ndarray | None = None) -> np.ndarray:
        """Frames of every MjData in ``datas``: (N, height, width, 3) uint8, top row first."""
        n = len(datas)
        if out is None:
            out = np.empty((n, self.height, self.width, 3), dtype=np.uint8)
        self._gl.make_current()
        w, h, buf_h = self.width, self.height, self._buf.shape[0]
        full = mujoco.MjrRect(0, 0, self._buf.shape[1], buf_h)
        for start in range(0, n, self.chunk):
            batch = datas[start : start + self.chunk]
            for j, d in enumerate(batch):
                r, c = divmod(j, self.cols)
                # OpenGL's origin is the bottom-left corner: tile row r sits r tiles from the top
                rect = mujoco.MjrRect(c * w, buf_h - (r + 1) * h, w, h)
                mujoco.mjv_updateScene(self.model, d, self._opt, None, self._cam, self._cat, self._scene)
                mujoco.mjr_render(rect, self._scene, self._ctx)
            mujoco.mjr_readPixels(self._buf, None, full, self._ctx)
            img = self._buf[::-1]  # flip to top-first rows
            for j in range(len(batch)):
                r, c = divmod(j, self.cols)
                out[start + j] = img[r * h : (r + 1) * h, c * w : (c + 1) * w]
        return out

    def close(self):
        if getattr(self, "_ctx", None) is not None:
            self._ctx.free()
            self._ctx = None
        if getattr(self, "_gl", None) is not None:
            try:
                self._gl.free()
            except Exception:
                pass
            self._gl = None

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass
