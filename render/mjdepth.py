"""Off-screen MuJoCo depth rendering with exact pinhole intrinsics.

A thin owner of one OpenGL context, one ``MjrContext`` and one ``MjvScene`` for a model, like
``mujoco.Renderer``, plus what data generation needs and ``mujoco.Renderer`` does not offer:
per-call intrinsics on a fixed camera, mesh re-upload after ``model.mesh_vert`` changes, and a
clear error when no OpenGL back end can start.

Intrinsics follow docs/design.md section 5: with ``cam_sensorsize == cam_resolution == (W, H)`` one
sensor unit is one pixel, ``cam_intrinsic = [fx, fy, W/2 - cx, H/2 - cy]``; a camera with
``xyaxes="1 0 0 0 -1 0"`` in its body has OpenCV axes in that body's frame.
"""

from __future__ import annotations

import os

import numpy as np

from render import kernels

# System packages that provide the OpenGL back ends MuJoCo can use off-screen (Debian names).
GL_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libglx-mesa0",
    "osmesa": "libosmesa6",
    "glfw": "libglfw3 and a display",
}


class RenderingUnavailableError(RuntimeError):
    """No OpenGL context could be created for off-screen rendering."""


def _unavailable(err: BaseException) -> RenderingUnavailableError:
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    packages = GL_PACKAGES.get(backend, GL_PACKAGES["egl"])
    return RenderingUnavailableError(
        f"MuJoCo cannot render off-screen with MUJOCO_GL={backend!r} "
        f"({type(err).__name__}: {err}). Install the system packages: "
        f"`apt-get install -y {packages}` (Mesa renders on the CPU, no GPU needed; "
        "scripts/setup.sh does this), or set MUJOCO_GL to another back end (egl, osmesa)."
    )


# mujoco binds its OpenGL back end when imported, and a missing back end fails right there.
try:
    import mujoco
except Exception as err:  # AttributeError, ImportError, OSError depending on what is missing
    raise _unavailable(err) from err


# GL contexts of closed renderers, (pid, width, height) -> context, for the next renderer of
# that size in this process: llvmpipe compiles its shader variants per context, ~30 ms on a new
# context's first frame, and data generation opens a renderer per shard.
_idle_contexts: dict[tuple[int, int, int], mujoco.GLContext] = {}


def _gl_context(width: int, height: int) -> mujoco.GLContext:
    """An idle context of this size from this process, else a new one."""
    idle = _idle_contexts.pop((os.getpid(), width, height), None)
    if idle is not None:
        return idle
    try:
        return mujoco.GLContext(width, height)
    except Exception as err:  # the back ends raise a zoo of types (EGLError, RuntimeError, ...)
        raise _unavailable(err) from err


def _release_gl_context(gl: mujoco.GLContext, width: int, height: int) -> None:
    """Keep a closed renderer's context for the next one of its size (one a size), else free it."""
    key = (os.getpid(), width, height)
    if key in _idle_contexts:
        gl.free()
    else:
        _idle_contexts[key] = gl


class OffscreenRenderer:
    """Depth images of one model's cameras at a fixed size ``height x width``.

    Not thread-safe; one per process (the OpenGL context is bound to the creating thread).
    A closed renderer's context is kept for the next renderer of its size (never two live
    renderers in one context).
    """

    def __init__(self, model: mujoco.MjModel, width: int, height: int) -> None:
        if model.vis.global_.offwidth < width or model.vis.global_.offheight < height:
            raise ValueError(
                f"model's offscreen buffer {model.vis.global_.offwidth}x"
                f"{model.vis.global_.offheight} is smaller than {width}x{height}: set "
                "<visual><global offwidth offheight> (or spec.visual.global_) to at least that"
            )
        self.model = model
        self.width, self.height = int(width), int(height)
        self._gl = _gl_context(self.width, self.height)
        self._gl.make_current()
        # Depth through flat id colours draws no lighting, so no shadow map: MuJoCo sizes it
        # from the model (4096^2 by default, ~60 ms of llvmpipe's time a context here).
        shadow_size = model.vis.quality.shadowsize
        model.vis.quality.shadowsize = 0
        try:
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50)
        finally:
            model.vis.quality.shadowsize = shadow_size
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=max(100, 2 * model.ngeom))
        self.option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._raw = np.empty((self.height, self.width), dtype=np.float32)

    # -- camera --------------------------------------------------------------------------------
    def set_intrinsics(self, camera_id: int, K: np.ndarray) -> None:
        """Make camera ``camera_id`` an exact pinhole with (3, 3) ``K`` at this renderer's size."""
        w, h = self.width, self.height
        self.model.cam_resolution[camera_id] = (w, h)
        self.model.cam_sensorsize[camera_id] = (w, h)
        self.model.cam_intrinsic[camera_id] = (K[0, 0], K[1, 1], w / 2 - K[0, 2], h / 2 - K[1, 2])

    def upload_mesh(self, mesh_id: int) -> None:
        """Send ``model.mesh_vert`` of one mesh to the GL context again after editing it."""
        self._gl.make_current()
        mujoco.mjr_uploadMesh(self.model, self._con, mesh_id)

    # -- images --------------------------------------------------------------------------------
    def _draw(self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption | None) -> None:
        self._camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(
            self.model,
            data,
            option or self.option,
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )
        # Flat id colours: no lighting work.
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        self._gl.make_current()
        mujoco.mjr_render(self._rect, self._scene, self._con)

    def depth(
        self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption | None = None
    ) -> np.ndarray:
        """(H, W) float32 depth along the optical axis in metres; 0 where nothing is hit."""
        self._draw(data, camera_id, option)
        mujoco.mjr_readPixels(None, self._raw, self._rect, self._con)
        extent = self.model.stat.extent
        near = np.float32(self.model.vis.map.znear * extent)
        far = np.float32(self.model.vis.map.zfar * extent)
        # Reversed-Z perspective: window depth d in [0, 1] (1 at near) -> metric z; 0 where the
        # buffer was cleared (to the far plane) or at the far plane. One compiled pass (numpy's
        # five full-image temporaries took twice as long, ~5 % of a 128 x 128 render here).
        c = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
        d = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))
        return kernels.metric_depth(self._raw, float(c), float(d), np.float32(far * 0.9999))

    def close(self) -> None:
        if self._con is not None:
            self._gl.make_current()
            self._con.free()
            self._con = None
            _release_gl_context(self._gl, self.width, self.height)

    def __enter__(self) -> OffscreenRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
