"""Compiled (numba) inner loops of the hot paths, each one the scalar form of a vectorised numpy
algorithm documented where it is used.

The equilibrium solve spends its time in a few iterations over many small, independent problems:
trilinear lookups of a signed distance grid (elastic-foundation contact,
:class:`kneeflow.geometry.SignedDistanceGrid`), Eberly's Newton iteration for the closest point
on an ellipse or ellipsoid and OpenSim's damped Gauss-Newton for an ellipsoid's tangent points
(:mod:`kneeflow.ms.wrapping`). Vectorised numpy runs those iterations in lock step over masked
arrays, paying a dozen array operations per step for problems that need a handful of flops; here
each problem runs its own loop. The arithmetic is that of the numpy code, in the same order
(no fast-math), so the trilinear lookup returns the same bits; the iterations agree to round-off.

Kernels are compiled on first use and cached on disk beside this module (``cache=True``), single
threaded (a rule's ``threads`` stay the BLAS threads).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@njit(**_JIT)
def trilinear_lookup(values: np.ndarray, shape: np.ndarray, origin: np.ndarray, spacing: float,
                     points: np.ndarray, want_gradient: bool):
    """Trilinear interpolation of a grid ``values`` (flat, C order of ``shape``; node (i, j, k) at
    ``origin + spacing (i, j, k)``) at ``points`` (n, 3); outside the grid the value at the nearest
    grid point plus the distance to the grid. Returns the values (n,) and, if ``want_gradient``,
    their derivative (n, 3) (else an empty (0, 3) array)."""
    n = points.shape[0]
    out = np.empty(n)
    grad = np.empty((n if want_gradient else 0, 3))
    inv = 1.0 / spacing
    nx, ny, nz = shape[0], shape[1], shape[2]
    sx, sy = ny * nz, nz
    u = np.empty(3)
    f = np.empty(3)
    i0 = np.empty(3, dtype=np.int64)
    upper = np.empty(3)
    upper[0], upper[1], upper[2] = nx - 1, ny - 1, nz - 1
    b = np.empty(3)
    for p in range(n):
        for a in range(3):
            u[a] = (points[p, a] - origin[a]) * inv
            c = u[a]
            if c < 0.0:
                c = 0.0
            elif c > upper[a]:
                c = upper[a]
            b[a] = u[a] - c
            k = int(c)
            if k > int(upper[a]) - 1:
                k = int(upper[a]) - 1
            i0[a] = k
            f[a] = c - k
        # (x^2 + z^2) + y^2: the order numpy's einsum sums the three squares in
        outside_m = np.sqrt((b[0] * b[0] + b[2] * b[2]) + b[1] * b[1]) * spacing
        flat = (i0[0] * ny + i0[1]) * nz + i0[2]
        c000, c001 = values[flat], values[flat + 1]
        c010, c011 = values[flat + sy], values[flat + sy + 1]
        c100, c101 = values[flat + sx], values[flat + sx + 1]
        c110, c111 = values[flat + sx + sy], values[flat + sx + sy + 1]
        fx, fy, fz = f[0], f[1], f[2]
        c00 = c000 + fx * (c100 - c000)
        c01 = c001 + fx * (c101 - c001)
        c10 = c010 + fx * (c110 - c010)
        c11 = c011 + fx * (c111 - c011)
        c0 = c00 + fy * (c10 - c00)
        c1 = c01 + fy * (c11 - c01)
        out[p] = c0 + fz * (c1 - c0) + outside_m
        if want_gradient:
            d0 = (c100 - c000) + fy * ((c110 - c010) - (c100 - c000))
            d1 = (c101 - c001) + fy * ((c111 - c011) - (c101 - c001))
            gy0, gy1 = c10 - c00, c11 - c01
            grad[p, 0] = (d0 + fz * (d1 - d0)) / spacing
            grad[p, 1] = (gy0 + fz * (gy1 - gy0)) / spacing
            grad[p, 2] = (c1 - c0) / spacing
    return out, grad


@njit(**_JIT)
def _cubic_bspline_weights(t: float, w: np.ndarray, dw: np.ndarray, ddw: np.ndarray) -> None:
    """The uniform cubic B-spline's four weights at fraction ``t`` in [0, 1] of a cell (nodes
    i-1 .. i+2) and their first and second derivatives in t (de Boor 1978, *A Practical Guide to
    Splines*, ch. IX)."""
    s = 1.0 - t
    w[0] = s * s * s / 6.0
    w[1] = (3.0 * t * t * t - 6.0 * t * t + 4.0) / 6.0
    w[2] = (-3.0 * t * t * t + 3.0 * t * t + 3.0 * t + 1.0) / 6.0
    w[3] = t * t * t / 6.0
    dw[0] = -0.5 * s * s
    dw[1] = 0.5 * (3.0 * t * t - 4.0 * t)
    dw[2] = 0.5 * (-3.0 * t * t + 2.0 * t + 1.0)
    dw[3] = 0.5 * t * t
    ddw[0] = s
    ddw[1] = 3.0 * t - 2.0
    ddw[2] = 1.0 - 3.0 * t
    ddw[3] = t


@njit(**_JIT)
def tricubic_bspline_lookup(coefficients: np.ndarray, shape: np.ndarray, origin: np.ndarray, spacing: float,
                            points: np.ndarray, derivatives: int):
    """A tricubic B-spline (C2) at ``points`` (n, 3): ``coefficients`` (flat, C order of ``shape``,
    node (i, j, k) at ``origin + spacing (i, j, k)``) are the spline's (e.g. from
    ``scipy.ndimage.spline_filter(values, 3)``, so that it interpolates the node values). A point
    is clamped to the region whose 4 x 4 x 4 stencil lies inside the grid (one cell in from each
    face) and gets the clamped value plus its distance to that region (the field stays
    continuous; the derivatives there are those at the clamped point). Returns the values (n,),
    with ``derivatives`` >= 1 the gradient (n, 3) and with 2 the Hessian (n, 3, 3) (else empty)."""
    n = points.shape[0]
    out = np.empty(n)
    grad = np.zeros((n if derivatives >= 1 else 0, 3))
    hess = np.zeros((n if derivatives >= 2 else 0, 3, 3))
    inv = 1.0 / spacing
    ny, nz = shape[1], shape[2]
    w = np.empty((3, 4))
    dw = np.empty((3, 4))
    ddw = np.empty((3, 4))
    i0 = np.empty(3, dtype=np.int64)
    for p in range(n):
        outside = 0.0
        for a in range(3):
            u = (points[p, a] - origin[a]) * inv
            high = float(shape[a] - 2)
            c = min(max(u, 1.0), high)
            outside += (u - c) * (u - c)
            k = min(int(c), shape[a] - 3)
            i0[a] = k - 1
            _cubic_bspline_weights(c - k, w[a], dw[a], ddw[a])
        value = 0.0
        gx = gy = gz = 0.0
        hxx = hxy = hxz = hyy = hyz = hzz = 0.0
        for a in range(4):
            for b in range(4):
                row = ((i0[0] + a) * ny + (i0[1] + b)) * nz + i0[2]
                s0 = s1 = s2 = 0.0
                for c3 in range(4):
                    coefficient = coefficients[row + c3]
                    s0 += w[2, c3] * coefficient
                    s1 += dw[2, c3] * coefficient
                    s2 += ddw[2, c3] * coefficient
                wa, wb = w[0, a], w[1, b]
                value += wa * wb * s0
                if derivatives >= 1:
                    gx += dw[0, a] * wb * s0
                    gy += wa * dw[1, b] * s0
                    gz += wa * wb * s1
                if derivatives >= 2:
                    hxx += ddw[0, a] * wb * s0
                    hyy += wa * ddw[1, b] * s0
                    hzz += wa * wb * s2
                    hxy += dw[0, a] * dw[1, b] * s0
                    hxz += dw[0, a] * wb * s1
                    hyz += wa * dw[1, b] * s1
        out[p] = value + np.sqrt(outside) * spacing
        if derivatives >= 1:
            grad[p, 0], grad[p, 1], grad[p, 2] = gx * inv, gy * inv, gz * inv
        if derivatives >= 2:
            i2 = inv * inv
            hess[p, 0, 0], hess[p, 1, 1], hess[p, 2, 2] = hxx * i2, hyy * i2, hzz * i2
            hess[p, 0, 1] = hess[p, 1, 0] = hxy * i2
            hess[p, 0, 2] = hess[p, 2, 0] = hxz * i2
            hess[p, 1, 2] = hess[p, 2, 1] = hyz * i2
    return out, grad, hess


@njit(**_JIT)
def _eberly_factors(a2, b2, c2, wa, wb, wc, three, t):
    """Eberly's Newton iteration from ``t`` on f(t) = prod_i (t + a_i^2)^2 - sum_i w_i
    prod_{j != i} (t + a_j^2)^2 (a_i^2 = a2, b2, c2; w_i = a_i^2 u_i^2; two axes unless
    ``three``): at most 64 steps, stop when |f| < 1e-9. Returns the factors t + a_i^2 of the last
    evaluation (R = 0 with two axes) and whether it stopped on |f|."""
    P = Q = R = np.nan
    for _ in range(64):
        if three:
            P, Q, R = t + a2, t + b2, t + c2
            P2, Q2, R2 = P * P, Q * Q, R * R
            fv = P2 * Q2 * R2 - wa * Q2 * R2 - wb * P2 * R2 - wc * P2 * Q2
        else:
            P, Q, R = t + a2, t + b2, 0.0
            P2, Q2 = P * P, Q * Q
            fv = P2 * Q2 - wa * Q2 - wb * P2
        if abs(fv) < 1e-9:
            return P, Q, R, True
        if three:
            PQ, PR, QR = P * Q, P * R, Q * R
            PQR = PQ * R
            fp = 2.0 * (PQR * (QR + PR + PQ) - wa * QR * (Q + R) - wb * PR * (P + R) - wc * PQ * (P + Q))
        else:
            fp = 2.0 * (P * Q * (P + Q) - wa * Q - wb * P)
        t = t - fv / fp
    return P, Q, R, False


@njit(**_JIT)
def _tangent_residuals(R, d1, P, A2, VS, V4, E):
    """calcTangentPoint's four residuals into ``E`` (4,), returns their sum of squares."""
    nr0, nr1, nr2 = 2.0 * R[0] / A2[0], 2.0 * R[1] / A2[1], 2.0 * R[2] / A2[2]
    E[0] = VS[0] * R[0] + VS[1] * R[1] + VS[2] * R[2] + V4
    E[1] = -1.0 + R[0] * R[0] / A2[0] + R[1] * R[1] / A2[1] + R[2] * R[2] / A2[2]
    E[2] = nr0 * R[0] + nr1 * R[1] + nr2 * R[2] + d1
    E[3] = nr0 * P[0] + nr1 * P[1] + nr2 * P[2] + d1
    return E[0] * E[0] + E[1] * E[1] + E[2] * E[2] + E[3] * E[3]


@njit(**_JIT)
def _solve4(M, b, x):
    """x = M^-1 b for a 4 x 4 system (Gaussian elimination, partial pivoting); ``M`` and ``b``
    are overwritten. A column without a nonzero pivot gets x = 0: for the symmetric damped
    normal matrices solved here such a column is a zero row and column, and that is the
    pseudo-inverse's answer."""
    null = np.zeros(4, dtype=np.bool_)
    for c in range(4):
        piv = c
        for r in range(c + 1, 4):
            if abs(M[r, c]) > abs(M[piv, c]):
                piv = r
        if M[piv, c] == 0.0:
            null[c] = True
            continue
        if piv != c:
            for k in range(4):
                M[c, k], M[piv, k] = M[piv, k], M[c, k]
            b[c], b[piv] = b[piv], b[c]
        for r in range(c + 1, 4):
            m = M[r, c] / M[c, c]
            for k in range(c, 4):
                M[r, k] -= m * M[c, k]
            b[r] -= m * b[c]
    for c in range(3, -1, -1):
        if null[c]:
            x[c] = 0.0
            continue
        s = b[c]
        for k in range(c + 1, 4):
            s -= M[c, k] * x[k]
        x[c] = s / M[c, c]


@njit(**_JIT)
def _advance(R, d1, step, factor):
    """R += factor step[:3] in place; returns d1 + factor step[3]."""
    for i in range(3):
        R[i] = R[i] + step[i] * factor
    return d1 + step[3] * factor


@njit(**_JIT)
def ellipsoid_tangent_points(R: np.ndarray, P: np.ndarray, A2: np.ndarray, VS: np.ndarray, V4: np.ndarray,
                             p1m: np.ndarray, tiny: float) -> np.ndarray:
    """OpenSim's ``WrapEllipsoid::calcTangentPoint`` damped Gauss-Newton for each row: start
    points ``R`` (m, 3), end points ``P``, squared radii ``A2``, wrapping planes VS . x + V4 = 0,
    unit directions ``p1m`` of the end points; all normalised coordinates. Four residuals (in the
    plane, on the surface, the two tangency conditions); damping alpha from 0.01, x4 while the
    residual grows, /8 after, then step doubling while it falls; to ssq <= ``tiny`` or 50 outer
    iterations. Returns the tangent points (m, 3)."""
    m = R.shape[0]
    out = R.copy()
    E = np.empty(4)
    Et = np.empty(4)
    D = np.zeros((4, 4))
    D2 = np.empty((4, 4))
    M = np.empty((4, 4))
    vvec = np.empty(4)
    rhs = np.empty(4)
    sol = np.empty(4)
    vt = np.empty(4)
    Rn = np.empty(3)
    for k in range(m):
        r = out[k]
        p, a2, vs, v4 = P[k], A2[k], VS[k], V4[k]
        d1 = -(2.0 * r[0] / a2[0] * r[0] + 2.0 * r[1] / a2[1] * r[1] + 2.0 * r[2] / a2[2] * r[2])
        ssq = _tangent_residuals(r, d1, p, a2, vs, v4, E)
        ssqo = ssq
        alpha = 0.01
        nit = 0
        while ssq > tiny and nit < 50:
            nit += 1
            for i in range(3):
                D[i, 0] = vs[i]
                D[i, 1] = 2.0 * r[i] / a2[i]
                D[i, 2] = 2.0 * (2.0 * r[i]) / a2[i]
                D[i, 3] = 2.0 * p[i] / a2[i]
            D[3, 0], D[3, 1], D[3, 2], D[3, 3] = 0.0, 0.0, 1.0, 1.0
            dv0, dv1, dv2 = p[0] - r[0], p[1] - r[1], p[2] - r[2]
            size = np.sqrt(dv0 * dv0 + dv1 * dv1 + dv2 * dv2)
            pcos = dv0 / size * p1m[k, 0] + dv1 / size * p1m[k, 1] + dv2 / size * p1m[k, 2]
            dd = 1.0 - pcos ** 100 if pcos > 0.1 else 1.0
            for i in range(4):
                s = 0.0
                for j in range(4):
                    s += D[i, j] * E[j]
                vvec[i] = -s
                for j in range(4):
                    s2 = 0.0
                    for l in range(4):
                        s2 += D[i, l] * D[j, l]
                    D2[i, j] = s2
            for i in range(3):
                Rn[i] = r[i]
            d1n = d1
            for i in range(4):
                vt[i] = 0.0
            nit2 = 0
            while ssq >= ssqo and nit2 < 1000:
                for i in range(4):
                    for j in range(4):
                        M[i, j] = D2[i, j]
                    M[i, i] = D2[i, i] * (1.0 + alpha)
                    rhs[i] = vvec[i]
                _solve4(M, rhs, sol)
                for i in range(4):
                    vt[i] = dd * sol[i] / 16.0
                d1n = _advance(Rn, d1n, vt, 1.0)
                ssqo, ssq = ssq, _tangent_residuals(Rn, d1n, p, a2, vs, v4, Et)
                alpha = alpha * 4.0
                nit2 += 1
            alpha = alpha / 8.0
            fakt = 0.5
            nit2 = 0
            while ssq <= ssqo and nit2 < 1000:
                fakt = fakt * 2.0
                d1n = _advance(Rn, d1n, vt, fakt)
                ssqo, ssq = ssq, _tangent_residuals(Rn, d1n, p, a2, vs, v4, Et)
                nit2 += 1
            for i in range(3):
                r[i] = Rn[i] - vt[i] * fakt
            d1 = d1n - vt[3] * fakt
            ssq = _tangent_residuals(r, d1, p, a2, vs, v4, E)
            ssqo = ssq
    return out


@njit(**_JIT)
def polyline_lengths(rotations: np.ndarray, translations: np.ndarray, local: np.ndarray, body_index: np.ndarray,
                     valid: np.ndarray, constant_m: np.ndarray) -> np.ndarray:
    """Lengths (m, n) of n polylines through body-fixed points at m poses: point j of path i is
    ``local[i, j]`` (m) in body ``body_index[i, j]``, whose pose s is ``rotations[b, s]`` (3, 3),
    ``translations[b, s]`` (3,); the segments with ``valid[i, j]`` (n, k - 1) count, plus
    ``constant_m[i]`` (:class:`kneeflow.knee.fastpaths.FrozenPaths`)."""
    nb, m = rotations.shape[0], rotations.shape[1]
    n, k = local.shape[0], local.shape[1]
    out = np.empty((m, n))
    for s in range(m):
        for i in range(n):
            total = 0.0
            px = py = pz = 0.0
            for j in range(k):
                b = body_index[i, j]
                R = rotations[b, s]
                t = translations[b, s]
                x, y, z = local[i, j, 0], local[i, j, 1], local[i, j, 2]
                gx = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
                gy = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
                gz = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
                if j > 0 and valid[i, j - 1]:
                    dx, dy, dz = gx - px, gy - py, gz - pz
                    total += np.sqrt(dx * dx + dy * dy + dz * dz)
                px, py, pz = gx, gy, gz
            out[s, i] = total + constant_m[i]
    return out


@njit(**_JIT)
def _horner(c: np.ndarray, u: float) -> float:
    out = c[c.shape[0] - 1]
    for k in range(c.shape[0] - 2, -1, -1):
        out = out * u + c[k]
    return out


@njit(**_JIT)
def bezier_locate(cx: np.ndarray, dcx: np.ndarray, ends: np.ndarray, x: np.ndarray):
    """Section index and Bezier parameter u with x(u) = x for each x inside the domain of a chain
    of quintic Bezier sections (power coefficients ``cx`` (S, 6) of x(u), ``dcx`` (S, 5) of
    dx/du, section ends ``ends`` (S,)): 10 bisection steps, then 8 safeguarded Newton steps, then
    the best of u and the bracket ends
    (:meth:`kneeflow.ms.muscle_model.SmoothSegmentedCurve._locate`)."""
    n = x.shape[0]
    S = ends.shape[0]
    index = np.empty(n, dtype=np.int64)
    u_out = np.empty(n)
    for p in range(n):
        xp = x[p]
        i = 0
        while i < S and ends[i] <= xp:          # searchsorted(ends, x, side="right")
            i += 1
        if i > S - 1:
            i = S - 1
        c, dc = cx[i], dcx[i]
        lo, hi = 0.0, 1.0
        for _ in range(10):
            mid = 0.5 * (lo + hi)
            if _horner(c, mid) < xp:
                lo = mid
            else:
                hi = mid
        u = 0.5 * (lo + hi)
        for _ in range(8):
            f = _horner(c, u) - xp
            df = _horner(dc, u)
            if f < 0:
                lo = u
            if f > 0:
                hi = u
            step = f / df if df > 0 else 0.0
            un = u - step
            if not ((un >= lo) and (un <= hi)) or df <= 0:
                u = 0.5 * (lo + hi)
            else:
                u = un
        best = u
        fbest = abs(_horner(c, u) - xp)
        fc = abs(_horner(c, lo) - xp)
        if fc < fbest:
            best, fbest = lo, fc
        fc = abs(_horner(c, hi) - xp)
        if fc < fbest:
            best, fbest = hi, fc
        index[p] = i
        u_out[p] = best
    return index, u_out


# ---------------------------------------------------------------------------------------------
# closest points on an ellipsoid (WrapEllipsoid::findClosestPoint; ``roundoff`` is
# kneeflow.ms.wrapping.ROUNDOFF_ERROR)
# ---------------------------------------------------------------------------------------------


@njit(**_JIT)
def _closest_point_to_ellipse(a, b, u, v, roundoff):
    """WrapEllipsoid::closestPointToEllipse: closest point (x, y) of (x/a)^2 + (y/b)^2 = 1 to (u, v)."""
    a2, b2 = a * a, b * b
    near_x = abs(u) <= roundoff
    near_y = abs(v) <= roundoff
    if near_x and near_y:
        if a < b:
            return (-a if u < 0.0 else a), v
        return u, (-b if v < 0.0 else b)
    if near_x:
        if a >= b or abs(v) >= b - a2 / b:
            return u, (b if v >= 0.0 else -b)
        y = b2 * v / (b2 - a2)
        ydb = y / b
        return a * np.sqrt(abs(1.0 - ydb * ydb)), y
    if near_y:
        if b >= a or abs(u) >= a - b2 / a:
            return (a if u >= 0.0 else -a), v
        x = a2 * u / (a2 - b2)
        xda = x / a
        return x, b * np.sqrt(abs(1.0 - xda * xda))
    inside = (u / a) ** 2 + (v / b) ** 2 < 1.0
    t = 0.0 if inside else max(a, b) * np.sqrt(u * u + v * v)
    P, Q, _, _ = _eberly_factors(a2, b2, 0.0, a2 * u * u, b2 * v * v, 0.0, False, t)
    return a2 * u / P, b2 * v / Q


@njit(**_JIT)
def _ellipsoid_closest_point(a, dims, p, spec, out, roundoff):
    """Closest point ``out`` (3,) on (x/a0)^2 + (y/a1)^2 + (z/a2)^2 = 1 to ``p``: OpenSim's 2-D
    reduction to the cross-section normal to axis ``spec`` (0-2) when given, else (``spec`` -1)
    where a coordinate is within ``roundoff`` of zero (the cross-section with the smallest sum of
    ``dims`` over its two axes), else Eberly's 3-D Newton iteration. Returns False (``out``
    untouched) where that does not converge in 64 steps."""
    if spec < 0:
        best = np.inf
        for i in range(3):
            if abs(p[i]) <= roundoff:
                s = dims[(i + 1) % 3] + dims[(i + 2) % 3]
                if best > s:
                    spec, best = i, s
    if spec >= 0:
        ia, ib = (spec + 1) % 3, (spec + 2) % 3
        xa, xb = _closest_point_to_ellipse(a[ia], a[ib], p[ia], p[ib], roundoff)
        out[spec], out[ia], out[ib] = p[spec], xa, xb
        return True
    u, v, w = p[0], p[1], p[2]
    A0, B0, C0 = a[0], a[1], a[2]
    a2, b2, c2 = A0 * A0, B0 * B0, C0 * C0
    wa, wb, wc = a2 * u * u, b2 * v * v, c2 * w * w
    inside = (u / A0) ** 2 + (v / B0) ** 2 + (w / C0) ** 2 < 1.0
    t = 0.0 if inside else max(max(A0, B0), C0) * np.sqrt(u * u + v * v + w * w)
    P, Q, R, converged = _eberly_factors(a2, b2, c2, wa, wb, wc, True, t)
    if converged:
        out[0], out[1], out[2] = a2 * u / P, b2 * v / Q, c2 * w / R
    return converged


@njit(**_JIT)
def ellipsoid_closest_points(radii: np.ndarray, dims: np.ndarray, points: np.ndarray, spec: np.ndarray,
                             out: np.ndarray, roundoff: float) -> None:
    """:func:`_ellipsoid_closest_point` for each row (radii, dims, points, ``out`` (n, 3); ``spec``
    (n,) the forced cross-section or -1); rows that do not converge keep ``out``'s value."""
    for r in range(points.shape[0]):
        _ellipsoid_closest_point(radii[r], dims[r], points[r], spec[r], out[r], roundoff)


@njit(**_JIT)
def ellipsoid_fan_direction(r1: np.ndarray, r1r2: np.ndarray, radii: np.ndarray, fallback: np.ndarray,
                            samples: int, roundoff: float) -> np.ndarray:
    """The hybrid wrap method's "fan" (``WrapEllipsoid::wrapLine``): for each chord r1 -> r1 + r1r2
    (m, 3; normalised coordinates, radii (m, 3)), the unit mean of the unit directions from the
    chord samples t = 1/N .. (N - 2)/N (N = ``samples``) to their closest points on the
    ellipsoid; a sample whose closest point does not converge keeps the previous sample's
    (``fallback`` (m, 3) for the first)."""
    m = r1.shape[0]
    out = np.zeros((m, 3))
    sv = np.empty(3)
    c = np.empty(3)
    for k in range(m):
        c[0], c[1], c[2] = fallback[k, 0], fallback[k, 1], fallback[k, 2]
        s0 = s1 = s2 = 0.0
        for j in range(1, samples - 1):
            t = j / samples
            for i in range(3):
                sv[i] = r1[k, i] + t * r1r2[k, i]
            _ellipsoid_closest_point(radii[k], radii[k], sv, -1, c, roundoff)
            d0, d1, d2 = c[0] - sv[0], c[1] - sv[1], c[2] - sv[2]
            size = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if size > 0.0:
                s0 += d0 / size
                s1 += d1 / size
                s2 += d2 / size
        size = np.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
        if size > 0.0:
            out[k, 0], out[k, 1], out[k, 2] = s0 / size, s1 / size, s2 / size
    return out


def warm_up() -> None:
    """Load (or, on a first run or after an edit of this file, compile) every kernel, so that the
    first evaluation of a timed run does not pay for it."""
    one = np.ones((1, 3))
    trilinear_lookup(np.zeros(8), np.array([2, 2, 2], dtype=np.int64), np.zeros(3), 1.0, np.zeros((1, 3)), True)
    tricubic_bspline_lookup(np.zeros(64), np.array([4, 4, 4], dtype=np.int64), np.zeros(3), 1.0, np.ones((1, 3)), 2)
    ellipsoid_closest_points(one, one, one * 2.0, np.array([-1], dtype=np.int64), np.zeros((1, 3)), 2e-13)
    ellipsoid_tangent_points(one * 2.0, one, one, one, np.ones(1), one / np.sqrt(3.0), 1e-8)
    ellipsoid_fan_direction(one * 2.0, -one, one, one, 4, 2e-13)
    bezier_locate(np.ones((1, 6)), np.ones((1, 5)), np.ones(1), np.ones(1))
    polyline_lengths(np.ones((1, 1, 3, 3)), np.ones((1, 1, 3)), np.ones((1, 2, 3)), np.zeros((1, 2), dtype=np.int64),
                     np.ones((1, 1), dtype=np.bool_), np.zeros(1))
