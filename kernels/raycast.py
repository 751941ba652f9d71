"""Ray casting of analytic primitives (oriented boxes, vertical cylinders, planes): the synthetic renderer.

One thread per pixel tests every primitive and keeps the nearest hit. Rays leave the camera centre through
pixel (u, v) with direction ``R @ ((u - cx)/fx, (v - cy)/fy, 1)``, so the ray parameter ``t`` of a hit *is*
its camera depth z. Everything is ndarray-in/ndarray-out so the kernel runs unchanged on cpu, cuda, vulkan.

Primitive encoding (float32 unless noted), shared with ``onlinepg_ti.synth.render.raycast_reference``:
  ptype (P,) int32: BOX, CYLINDER or PLANE
  center (P, 3): box/cylinder centre; a point of the plane
  half (P, 3): box half extents (local x, y, z); cylinder (radius, radius, half height); plane normal
  rot (P, 2): (cos yaw, sin yaw) of the local frame about world z (boxes and cylinders)
"""
import taichi as ti

BOX = 0
CYLINDER = 1
PLANE = 2
NO_HIT = 1e30  # depth of a pixel that hits nothing
T_MIN = 1e-4  # hits closer than this along the ray are ignored (the camera is never inside a primitive)


@ti.func
def _to_local(o, d, c, cs, sn):
    """World ray -> primitive frame (rotation by -yaw about z)."""
    p = o - c
    pl = ti.Vector([cs * p[0] + sn * p[1], -sn * p[0] + cs * p[1], p[2]])
    dl = ti.Vector([cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], d[2]])
    return pl, dl


@ti.func
def _from_local(n, cs, sn):
    return ti.Vector([cs * n[0] - sn * n[1], sn * n[0] + cs * n[1], n[2]])


@ti.func
def _safe_inv(x):
    r = 1e12
    if ti.abs(x) > 1e-12:
        r = 1.0 / x
    elif x < 0:
        r = -1e12
    return r


@ti.func
def _hit_box(p, q, h):
    """Slab test in the box frame; returns (t, local normal)."""
    t_near = -NO_HIT
    t_far = NO_HIT
    n = ti.Vector([0.0, 0.0, 0.0])
    for a in ti.static(range(3)):
        inv = _safe_inv(q[a])
        t1 = (-h[a] - p[a]) * inv
        t2 = (h[a] - p[a]) * inv
        lo = ti.min(t1, t2)
        hi = ti.max(t1, t2)
        if lo > t_near:
            t_near = lo
            n = ti.Vector([0.0, 0.0, 0.0])
            n[a] = -1.0 if q[a] > 0 else 1.0
        t_far = ti.min(t_far, hi)
    t = NO_HIT
    if t_far >= t_near and t_near > T_MIN:
        t = t_near
    return t, n


@ti.func
def _hit_cylinder(p, q, r, hz):
    """Vertical cylinder (axis local z): side and both caps; returns (t, local normal)."""
    t = NO_HIT
    n = ti.Vector([0.0, 0.0, 0.0])
    a = q[0] * q[0] + q[1] * q[1]
    if a > 1e-12:
        b = p[0] * q[0] + p[1] * q[1]
        c = p[0] * p[0] + p[1] * p[1] - r * r
        disc = b * b - a * c
        if disc >= 0:
            ts = (-b - ti.sqrt(disc)) / a
            z = p[2] + ts * q[2]
            if ts > T_MIN and ti.abs(z) <= hz:
                t = ts
                n = ti.Vector([(p[0] + ts * q[0]) / r, (p[1] + ts * q[1]) / r, 0.0])
    if ti.abs(q[2]) > 1e-12:
        for s in ti.static((-1.0, 1.0)):
            tc = (s * hz - p[2]) / q[2]
            x = p[0] + tc * q[0]
            y = p[1] + tc * q[1]
            if tc > T_MIN and tc < t and x * x + y * y <= r * r:
                t = tc
                n = ti.Vector([0.0, 0.0, s])
    return t, n


@ti.func
def _hit_plane(o, d, c, nrm):
    t = NO_HIT
    denom = nrm.dot(d)
    if ti.abs(denom) > 1e-12:
        tp = nrm.dot(c - o) / denom
        if tp > T_MIN:
            t = tp
    n = nrm
    if denom > 0:
        n = -nrm
    return t, n


@ti.kernel
def raycast_kernel(
    pose: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (4, 4) camera-to-world
    fx: ti.f32, fy: ti.f32, cx: ti.f32, cy: ti.f32,
    ptype: ti.types.ndarray(dtype=ti.i32, ndim=1),
    center: ti.types.ndarray(dtype=ti.f32, ndim=2),
    half: ti.types.ndarray(dtype=ti.f32, ndim=2),
    rot: ti.types.ndarray(dtype=ti.f32, ndim=2),
    depth: ti.types.ndarray(dtype=ti.f32, ndim=2),  # out (H, W): camera z, NO_HIT if none
    prim: ti.types.ndarray(dtype=ti.i32, ndim=2),  # out (H, W): primitive index, -1 if none
    normal: ti.types.ndarray(dtype=ti.f32, ndim=3),  # out (H, W, 3): world normal facing the camera
):
    H, W = depth.shape[0], depth.shape[1]
    P = ptype.shape[0]
    for v, u in ti.ndrange(H, W):
        dc = ti.Vector([(u - cx) / fx, (v - cy) / fy, 1.0])
        d = ti.Vector([0.0, 0.0, 0.0])
        o = ti.Vector([pose[0, 3], pose[1, 3], pose[2, 3]])
        for r in ti.static(range(3)):
            d[r] = pose[r, 0] * dc[0] + pose[r, 1] * dc[1] + pose[r, 2] * dc[2]
        best = NO_HIT
        best_i = -1
        best_n = ti.Vector([0.0, 0.0, 0.0])
        for i in range(P):
            c = ti.Vector([center[i, 0], center[i, 1], center[i, 2]])
            h = ti.Vector([half[i, 0], half[i, 1], half[i, 2]])
            cs = rot[i, 0]
            sn = rot[i, 1]
            t = NO_HIT
            n = ti.Vector([0.0, 0.0, 0.0])
            # Bounding-sphere rejection: most primitives are nowhere near most rays, and this test is
            # a few multiply-adds against the slab or quadratic test it skips.
            skip = False
            if ptype[i] != PLANE:
                rad2 = h.dot(h)
                if ptype[i] == CYLINDER:
                    rad2 = h[0] * h[0] + h[2] * h[2]
                oc = c - o
                dd = d.dot(d)
                tc = oc.dot(d) / dd
                miss2 = oc.dot(oc) - tc * tc * dd  # squared distance from the centre to the ray's line
                if miss2 > rad2:
                    skip = True
                elif (tc - ti.sqrt(rad2 / dd)) > best:
                    skip = True  # the whole sphere is behind the nearest hit so far
            if not skip:
                if ptype[i] == PLANE:
                    t, n = _hit_plane(o, d, c, h)
                else:
                    pl, ql = _to_local(o, d, c, cs, sn)
                    nl = ti.Vector([0.0, 0.0, 0.0])
                    if ptype[i] == BOX:
                        t, nl = _hit_box(pl, ql, h)
                    else:
                        t, nl = _hit_cylinder(pl, ql, h[0], h[2])
                    n = _from_local(nl, cs, sn)
            if t < best:
                best = t
                best_i = i
                best_n = n
        depth[v, u] = best
        prim[v, u] = best_i
        for k in ti.static(range(3)):
            normal[v, u, k] = best_n[k]
