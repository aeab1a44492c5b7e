"""Camera frames of a robosuite/LIBERO sim: what robosuite's `sim.render` gives, bit for bit,
in less time. On Mesa's CPU renderer (llvmpipe, the headless default here) a frame's cost is
the vertex work of every mesh drawn, whatever the frame's size (a LIBERO scene holds ~300k
triangles), and that work runs on the thread that draws. So a frame leaves out the meshes
that cannot show in it, and where a core is spare several cameras are drawn at once, each on
a thread of its own.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np


def render_frame(sim, size: int, camera: str) -> np.ndarray:
    """What `sim.render(size, size, camera_name=camera)` gives, bit for bit:

    - in this sim's own GL context: robosuite 1.4 draws into whichever context is current, and
      each env makes its own current when it is built; with two envs alive in one process (an
      evaluator worker's tasks), the older one's frames came out of the newer one's context,
      with the wrong textures;
    - without the meshes that lie wholly outside the camera's view: such a mesh adds no pixel,
      unless a light casts its shadow or a mirror (a reflective plane or box) shows it, and
      then nothing is left out.
    """
    ctx = sim._render_context_offscreen
    if not _fits(ctx, size):
        return sim.render(size, size, camera_name=camera)   # robosuite grows its buffer first
    _update_scene(sim, camera, ctx.scn, ctx.cam, ctx)
    ctx.gl_ctx.make_current()
    return _draw(ctx.scn, ctx.con, size)


class CameraThreads:
    """`render_frame` for several cameras of one sim at once, the same frames bit for bit.

    The first camera is drawn in robosuite's context on the calling thread, each other one in
    a GL context of its own on a thread of its own, once `open` has made them (an EGL context
    is current in one thread only); before that, or for a camera not opened, one after
    another. Open them only where a core would otherwise idle: with a process per core (the
    evaluator's 2 workers on 2 cores) the threads gain nothing and each context costs a
    re-upload of the scene. The scenes are built on the calling thread, one after
    another: `mjv_updateScene` uses the MjData's scratch stack, which two threads must not
    share; only the drawing, which reads nothing but its scene, runs in parallel. Measured on
    a libero_object scene at 64 px: both cameras in 80-88 ms against 115-118 one after the
    other (2 cores, tests/test_sim_libero.py checks the frames). `close` frees the contexts.
    """

    def __init__(self):
        self._sim = None
        self._own: dict[str, _OwnContext] = {}

    def open(self, sim, cameras: list[str]) -> list[_OwnContext]:
        """The contexts that drawing `cameras` at once needs, made where missing (~1.4 s for a
        LIBERO scene: its meshes and textures are uploaded again, so it is part of building one)."""
        if sim is not self._sim:   # a rebuilt sim: contexts hold the old model's meshes
            self.close()
            self._sim = sim
        return [self._own.get(c) or self._own.setdefault(c, _OwnContext(sim)) for c in cameras[1:]]

    def render(self, sim, size: int, cameras: list[str]) -> list[np.ndarray]:
        ctx = sim._render_context_offscreen
        if len(cameras) < 2 or not _fits(ctx, size):
            return [render_frame(sim, size, c) for c in cameras]
        own = [self._own.get(c) for c in cameras[1:]] if sim is self._sim else [None]
        if not all(o is not None and o.fits(size) for o in own):
            return [render_frame(sim, size, c) for c in cameras]
        _update_scene(sim, cameras[0], ctx.scn, ctx.cam, ctx)
        for o, camera in zip(own, cameras[1:]):
            _update_scene(sim, camera, o.scn, o.cam, ctx)
            o.scn.flags[:] = ctx.scn.flags   # shadows, reflections, ... as robosuite renders
        drawn = [o.thread.submit(o.draw, size) for o in own]
        ctx.gl_ctx.make_current()
        first = _draw(ctx.scn, ctx.con, size)
        return [first] + [d.result() for d in drawn]

    def close(self) -> None:
        for o in self._own.values():
            o.close()
        self._own.clear()
        self._sim = None


class _OwnContext:
    """A GL context of robosuite's kind, with MuJoCo's render context for the sim's model, on
    one thread: created, used and freed there."""

    def __init__(self, sim):
        import mujoco
        self.model = sim.model._model
        self.scn = mujoco.MjvScene(self.model, maxgeom=sim._render_context_offscreen.scn.maxgeom)
        self.cam = mujoco.MjvCamera()
        self.thread = ThreadPoolExecutor(1, thread_name_prefix="camera")
        try:
            self.gl, self.con = self.thread.submit(self._open, type(sim._render_context_offscreen.gl_ctx)).result()
        except BaseException:
            self.thread.shutdown()
            raise

    def _open(self, gl_kind):
        import mujoco
        gl = gl_kind(max_width=self.model.vis.global_.offwidth, max_height=self.model.vis.global_.offheight,
                     device_id=-1)
        gl.make_current()
        con = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150)   # as robosuite's
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
        return gl, con

    def fits(self, size: int) -> bool:
        return size <= self.con.offWidth and size <= self.con.offHeight

    def draw(self, size: int) -> np.ndarray:
        return _draw(self.scn, self.con, size)   # the context stays current on this thread

    def close(self) -> None:
        def free():
            self.con.free()
            self.gl.free()
        self.thread.submit(free).result()
        self.thread.shutdown()


def _fits(ctx, size: int) -> bool:
    return ctx is not None and size <= ctx.con.offWidth and size <= ctx.con.offHeight


def _update_scene(sim, camera: str, scn, cam, ctx) -> None:
    """The scene of `camera` as robosuite's context `ctx` sees it (its options, no perturbation)."""
    import mujoco
    model = sim.model._model
    cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    cam.fixedcamid = sim.model.camera_name2id(camera)
    mujoco.mjv_updateScene(model, sim.data._data, ctx.vopt, ctx.pert, cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
    _skip_meshes_out_of_view(model, scn)


def _draw(scn, con, size: int) -> np.ndarray:
    """Draw a built scene into the current context's offscreen buffer and read it back."""
    import mujoco
    viewport = mujoco.MjrRect(0, 0, size, size)
    mujoco.mjr_render(viewport, scn, con)
    rgb = np.empty((size, size, 3), np.uint8)
    mujoco.mjr_readPixels(rgb=rgb, depth=None, viewport=viewport, con=con)
    return rgb



def _skip_meshes_out_of_view(model, scn) -> None:
    """Mark the scene's mesh geoms whose bounding sphere lies wholly outside the (square)
    view frustum as drawing nothing (`mjGEOM_NONE`); the scene is rebuilt for every frame."""
    import mujoco
    flags = scn.flags
    if flags[mujoco.mjtRndFlag.mjRND_SHADOW] and any(scn.lights[i].castshadow for i in range(scn.nlight)):
        return   # a mesh out of view can cast a shadow into it
    geoms = [scn.geoms[i] for i in range(scn.ngeom)]
    mirrors = (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_BOX)   # what MuJoCo renders reflecting
    if flags[mujoco.mjtRndFlag.mjRND_REFLECTION] and any(g.type in mirrors and g.reflectance > 0 for g in geoms):
        return   # or be seen in a mirror
    cam = scn.camera[0]
    if cam.orthographic or cam.frustum_width:
        return
    forward, up, eye = np.asarray(cam.forward), np.asarray(cam.up), np.asarray(cam.pos)
    # side planes through the eye: (normal in camera axes right, up, forward)
    near, top, bottom = cam.frustum_near, cam.frustum_top, cam.frustum_bottom
    half = 0.5 * (top - bottom)   # a square frame: as wide as high, about frustum_center
    right = np.cross(forward, up)
    normals = []
    for axis, lo, hi in ((right, cam.frustum_center - half, cam.frustum_center + half), (up, bottom, top)):
        for slope, sign in ((hi / near, 1.0), (lo / near, -1.0)):
            n = sign * (axis - slope * forward)
            normals.append(n / np.linalg.norm(n))
    normals = np.array(normals + [-forward])   # the last: behind the near plane
    offsets = np.array([0.0] * 4 + [-near])
    mesh = [g for g in geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH and g.objtype == mujoco.mjtObj.mjOBJ_GEOM]
    if not mesh:
        return
    centres = np.array([g.pos for g in mesh]) - eye
    radii = model.geom_rbound[[g.objid for g in mesh]] * 1.01 + 1e-3   # a margin for rounding
    outside = (centres @ normals.T - offsets > radii[:, None]).any(axis=1)
    for geom, out in zip(mesh, outside):
        if out:
            geom.type = mujoco.mjtGeom.mjGEOM_NONE
