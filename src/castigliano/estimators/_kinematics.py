"""Compiled forward kinematics of a kinematic tree (numba, allocation-free).

The tree is a plain tuple of arrays (``castigliano.kinematics.KinematicTree.arrays``), in
this order::

    tree = (joint_index, joint_placement, joint_axis, frame_joint, frame_placement)

    joint_index      (n, 4) int64    per elementary joint: parent (-1: world), type code, idx_q, idx_v
    joint_placement  (n, 3, 4) f8    [R | p] of the joint frame in its parent joint's frame
    joint_axis       (n, 3) f8       unit axis (revolute, prismatic) in the joint frame
    frame_joint      (k,) int64      elementary joint carrying each frame
    frame_placement  (k, 3, 4) f8    [R | p] of each frame in its joint's frame

Elementary joints are in topological order (``parent < j``); a Pinocchio composite joint is
flattened into its sub-joints. Joint motions ``M_j(q)``:

    REVOLUTE            R = c I + s [a]x + (1 - c) a a^T,   c, s = cos q, sin q
    REVOLUTE_UNBOUNDED  the same with (c, s) = (q_0, q_1)                (nq = 2, nv = 1)
    PRISMATIC           p = q a
    FREEFLYER           p = q[0:3], R = R(quaternion q[3:7] = (x, y, z, w))   (nq = 7, nv = 6)

and ``oMi_j = oMi_parent P_j M_j(q)``, ``oMf = oMi_joint F`` (Pinocchio's ``oMi``, ``oMf``).

Work buffers: ``oMi (n, 3, 4)``; :func:`contact_displacement` also takes ``q_work (nq,)``.
Nothing here allocates; every function can be called from other compiled code.
"""

from __future__ import annotations

import math

from numba import njit

REVOLUTE = 0
REVOLUTE_UNBOUNDED = 1
PRISMATIC = 2
FREEFLYER = 3

#: below these angles [rad] the series replace the closed forms (no cancellation)
_SMALL_HALF_SINC = 1e-3
_SMALL_V3 = 0.25
_SMALL_LOG = 1e-4
#: log3 takes the axis from the symmetric part of R when cos(theta) < this (theta > ~2.9 rad)
_NEAR_PI_COS = -0.97


@njit(cache=True)
def forward_kinematics(tree, q, oMi):  # pragma: no cover - compiled
    """Placements ``oMi[j] = [R | p]`` (world) of every elementary joint at configuration ``q``."""
    jidx, jplace, jaxis = tree[0], tree[1], tree[2]
    for j in range(jidx.shape[0]):
        par = jidx[j, 0]
        typ = jidx[j, 1]
        iq = jidx[j, 2]
        # oMi[j] = oMi[par] P_j
        if par < 0:
            for r in range(3):
                for c in range(4):
                    oMi[j, r, c] = jplace[j, r, c]
        else:
            for r in range(3):
                a0 = oMi[par, r, 0]
                a1 = oMi[par, r, 1]
                a2 = oMi[par, r, 2]
                for c in range(3):
                    oMi[j, r, c] = a0 * jplace[j, 0, c] + a1 * jplace[j, 1, c] + a2 * jplace[j, 2, c]
                oMi[j, r, 3] = oMi[par, r, 3] + a0 * jplace[j, 0, 3] + a1 * jplace[j, 1, 3] + a2 * jplace[j, 2, 3]
        # oMi[j] = oMi[j] M_j(q)
        if typ == PRISMATIC:
            d0, d1, d2 = q[iq] * jaxis[j, 0], q[iq] * jaxis[j, 1], q[iq] * jaxis[j, 2]
            for r in range(3):
                oMi[j, r, 3] += oMi[j, r, 0] * d0 + oMi[j, r, 1] * d1 + oMi[j, r, 2] * d2
            continue
        if typ == FREEFLYER:
            x, y, z, w = q[iq + 3], q[iq + 4], q[iq + 5], q[iq + 6]
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = _quat_matrix(x, y, z, w)
            t0, t1, t2 = q[iq], q[iq + 1], q[iq + 2]
        else:
            if typ == REVOLUTE:
                ca = math.cos(q[iq])
                sa = math.sin(q[iq])
            else:  # REVOLUTE_UNBOUNDED
                ca = q[iq]
                sa = q[iq + 1]
            ax, ay, az = jaxis[j, 0], jaxis[j, 1], jaxis[j, 2]
            k = 1.0 - ca
            r00 = ca + k * ax * ax
            r11 = ca + k * ay * ay
            r22 = ca + k * az * az
            r01 = k * ax * ay - sa * az
            r10 = k * ax * ay + sa * az
            r02 = k * ax * az + sa * ay
            r20 = k * ax * az - sa * ay
            r12 = k * ay * az - sa * ax
            r21 = k * ay * az + sa * ax
            t0 = t1 = t2 = 0.0
        for r in range(3):
            a0 = oMi[j, r, 0]
            a1 = oMi[j, r, 1]
            a2 = oMi[j, r, 2]
            oMi[j, r, 0] = a0 * r00 + a1 * r10 + a2 * r20
            oMi[j, r, 1] = a0 * r01 + a1 * r11 + a2 * r21
            oMi[j, r, 2] = a0 * r02 + a1 * r12 + a2 * r22
            oMi[j, r, 3] += a0 * t0 + a1 * t1 + a2 * t2


@njit(cache=True, inline="always")
def _quat_matrix(x, y, z, w):  # pragma: no cover - compiled
    """Rotation matrix of a unit quaternion (Eigen's ``toRotationMatrix``, row-major)."""
    tx, ty, tz = 2.0 * x, 2.0 * y, 2.0 * z
    twx, twy, twz = tx * w, ty * w, tz * w
    txx, txy, txz = tx * x, ty * x, tz * x
    tyy, tyz, tzz = ty * y, tz * y, tz * z
    return (
        1.0 - (tyy + tzz), txy - twz, txz + twy,
        txy + twz, 1.0 - (txx + tzz), tyz - twx,
        txz - twy, tyz + twx, 1.0 - (txx + tyy),
    )  # fmt: skip


@njit(cache=True, inline="always")
def _frame(tree, oMi, f, r):  # pragma: no cover - compiled
    """Row ``r`` of ``oMf = oMi[frame_joint[f]] F_f``: (R_r0, R_r1, R_r2, p_r)."""
    fj, fp = tree[3], tree[4]
    j = fj[f]
    a0 = oMi[j, r, 0]
    a1 = oMi[j, r, 1]
    a2 = oMi[j, r, 2]
    return (
        a0 * fp[f, 0, 0] + a1 * fp[f, 1, 0] + a2 * fp[f, 2, 0],
        a0 * fp[f, 0, 1] + a1 * fp[f, 1, 1] + a2 * fp[f, 2, 1],
        a0 * fp[f, 0, 2] + a1 * fp[f, 1, 2] + a2 * fp[f, 2, 2],
        oMi[j, r, 3] + a0 * fp[f, 0, 3] + a1 * fp[f, 1, 3] + a2 * fp[f, 2, 3],
    )


@njit(cache=True)
def frame_placements(tree, q, frames_idx, pos_out, rot_out, oMi):  # pragma: no cover - compiled
    """World placements of the tree's frames ``frames_idx`` at ``q``: ``pos_out[i] (3,)`` [m],
    ``rot_out[i] (3, 3)`` (Pinocchio's ``data.oMf``)."""
    forward_kinematics(tree, q, oMi)
    for i in range(frames_idx.shape[0]):
        _placement_into(tree, oMi, frames_idx[i], pos_out[i], rot_out[i])


@njit(cache=True)
def frame_placements_batch(tree, Q, frames_idx, POS, ROT, oMi):  # pragma: no cover - compiled
    """:func:`frame_placements` over samples ``Q (S, nq)`` into ``POS (S, k, 3)``, ``ROT (S, k, 3, 3)``."""
    for s in range(Q.shape[0]):
        frame_placements(tree, Q[s], frames_idx, POS[s], ROT[s], oMi)


@njit(cache=True, inline="always")
def _placement_into(tree, oMi, f, pos, rot):  # pragma: no cover - compiled
    """``pos (3,)``, ``rot (3, 3)`` of frame ``f`` from the joint placements ``oMi``."""
    for r in range(3):
        c0, c1, c2, p = _frame(tree, oMi, f, r)
        rot[r, 0] = c0
        rot[r, 1] = c1
        rot[r, 2] = c2
        pos[r] = p


@njit(cache=True, inline="always")
def _half_sinc(t):  # pragma: no cover - compiled
    """``sin(t/2) / t`` (-> 1/2 at t = 0)."""
    if t < _SMALL_HALF_SINC:
        t2 = t * t
        return 0.5 - t2 / 48.0 + t2 * t2 / 3840.0
    return math.sin(0.5 * t) / t


@njit(cache=True)
def integrate(tree, q, v, q_out):  # pragma: no cover - compiled
    """``q_out = q (+) v`` exactly as ``pin.integrate`` (``q_out`` may be ``q``).

    Per joint: vector joints (revolute, prismatic, the sub-joints of the planar composite root)
    add; unbounded revolute rotates ``(c, s)`` by ``v`` then applies Pinocchio's first-order
    renormalization ``x *= (3 - |x|^2) / 2``; the free flyer is ``M(q) exp6(v)`` with ``v =
    (v_lin, w)`` in the LOCAL frame::

        R' = R exp3(w),  p' = p + R V(w) v_lin,   V = I + (1 - cos t)/t^2 [w]x + (t - sin t)/t^3 [w]x^2

    its quaternion ``q' = q (x) (cos t/2, sin(t/2) w/t)`` sign-flipped if ``q'.q < 0`` and
    renormalized to first order (as Pinocchio does).
    """
    jidx = tree[0]
    for i in range(q.shape[0]):
        q_out[i] = q[i]
    for j in range(jidx.shape[0]):
        typ = jidx[j, 1]
        iq = jidx[j, 2]
        iv = jidx[j, 3]
        if typ == REVOLUTE or typ == PRISMATIC:
            q_out[iq] = q[iq] + v[iv]
        elif typ == REVOLUTE_UNBOUNDED:
            ca, sa = q[iq], q[iq + 1]
            co, so = math.cos(v[iv]), math.sin(v[iv])
            c1 = co * ca - so * sa
            s1 = so * ca + co * sa
            alpha = (3.0 - (c1 * c1 + s1 * s1)) / 2.0
            q_out[iq] = alpha * c1
            q_out[iq + 1] = alpha * s1
        else:  # FREEFLYER
            px, py, pz = q[iq], q[iq + 1], q[iq + 2]
            x, y, z, w = q[iq + 3], q[iq + 4], q[iq + 5], q[iq + 6]
            vx, vy, vz = v[iv], v[iv + 1], v[iv + 2]
            wx, wy, wz = v[iv + 3], v[iv + 4], v[iv + 5]
            t2 = wx * wx + wy * wy + wz * wz
            t = math.sqrt(t2)
            hs = _half_sinc(t)
            b = 2.0 * hs * hs  # (1 - cos t) / t^2
            if t < _SMALL_V3:  # (t - sin t) / t^3
                c = 1.0 / 6.0 - t2 * (1.0 / 120.0 - t2 * (1.0 / 5040.0 - t2 * (1.0 / 362880.0 - t2 / 39916800.0)))
            else:
                c = (t - math.sin(t)) / (t2 * t)
            # V v_lin = v + b w x v + c w x (w x v)
            cx = wy * vz - wz * vy
            cy = wz * vx - wx * vz
            cz = wx * vy - wy * vx
            dx = wy * cz - wz * cy
            dy = wz * cx - wx * cz
            dz = wx * cy - wy * cx
            ux = vx + b * cx + c * dx
            uy = vy + b * cy + c * dy
            uz = vz + b * cz + c * dz
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = _quat_matrix(x, y, z, w)
            q_out[iq] = px + r00 * ux + r01 * uy + r02 * uz
            q_out[iq + 1] = py + r10 * ux + r11 * uy + r12 * uz
            q_out[iq + 2] = pz + r20 * ux + r21 * uy + r22 * uz
            # quaternion product (x, y, z, w) (x) (ex, ey, ez, ew)
            ew = math.cos(0.5 * t)
            ex, ey, ez = hs * wx, hs * wy, hs * wz
            nw = w * ew - x * ex - y * ey - z * ez
            nx = w * ex + ew * x + y * ez - z * ey
            ny = w * ey + ew * y + z * ex - x * ez
            nz = w * ez + ew * z + x * ey - y * ex
            if nx * x + ny * y + nz * z + nw * w < 0.0:
                nx, ny, nz, nw = -nx, -ny, -nz, -nw
            alpha = (3.0 - (nx * nx + ny * ny + nz * nz + nw * nw)) / 2.0
            q_out[iq + 3] = alpha * nx
            q_out[iq + 4] = alpha * ny
            q_out[iq + 5] = alpha * nz
            q_out[iq + 6] = alpha * nw


@njit(cache=True, inline="always")
def _log3(r00, r01, r02, r10, r11, r12, r20, r21, r22):  # pragma: no cover - compiled
    """``log3(R)``: the rotation vector ``theta n``, ``theta in [0, pi]`` (``pin.log3``).

    ``theta = atan2(|a|, (tr R - 1)/2)`` with ``a = vee(R - R^T)/2 = sin(theta) n``; then
    ``theta n = theta/sin(theta) a`` (series ``1 + s^2/6 + 3 s^4/40`` in ``s = |a|`` near 0).
    Near pi ``a`` vanishes: ``n`` comes from ``n n^T = (R + R^T - 2 cos(theta) I) / (2 (1 - cos))``
    (largest diagonal entry, others by division), its sign from ``a``.
    """
    ax = 0.5 * (r21 - r12)
    ay = 0.5 * (r02 - r20)
    az = 0.5 * (r10 - r01)
    s = math.sqrt(ax * ax + ay * ay + az * az)
    co = 0.5 * (r00 + r11 + r22 - 1.0)
    theta = math.atan2(s, co)
    if co > _NEAR_PI_COS:
        if s < _SMALL_LOG:
            s2 = s * s
            k = 1.0 + s2 / 6.0 + 3.0 * s2 * s2 / 40.0
        else:
            k = theta / s
        return k * ax, k * ay, k * az
    d = 1.0 / (2.0 * (1.0 - co))
    m00 = (2.0 * r00 - 2.0 * co) * d
    m11 = (2.0 * r11 - 2.0 * co) * d
    m22 = (2.0 * r22 - 2.0 * co) * d
    m01 = (r01 + r10) * d
    m02 = (r02 + r20) * d
    m12 = (r12 + r21) * d
    if m00 >= m11 and m00 >= m22:
        nx = math.sqrt(max(m00, 0.0))
        ny = m01 / nx
        nz = m02 / nx
    elif m11 >= m22:
        ny = math.sqrt(max(m11, 0.0))
        nx = m01 / ny
        nz = m12 / ny
    else:
        nz = math.sqrt(max(m22, 0.0))
        nx = m02 / nz
        ny = m12 / nz
    if nx * ax + ny * ay + nz * az < 0.0:
        theta = -theta
    return theta * nx, theta * ny, theta * nz


@njit(cache=True)
def log3(R, out):  # pragma: no cover - compiled
    """``out (3,) = log3(R (3, 3))`` (see :func:`_log3`)."""
    x, y, z = _log3(R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2])
    out[0] = x
    out[1] = y
    out[2] = z


@njit(cache=True)
def contact_displacement(tree, q, v, frames_idx, pos_ref, rot_ref, out, q_work, oMi):  # pragma: no cover - compiled
    """Displacement of frames ``frames_idx`` from ``(pos_ref, rot_ref)`` at ``q_m = q (+) v``:

        out[i] = [p_i(q_m) - pos_ref[i];  log3(R_i(q_m) rot_ref[i]^T)]     (6,), linear; angular

    ``pos_ref (k, 3)``, ``rot_ref (k, 3, 3)``, ``out (k, 6)``; work ``q_work (nq,)``, ``oMi``.
    """
    integrate(tree, q, v, q_work)
    forward_kinematics(tree, q_work, oMi)
    for i in range(frames_idx.shape[0]):
        f = frames_idx[i]
        a00, a01, a02, p0 = _frame(tree, oMi, f, 0)
        a10, a11, a12, p1 = _frame(tree, oMi, f, 1)
        a20, a21, a22, p2 = _frame(tree, oMi, f, 2)
        out[i, 0] = p0 - pos_ref[i, 0]
        out[i, 1] = p1 - pos_ref[i, 1]
        out[i, 2] = p2 - pos_ref[i, 2]
        # E = R R_ref^T: E[r, c] = sum_k R[r, k] R_ref[c, k]
        b = rot_ref
        x, y, z = _log3(
            a00 * b[i, 0, 0] + a01 * b[i, 0, 1] + a02 * b[i, 0, 2],
            a00 * b[i, 1, 0] + a01 * b[i, 1, 1] + a02 * b[i, 1, 2],
            a00 * b[i, 2, 0] + a01 * b[i, 2, 1] + a02 * b[i, 2, 2],
            a10 * b[i, 0, 0] + a11 * b[i, 0, 1] + a12 * b[i, 0, 2],
            a10 * b[i, 1, 0] + a11 * b[i, 1, 1] + a12 * b[i, 1, 2],
            a10 * b[i, 2, 0] + a11 * b[i, 2, 1] + a12 * b[i, 2, 2],
            a20 * b[i, 0, 0] + a21 * b[i, 0, 1] + a22 * b[i, 0, 2],
            a20 * b[i, 1, 0] + a21 * b[i, 1, 1] + a22 * b[i, 1, 2],
            a20 * b[i, 2, 0] + a21 * b[i, 2, 1] + a22 * b[i, 2, 2],
        )
        out[i, 3] = x
        out[i, 4] = y
        out[i, 5] = z


@njit(cache=True)
def contact_displacement_batch(tree, Q, V, frames_idx, POS_REF, ROT_REF, OUT, q_work, oMi):  # pragma: no cover
    """:func:`contact_displacement` over samples ``Q (S, nq)``, ``V (S, nv)``, ``POS_REF (S, k, 3)``,
    ``ROT_REF (S, k, 3, 3)`` into ``OUT (S, k, 6)`` (benchmarks, tests)."""
    for s in range(Q.shape[0]):
        contact_displacement(tree, Q[s], V[s], frames_idx, POS_REF[s], ROT_REF[s], OUT[s], q_work, oMi)


@njit(cache=True)
def frame_jacobians(tree, q, frames_idx, rows, jac_out, pos_out, rot_out, oMi):  # pragma: no cover - compiled
    """Placements and ``LOCAL_WORLD_ALIGNED`` Jacobians of frames ``frames_idx`` at ``q``.

    ``pos_out[i] (3,)`` [m], ``rot_out[i] (3, 3)`` as :func:`frame_placements` (``data.oMf``);
    ``jac_out (k * m, nv)`` stacks, per frame ``i``, the rows ``rows (m,)`` (0-2 linear, 3-5
    angular) of its 6 x nv frame Jacobian ``J_f`` in world-aligned axes at the frame origin
    ``p_f``: ``J_f v = [velocity of p_f; angular velocity]``, both in world axes
    (``pin.getFrameJacobian(model, data, fid, LOCAL_WORLD_ALIGNED)``). Column ``idx_v`` of each
    elementary joint ``j`` on the path from the frame to the root, with ``R_j, p_j = oMi[j]``:

        revolute (bounded or not)   w = R_j a:   [w x (p_f - p_j);  w]
        prismatic                   [R_j a;  0]
        free flyer, k = 0..2        [R_j e_k;  0]          (Pinocchio's local v = (v_lin, w))
                    k = 3..5        [(R_j e_k) x (p_f - p_j);  R_j e_k]

    and zero for the joints that do not move the frame. Allocation-free; work ``oMi (n, 3, 4)``.
    """
    forward_kinematics(tree, q, oMi)
    frame_jacobians_from_placements(tree, oMi, frames_idx, rows, jac_out, pos_out, rot_out)


@njit(cache=True)
def frame_jacobians_from_placements(tree, oMi, frames_idx, rows, jac_out, pos_out, rot_out):  # pragma: no cover
    """:func:`frame_jacobians` given the joint placements ``oMi`` of :func:`forward_kinematics`."""
    jidx, jaxis, fj = tree[0], tree[2], tree[3]
    m = rows.shape[0]
    nv = jac_out.shape[1]
    for i in range(frames_idx.shape[0]):
        f = frames_idx[i]
        _placement_into(tree, oMi, f, pos_out[i], rot_out[i])
        px, py, pz = pos_out[i, 0], pos_out[i, 1], pos_out[i, 2]
        r0 = i * m
        for r in range(m):
            for c in range(nv):
                jac_out[r0 + r, c] = 0.0
        j = fj[f]
        while j >= 0:
            typ = jidx[j, 1]
            iv = jidx[j, 3]
            if typ == FREEFLYER:
                dx, dy, dz = px - oMi[j, 0, 3], py - oMi[j, 1, 3], pz - oMi[j, 2, 3]
                for k in range(3):
                    ex, ey, ez = oMi[j, 0, k], oMi[j, 1, k], oMi[j, 2, k]
                    _put_column(jac_out, r0, rows, iv + k, ex, ey, ez, 0.0, 0.0, 0.0)
                    _put_column(
                        jac_out, r0, rows, iv + 3 + k,
                        ey * dz - ez * dy, ez * dx - ex * dz, ex * dy - ey * dx, ex, ey, ez,
                    )  # fmt: skip
            else:
                ax, ay, az = jaxis[j, 0], jaxis[j, 1], jaxis[j, 2]
                wx = oMi[j, 0, 0] * ax + oMi[j, 0, 1] * ay + oMi[j, 0, 2] * az
                wy = oMi[j, 1, 0] * ax + oMi[j, 1, 1] * ay + oMi[j, 1, 2] * az
                wz = oMi[j, 2, 0] * ax + oMi[j, 2, 1] * ay + oMi[j, 2, 2] * az
                if typ == PRISMATIC:
                    _put_column(jac_out, r0, rows, iv, wx, wy, wz, 0.0, 0.0, 0.0)
                else:  # REVOLUTE, REVOLUTE_UNBOUNDED
                    dx, dy, dz = px - oMi[j, 0, 3], py - oMi[j, 1, 3], pz - oMi[j, 2, 3]
                    _put_column(
                        jac_out, r0, rows, iv, wy * dz - wz * dy, wz * dx - wx * dz, wx * dy - wy * dx, wx, wy, wz
                    )
            j = jidx[j, 0]


@njit(cache=True, inline="always")
def _put_column(jac_out, r0, rows, col, v0, v1, v2, w0, w1, w2):  # pragma: no cover - compiled
    """``jac_out[r0 + r, col] = [v; w][rows[r]]`` for every kept row ``r``."""
    for r in range(rows.shape[0]):
        k = rows[r]
        if k == 0:
            x = v0
        elif k == 1:
            x = v1
        elif k == 2:
            x = v2
        elif k == 3:
            x = w0
        elif k == 4:
            x = w1
        else:
            x = w2
        jac_out[r0 + r, col] = x


@njit(cache=True)
def frame_jacobians_batch(tree, Q, frames_idx, rows, JAC, POS, ROT, oMi):  # pragma: no cover - compiled
    """:func:`frame_jacobians` over samples ``Q (S, nq)`` into ``JAC (S, k * m, nv)``, ``POS (S, k, 3)``,
    ``ROT (S, k, 3, 3)``."""
    for s in range(Q.shape[0]):
        frame_jacobians(tree, Q[s], frames_idx, rows, JAC[s], POS[s], ROT[s], oMi)


@njit(cache=True)
def frame_jacobians_packed(ints, floats, q, jac_out, pos_out, rot_out):  # pragma: no cover - compiled
    """:func:`frame_jacobians` with the tree, the frame and row selections and the work buffer
    packed into two flat arrays (``KinematicTree.packed``): six array arguments instead of a
    tuple and seven, which halves numba's per-call dispatch (~0.5 us) in a streaming loop::

        ints   = [n, k, k_sel, m,  joint_index (n*4), frame_joint (k), frames_idx (k_sel), rows (m)]
        floats = [joint_placement (n*12), joint_axis (n*3), frame_placement (k*12), oMi work (n*12)]
    """
    n, k, ks, m = ints[0], ints[1], ints[2], ints[3]
    o = 4
    jidx = ints[o : o + 4 * n].reshape((n, 4))
    o += 4 * n
    fj = ints[o : o + k]
    o += k
    frames_idx = ints[o : o + ks]
    rows = ints[o + ks : o + ks + m]
    jplace = floats[: 12 * n].reshape((n, 3, 4))
    o = 12 * n
    jaxis = floats[o : o + 3 * n].reshape((n, 3))
    o += 3 * n
    fplace = floats[o : o + 12 * k].reshape((k, 3, 4))
    o += 12 * k
    oMi = floats[o : o + 12 * n].reshape((n, 3, 4))
    frame_jacobians((jidx, jplace, jaxis, fj, fplace), q, frames_idx, rows, jac_out, pos_out, rot_out, oMi)


# -- joint-space inertia (composite rigid bodies, in world axes) ---------------------------------------


@njit(cache=True)
def mass_matrix(tree, body_joint, body_inertia, q, M, oMi, S, Yc, F):  # pragma: no cover - compiled
    """Joint-space inertia ``M (nv, nv)`` at ``q`` (Pinocchio's ``crba``, both triangles).

    Every quantity in world axes at the world origin: the motion subspace of each elementary joint
    ``S (6, nv)`` (rows ``[v_O; w]``: a revolute axis ``a`` through ``p`` is ``[p x a; a]``, a prismatic
    direction ``[d; 0]``, the free flyer's local axes ``[R e_k; 0]`` and ``[p x R e_k; R e_k]``), each
    body's spatial inertia ``Y = [[m 1, -m [c]x], [m [c]x, I_c - m [c]x [c]x]]`` summed over its
    subtree into ``Yc (n, 6, 6)``, and ``M[v_i, v_j] = S_i^T Yc_i S_j`` for ``j`` an ancestor of ``i``
    (or ``i``) — Featherstone's composite-rigid-body algorithm in one frame.

    ``body_joint (b,)``: the elementary joint carrying each body; ``body_inertia (b, 13)``: mass [kg],
    centre of mass (3) [m] in that joint's frame, inertia about it (3 x 3, row-major) [kg m^2].
    Work buffers: ``oMi (n, 3, 4)``, ``S (6, nv)``, ``Yc (n, 6, 6)``, ``F (6,)``.
    """
    jidx, jaxis = tree[0], tree[2]
    n = jidx.shape[0]
    forward_kinematics(tree, q, oMi)
    for j in range(n):
        for r in range(6):
            for c in range(6):
                Yc[j, r, c] = 0.0
    for b in range(body_joint.shape[0]):
        j = body_joint[b]
        m = body_inertia[b, 0]
        c0 = oMi[j, 0, 3]
        c1 = oMi[j, 1, 3]
        c2 = oMi[j, 2, 3]
        for r in range(3):
            x = oMi[j, r, 0] * body_inertia[b, 1] + oMi[j, r, 1] * body_inertia[b, 2]
            x += oMi[j, r, 2] * body_inertia[b, 3]
            if r == 0:
                c0 += x
            elif r == 1:
                c1 += x
            else:
                c2 += x
        cc = c0 * c0 + c1 * c1 + c2 * c2
        for r in range(3):
            Yc[j, r, r] += m
            # row r of R I_c, then of R I_c R^T (the world inertia about the centre of mass)
            R0, R1, R2 = oMi[j, r, 0], oMi[j, r, 1], oMi[j, r, 2]
            ri0 = R0 * body_inertia[b, 4] + R1 * body_inertia[b, 7] + R2 * body_inertia[b, 10]
            ri1 = R0 * body_inertia[b, 5] + R1 * body_inertia[b, 8] + R2 * body_inertia[b, 11]
            ri2 = R0 * body_inertia[b, 6] + R1 * body_inertia[b, 9] + R2 * body_inertia[b, 12]
            cr = c0 if r == 0 else (c1 if r == 1 else c2)
            for c in range(3):
                ccol = c0 if c == 0 else (c1 if c == 1 else c2)
                # - m [c]x [c]x = m (|c|^2 1 - c c^T)
                Yc[j, 3 + r, 3 + c] += ri0 * oMi[j, c, 0] + ri1 * oMi[j, c, 1] + ri2 * oMi[j, c, 2] - m * cr * ccol
            Yc[j, 3 + r, 3 + r] += m * cc
        # m [c]x (lower left) and its transpose with the sign: -m [c]x (upper right)
        Yc[j, 3, 1] -= m * c2
        Yc[j, 3, 2] += m * c1
        Yc[j, 4, 0] += m * c2
        Yc[j, 4, 2] -= m * c0
        Yc[j, 5, 0] -= m * c1
        Yc[j, 5, 1] += m * c0
        Yc[j, 1, 3] -= m * c2
        Yc[j, 2, 3] += m * c1
        Yc[j, 0, 4] += m * c2
        Yc[j, 2, 4] -= m * c0
        Yc[j, 0, 5] -= m * c1
        Yc[j, 1, 5] += m * c0
    for j in range(n - 1, -1, -1):  # composite inertias: children before parents (topological order)
        par = jidx[j, 0]
        if par >= 0:
            for r in range(6):
                for c in range(6):
                    Yc[par, r, c] += Yc[j, r, c]
    nv = M.shape[0]
    for r in range(nv):  # the pairs of joints on different branches stay zero
        for c in range(nv):
            M[r, c] = 0.0
    for r in range(6):
        for c in range(nv):
            S[r, c] = 0.0
    for j in range(n):
        typ, iv = jidx[j, 1], jidx[j, 3]
        p0, p1, p2 = oMi[j, 0, 3], oMi[j, 1, 3], oMi[j, 2, 3]
        if typ == FREEFLYER:
            for k in range(3):
                e0, e1, e2 = oMi[j, 0, k], oMi[j, 1, k], oMi[j, 2, k]
                S[0, iv + k], S[1, iv + k], S[2, iv + k] = e0, e1, e2
                S[0, iv + 3 + k] = p1 * e2 - p2 * e1
                S[1, iv + 3 + k] = p2 * e0 - p0 * e2
                S[2, iv + 3 + k] = p0 * e1 - p1 * e0
                S[3, iv + 3 + k], S[4, iv + 3 + k], S[5, iv + 3 + k] = e0, e1, e2
            continue
        a0 = oMi[j, 0, 0] * jaxis[j, 0] + oMi[j, 0, 1] * jaxis[j, 1] + oMi[j, 0, 2] * jaxis[j, 2]
        a1 = oMi[j, 1, 0] * jaxis[j, 0] + oMi[j, 1, 1] * jaxis[j, 1] + oMi[j, 1, 2] * jaxis[j, 2]
        a2 = oMi[j, 2, 0] * jaxis[j, 0] + oMi[j, 2, 1] * jaxis[j, 1] + oMi[j, 2, 2] * jaxis[j, 2]
        if typ == PRISMATIC:
            S[0, iv], S[1, iv], S[2, iv] = a0, a1, a2
        else:
            S[0, iv] = p1 * a2 - p2 * a1
            S[1, iv] = p2 * a0 - p0 * a2
            S[2, iv] = p0 * a1 - p1 * a0
            S[3, iv], S[4, iv], S[5, iv] = a0, a1, a2
    for i in range(n):
        iv, nvi = jidx[i, 3], 6 if jidx[i, 1] == FREEFLYER else 1
        for ci in range(iv, iv + nvi):
            for r in range(6):  # F = Yc_i S_i
                s = 0.0
                for c in range(6):
                    s += Yc[i, r, c] * S[c, ci]
                F[r] = s
            j = i
            while j >= 0:
                jv, nvj = jidx[j, 3], 6 if jidx[j, 1] == FREEFLYER else 1
                for cj in range(jv, jv + nvj):
                    s = 0.0
                    for r in range(6):
                        s += F[r] * S[r, cj]
                    M[ci, cj] = s
                    M[cj, ci] = s
                j = jidx[j, 0]


@njit(cache=True)
def mass_matrix_batch(tree, body_joint, body_inertia, Q, OUT, oMi, S, Yc, F):  # pragma: no cover - compiled
    """:func:`mass_matrix` over samples ``Q (S, nq)`` into ``OUT (S, nv, nv)``."""
    for s in range(Q.shape[0]):
        mass_matrix(tree, body_joint, body_inertia, Q[s], OUT[s], oMi, S, Yc, F)
