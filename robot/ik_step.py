"""One step of the whole-body IK (robot/ik.py), compiled (numba): residuals, the QP, its solution.

A step at configuration ``q`` (8,) of the whole-body joints, given the site's world position and
rotation and its world-aligned Jacobians there (``mujoco.mj_jacSite`` after ``mj_kinematics``
and ``mj_comPos``), is the quadratic program in the step ``dq`` (8,)

    min  |Wf (A dq - r)|^2 + |Wp (dq - (q_ref - q))|^2 + (mu + 1e-12) |dq|^2
    s.t. lo <= dq <= hi

- ``r`` (6,): the position residual ``p_target - p`` (metres, world) and the rotation vector
  ``phi = log(R_target R^T)`` (radians, world) that turns the site's frame onto the target's;
- ``A`` (6, 8): the Jacobian of ``-r``: the translational Jacobian, and ``Jr^-1(phi)`` times the
  rotational one (``Jr`` the right Jacobian of SO(3)), so the step is exact Gauss-Newton;
- ``Wf = diag(1, 1, 1, c, c, c)`` with ``c`` the orientation cost (metres a radian), ``Wp`` the
  posture costs (8,), ``mu = frame_damping * |Wf r|^2`` (Levenberg-Marquardt: large steps towards
  far or unreachable targets are damped, none near the solution);
- the bounds keep ``q + dq`` inside ``[lower, upper]``, approached with ``gain`` (8,) a step (1
  for a box of travel, below 1 to slow down near a joint limit).

The QP is solved exactly by a primal active-set method on the bounds (:func:`box_qp`). Compiled
code is cached next to this file on first use.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True, fastmath=False)

#: Rows of the (5, 8) bounds-and-posture array ``B`` of :func:`step`.
LOWER, UPPER, GAIN, Q_REF, POSTURE_COST2 = range(5)


@_jit
def rotation_log(E: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) (axis times angle in [0, pi], radians) of rotation matrix ``E``
    (3, 3), through its unit quaternion (stable at every angle)."""
    tr = E[0, 0] + E[1, 1] + E[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = (
            0.25 * s,
            (E[2, 1] - E[1, 2]) / s,
            (E[0, 2] - E[2, 0]) / s,
            (E[1, 0] - E[0, 1]) / s,
        )
    elif E[0, 0] > E[1, 1] and E[0, 0] > E[2, 2]:
        s = 2.0 * math.sqrt(1.0 + E[0, 0] - E[1, 1] - E[2, 2])
        w, x, y, z = (
            (E[2, 1] - E[1, 2]) / s,
            0.25 * s,
            (E[0, 1] + E[1, 0]) / s,
            (E[0, 2] + E[2, 0]) / s,
        )
    elif E[1, 1] > E[2, 2]:
        s = 2.0 * math.sqrt(1.0 + E[1, 1] - E[0, 0] - E[2, 2])
        w, x, y, z = (
            (E[0, 2] - E[2, 0]) / s,
            (E[0, 1] + E[1, 0]) / s,
            0.25 * s,
            (E[1, 2] + E[2, 1]) / s,
        )
    else:
        s = 2.0 * math.sqrt(1.0 + E[2, 2] - E[0, 0] - E[1, 1])
        w, x, y, z = (
            (E[1, 0] - E[0, 1]) / s,
            (E[0, 2] + E[2, 0]) / s,
            (E[1, 2] + E[2, 1]) / s,
            0.25 * s,
        )
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    vn = math.sqrt(x * x + y * y + z * z)
    scale = 2.0 * math.atan2(vn, w) / vn if vn > 1e-15 else 2.0 / max(w, 1e-300)
    return np.array([x * scale, y * scale, z * scale])


@_jit
def right_jacobian_inverse(phi: np.ndarray) -> np.ndarray:
    """(3, 3) inverse of SO(3)'s right Jacobian at rotation vector ``phi`` (3,):
    ``log(exp(phi) exp(d)) = phi + Jr^-1(phi) d`` to first order in ``d``."""
    theta = math.sqrt(phi[0] ** 2 + phi[1] ** 2 + phi[2] ** 2)
    if theta < 1e-4:
        k = 1.0 / 12.0 + theta * theta / 720.0
    else:  # at theta = pi the second term's limit is 0
        sin = math.sin(theta)
        k = (
            1.0 / theta**2 - (1.0 + math.cos(theta)) / (2.0 * theta * sin)
            if sin > 1e-12
            else 1.0 / theta**2
        )
    out = np.empty((3, 3))  # I + K/2 + k K^2, K = [phi]_x, K^2 = phi phi' - theta^2 I
    for a in range(3):
        for b in range(3):
            out[a, b] = k * phi[a] * phi[b] + (1.0 - k * theta * theta if a == b else 0.0)
    out[0, 1] -= 0.5 * phi[2]
    out[1, 0] += 0.5 * phi[2]
    out[0, 2] += 0.5 * phi[1]
    out[2, 0] -= 0.5 * phi[1]
    out[1, 2] -= 0.5 * phi[0]
    out[2, 1] += 0.5 * phi[0]
    return out


@_jit
def _solve_free(H: np.ndarray, c: np.ndarray, x: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Minimiser (n,) of ``x'Hx/2 + c'x`` over the free variables (``state == 0``), the others
    held at their values in ``x``: Cholesky of the free block."""
    free = np.empty(x.shape[0], np.int64)
    m = 0
    for i in range(x.shape[0]):
        if state[i] == 0:
            free[m] = i
            m += 1
    out = x.copy()
    if m == 0:
        return out
    L = np.empty((m, m))
    b = np.empty(m)
    for a in range(m):
        i = free[a]
        b[a] = -c[i]
        for j in range(x.shape[0]):
            if state[j] != 0:
                b[a] -= H[i, j] * x[j]
        for e in range(m):
            L[a, e] = H[i, free[e]]
    for a in range(m):  # L L' = H_ff, in place (lower triangle)
        for e in range(a + 1):
            s = L[a, e]
            for k in range(e):
                s -= L[a, k] * L[e, k]
            L[a, e] = math.sqrt(max(s, 1e-300)) if a == e else s / L[e, e]
    for a in range(m):  # forward, then back substitution
        for k in range(a):
            b[a] -= L[a, k] * b[k]
        b[a] /= L[a, a]
    for a in range(m - 1, -1, -1):
        for k in range(a + 1, m):
            b[a] -= L[k, a] * b[k]
        b[a] /= L[a, a]
    for a in range(m):
        out[free[a]] = b[a]
    return out


@_jit
def box_qp(H: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray, x: np.ndarray) -> int:
    """Minimise ``x'Hx/2 + c'x`` (``H`` (n, n) positive definite) subject to ``lo <= x <= hi``
    (n,), writing the minimiser into ``x`` (n,); returns the active-set iterations.

    Primal active set (Nocedal and Wright, Algorithm 16.3) from the feasible ``clip(0)``: solve
    on the free variables; a step that would cross a bound stops there and fixes that variable;
    at the minimiser over the free ones, the fixed variable of most negative multiplier is freed,
    until none is negative. Every iterate is feasible, whatever the iteration cap cuts off."""
    n = c.shape[0]
    state = np.zeros(n, np.int64)  # 0 free, -1 at lo, +1 at hi
    for i in range(n):
        x[i] = min(max(0.0, lo[i]), hi[i])
        if x[i] <= lo[i]:
            state[i] = -1
        elif x[i] >= hi[i]:
            state[i] = 1
    for it in range(1, 8 * n + 1):
        target = _solve_free(H, c, x, state)
        alpha, block, side = 1.0, -1, 0
        for i in range(n):
            p = target[i] - x[i]
            if state[i] == 0 and target[i] < lo[i]:
                a = (lo[i] - x[i]) / p
                if a < alpha:
                    alpha, block, side = a, i, -1
            elif state[i] == 0 and target[i] > hi[i]:
                a = (hi[i] - x[i]) / p
                if a < alpha:
                    alpha, block, side = a, i, 1
        if block >= 0:
            for i in range(n):
                x[i] += alpha * (target[i] - x[i])
            state[block] = side
            x[block] = lo[block] if side == -1 else hi[block]
            continue
        x[:] = target
        worst, release = -1e-15, -1
        for i in range(n):  # multiplier g_i at lo, -g_i at hi, each >= 0 at the optimum
            g = c[i]
            for j in range(n):
                g += H[i, j] * x[j]
            lam = g if state[i] == -1 else (-g if state[i] == 1 else 0.0)
            if lam < worst and lo[i] < hi[i]:
                worst, release = lam, i
        if release < 0:
            return it
        state[release] = 0
    return 8 * n


@_jit
def step(
    jacp: np.ndarray,
    jacr: np.ndarray,
    pos: np.ndarray,
    xmat: np.ndarray,
    dof: np.ndarray,
    T: np.ndarray,
    q: np.ndarray,
    B: np.ndarray,
    weights: np.ndarray,
    dq: np.ndarray,
) -> tuple[float, float, float]:
    """The step (module docstring) at ``q`` (8,), written into ``dq`` (8,); returns the site's
    position error (metres) and rotation error (radians) at ``q``, and the step's largest
    component ``max |dq|``.

    Args:
        jacp, jacr: (3, nv) world-aligned Jacobians of the site at ``q``.
        pos, xmat: (3,) site position and (9,) row-major rotation, world frame.
        dof: (8,) dof addresses of the whole-body joints (columns of the Jacobians).
        T: (4, 4) target pose of the site, world frame.
        B: (5, 8) rows LOWER, UPPER, GAIN, Q_REF, POSTURE_COST2 (squared posture costs).
        weights: (2,) orientation cost (metres a radian), frame damping.
    """
    E = np.empty((3, 3))  # R_target R', R = xmat (3, 3) row-major
    for a in range(3):
        for b in range(3):
            E[a, b] = T[a, 0] * xmat[3 * b] + T[a, 1] * xmat[3 * b + 1] + T[a, 2] * xmat[3 * b + 2]
    r = np.empty(6)
    r[:3] = T[:3, 3] - pos
    phi = rotation_log(E)
    r[3:] = phi
    Jinv = right_jacobian_inverse(phi)
    n = dof.shape[0]
    A = np.empty((6, n))
    for a in range(n):
        for k in range(3):
            A[k, a] = jacp[k, dof[a]]
            A[3 + k, a] = (
                Jinv[k, 0] * jacr[0, dof[a]]
                + Jinv[k, 1] * jacr[1, dof[a]]
                + Jinv[k, 2] * jacr[2, dof[a]]
            )
    w2 = np.ones(6)
    w2[3:] = weights[0] ** 2
    mu = weights[1] * np.sum(w2 * r * r)
    H = np.empty((n, n))
    c = np.empty(n)
    lo = np.empty(n)
    hi = np.empty(n)
    for a in range(n):
        for e in range(a, n):
            h = 0.0
            for k in range(6):
                h += w2[k] * A[k, a] * A[k, e]
            H[a, e] = H[e, a] = h
        g = 0.0
        for k in range(6):
            g -= w2[k] * A[k, a] * r[k]
        c[a] = g - B[POSTURE_COST2, a] * (B[Q_REF, a] - q[a])
        H[a, a] += B[POSTURE_COST2, a] + mu + 1e-12
        lo[a] = B[GAIN, a] * (B[LOWER, a] - q[a])
        hi[a] = max(B[GAIN, a] * (B[UPPER, a] - q[a]), lo[a])
    box_qp(H, c, lo, hi, dq)
    pos_err = math.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2)
    return pos_err, math.sqrt(phi[0] ** 2 + phi[1] ** 2 + phi[2] ** 2), np.max(np.abs(dq))
