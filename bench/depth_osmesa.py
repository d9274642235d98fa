"""A CPU OpenGL rasterizer on the inputs `cargo bench -p volgrasp-geometry` wrote: Mesa's
OSMesa (llvmpipe) draws the same 50k-triangle mesh from the same camera into a depth
buffer, the like-for-like reference for volgrasp's z-buffer (Open3D's `cast_rays` is a ray
caster). One thread (LP_NUM_THREADS=0: llvmpipe rasterizes on the calling thread), median
of 21 frames, each with the vertex upload and the depth read-back. Also checks agreement.

    apt-get install libosmesa6
    bench/.venv/bin/pip install PyOpenGL==3.1.9 numpy==2.4.6 open3d==0.19.0
    cargo bench -p volgrasp-geometry && LP_NUM_THREADS=0 bench/.venv/bin/python bench/depth_osmesa.py
"""
import json, os, pathlib, statistics, time
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
import numpy as np
from OpenGL import GL, arrays
from OpenGL import osmesa

d = pathlib.Path(__file__).resolve().parent.parent / "target" / "bench-geometry"
setup = json.loads((d / "setup.json").read_text())
import open3d as o3d  # only to read the bench's PLY
mesh = o3d.io.read_triangle_mesh(str(d / "mesh.ply"))
V = np.asarray(mesh.vertices, dtype=np.float32)
F = np.asarray(mesh.triangles, dtype=np.uint32)
w, h = setup["width"], setup["height"]
pose = np.array(setup["pose"]).reshape(4, 4)  # camera-to-object
ctx = osmesa.OSMesaCreateContextExt(osmesa.OSMESA_RGBA, 24, 0, 0, None)
buf = arrays.GLubyteArray.zeros((h, w, 4))
assert osmesa.OSMesaMakeCurrent(ctx, buf, GL.GL_UNSIGNED_BYTE, w, h)
near, far = 0.5, 3.0
fx, fy, cx, cy = setup["fx"], setup["fy"], setup["cx"], setup["cy"]
# The pinhole intrinsics as an OpenGL projection (the camera looks along +z, y down).
P = np.zeros((4, 4))
P[0, 0] = 2 * fx / w; P[0, 2] = 1 - 2 * cx / w
P[1, 1] = 2 * fy / h; P[1, 2] = 2 * cy / h - 1
P[2, 2] = -(far + near) / (far - near); P[2, 3] = -2 * far * near / (far - near)
P[3, 2] = -1
# The camera frame (x right, y down, z forward) to OpenGL's eye frame (y up, z back).
flip = np.diag([1, -1, -1, 1])
M = flip @ np.linalg.inv(pose)
GL.glViewport(0, 0, w, h)
GL.glEnable(GL.GL_DEPTH_TEST)
GL.glMatrixMode(GL.GL_PROJECTION); GL.glLoadMatrixd(P.T)
GL.glMatrixMode(GL.GL_MODELVIEW); GL.glLoadMatrixd(M.T)
GL.glEnableClientState(GL.GL_VERTEX_ARRAY)
GL.glVertexPointer(3, GL.GL_FLOAT, 0, V)
def render():
    GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
    GL.glDrawElements(GL.GL_TRIANGLES, F.size, GL.GL_UNSIGNED_INT, F)
    GL.glFinish()
    z = GL.glReadPixels(0, 0, w, h, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT)
    return np.frombuffer(z, np.float32).reshape(h, w)
zb = render()
times = []
for _ in range(21):
    t = time.perf_counter(); render(); times.append((time.perf_counter() - t) * 1e3)
ms = statistics.median(times)
hit = zb < 1.0
ndc = zb * 2 - 1
depth = (2 * far * near / (far + near - ndc * (far - near)))
depth = np.flipud(np.where(hit, depth, 0)).ravel()
ours = np.fromfile(d / "depth.f32", dtype="<f4")
both = (depth > 0) & (ours > 0)
print(f"OSMesa {GL.glGetString(GL.GL_VERSION).decode()}, {GL.glGetString(GL.GL_RENDERER).decode()}, 512x512: {ms:7.2f} ms; hit pixels {(depth > 0).sum()} vs volgrasp {(ours > 0).sum()}, max |dz| {np.abs(depth[both] - ours[both]).max():.2e} m")
