"""The relaxation dn/dt = -div J, J = -eta (beta |grad n|^2 - 1) grad n where
|grad n| > s_c (Eq. J), as a conservative face-flux stencil, double-buffered.

Fluxes live on the faces between two sites. The gradient on a face is the normal
difference plus the transverse gradient averaged over the face's two sites (without
it heaps relax into diamonds). Each site gathers its four faces; a face computed
from either side is the same expression on the same values, so no atomics are
needed and mass is conserved to round-off.

dt adapts to the steepest face: eta*dt = c / (4 max(3 beta s_max^2 - 1, 2)). With
c <= 3 every update is a convex combination of a site and its neighbours (the
weights are eta (beta g^2 - 1) dt), so n stays >= 0 and the maximum never rises.

One iteration is two passes: the largest face slope s_max of each replica, then
the update. A replica whose s_max <= s_c + tolerance is relaxed: from then on its
field is only copied, so when it stops does not depend on how many iterations are
fused into one launch or on the other replicas of a batch. The host looks at the
``done`` flags only between launches.
"""
import taichi as ti

from .lattice import ARR1, ARR2, ARR3, down, up


@ti.func
def face_x(n: ti.template(), r, i, j, ip, jp, jm, beta, sc2):
    """(beta g^2 - 1) g_normal on the face between (i, j) and (ip, j), or 0 below s_c; and g^2."""
    gn = n[r, ip, j] - n[r, i, j]
    gt = 0.25 * ((n[r, i, jp] - n[r, i, jm]) + (n[r, ip, jp] - n[r, ip, jm]))
    g2 = gn * gn + gt * gt
    f = 0.0
    if g2 > sc2:
        f = (beta * g2 - 1.0) * gn
    return f, g2


@ti.func
def face_y(n: ti.template(), r, i, j, jp, ip, im, beta, sc2):
    """The same on the face between (i, j) and (i, jp)."""
    gn = n[r, i, jp] - n[r, i, j]
    gt = 0.25 * ((n[r, ip, j] - n[r, im, j]) + (n[r, ip, jp] - n[r, im, jp]))
    g2 = gn * gn + gt * gt
    f = 0.0
    if g2 > sc2:
        f = (beta * g2 - 1.0) * gn
    return f, g2


@ti.func
def site_slope2(src: ti.template(), r, i, j, beta, sc2):
    """The larger g^2 of the site's east and north faces (each face is counted once)."""
    N = src.shape[1]
    M = src.shape[2]
    ip = up(i, N)
    im = down(i, N)
    jp = up(j, M)
    jm = down(j, M)
    _fe, ge = face_x(src, r, i, j, ip, jp, jm, beta, sc2)
    _fn, gn = face_y(src, r, i, j, jp, ip, im, beta, sc2)
    return ti.max(ge, gn)


@ti.func
def site_update(src: ti.template(), dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(),
                r, i, j, beta, sc2, c, compensated: ti.template()):
    N = src.shape[1]
    M = src.shape[2]
    ip = up(i, N)
    im = down(i, N)
    jp = up(j, M)
    jm = down(j, M)
    fe, _ge = face_x(src, r, i, j, ip, jp, jm, beta, sc2)
    fw, _gw = face_x(src, r, im, j, i, jp, jm, beta, sc2)
    fn, _gn = face_y(src, r, i, j, jp, ip, im, beta, sc2)
    fs, _gs = face_y(src, r, i, jm, j, ip, im, beta, sc2)
    d = c * ((fe - fw) + (fn - fs))
    if ti.static(compensated):
        # Fast2Sum: carry what the sum loses to rounding into the next iteration
        hi = src[r, i, j]
        y = lo_src[r, i, j] + d
        s = hi + y
        lo_dst[r, i, j] = y - (s - hi)
        dst[r, i, j] = s
    else:
        dst[r, i, j] = src[r, i, j] + d


@ti.func
def max_slope2(src: ti.template(), smax2: ti.template(), done: ti.template(), p: ti.template(),
               rows: ti.template(), beta: float, sc2: float):
    R, N, M = src.shape[0], src.shape[1], src.shape[2]
    if ti.static(rows):
        for r, i in ti.ndrange(R, N):
            if done[r] == 0:
                local = 0.0
                for j in range(M):
                    local = ti.max(local, site_slope2(src, r, i, j, beta, sc2))
                ti.atomic_max(smax2[p, r], local)
    else:
        for r, i, j in ti.ndrange(R, N, M):
            if done[r] == 0:
                ti.atomic_max(smax2[p, r], site_slope2(src, r, i, j, beta, sc2))


@ti.func
def copy_site(src: ti.template(), dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(),
              r, i, j, compensated: ti.template()):
    dst[r, i, j] = src[r, i, j]
    if ti.static(compensated):
        lo_dst[r, i, j] = lo_src[r, i, j]


@ti.func
def step_factor(s2, beta, safety):
    """eta*dt = c / (4 max(3 beta s_max^2 - 1, 2))."""
    return safety / (4.0 * ti.max(3.0 * beta * s2 - 1.0, 2.0))


@ti.func
def update(src: ti.template(), dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(),
           smax2: ti.template(), done: ti.template(),
           iters: ti.template(), last2: ti.template(), p: ti.template(), rows: ti.template(),
           beta: float, sc2: float, thr2: float, safety: float, compensated: ti.template()):
    R, N, M = src.shape[0], src.shape[1], src.shape[2]
    for r in range(R):      # bookkeeping; the loops below do not read what this writes
        s2 = smax2[p, r]
        if done[r] == 0:
            last2[r] = s2
            if s2 > thr2:
                iters[r] += 1
        done[r] = 1 if s2 <= thr2 else 0
        smax2[1 - p, r] = 0.0
    if ti.static(rows):
        for r, i in ti.ndrange(R, N):
            s2 = smax2[p, r]
            c = step_factor(s2, beta, safety)
            for j in range(M):
                if s2 <= thr2:
                    copy_site(src, dst, lo_src, lo_dst, r, i, j, compensated)
                else:
                    site_update(src, dst, lo_src, lo_dst, r, i, j, beta, sc2, c, compensated)
    else:
        for r, i, j in ti.ndrange(R, N, M):
            s2 = smax2[p, r]
            if s2 <= thr2:
                copy_site(src, dst, lo_src, lo_dst, r, i, j, compensated)
            else:
                site_update(src, dst, lo_src, lo_dst, r, i, j, beta, sc2, step_factor(s2, beta, safety),
                            compensated)


@ti.kernel
def reset(smax2: ARR2, done: ARR1, iters: ARR1, last2: ARR1):
    for p, r in ti.ndrange(smax2.shape[0], smax2.shape[1]):
        smax2[p, r] = 0.0
    for r in range(done.shape[0]):
        done[r] = 0
        iters[r] = 0
        last2[r] = 0.0


@ti.kernel
def relax_block(a: ARR3, b: ARR3, lo_a: ARR3, lo_b: ARR3, smax2: ARR2, done: ARR1, iters: ARR1, last2: ARR1,
                K: ti.template(), rows: ti.template(), beta: float, sc2: float, thr2: float, safety: float,
                compensated: ti.template()):
    """K iterations in one launch, a -> b -> a -> ...; K even leaves the result in ``a``.

    compensated: carry each site's rounding remainder in lo_a/lo_b (compensated
    summation), so float32 mass drifts by round-off of the fluxes, not of the heights.
    """
    for t in ti.static(range(K)):
        if ti.static(t % 2 == 0):
            max_slope2(a, smax2, done, 0, rows, beta, sc2)
            update(a, b, lo_a, lo_b, smax2, done, iters, last2, 0, rows, beta, sc2, thr2, safety, compensated)
        else:
            max_slope2(b, smax2, done, 1, rows, beta, sc2)
            update(b, a, lo_b, lo_a, smax2, done, iters, last2, 1, rows, beta, sc2, thr2, safety, compensated)


@ti.kernel
def clear(a: ARR3):
    for r, i, j in ti.ndrange(a.shape[0], a.shape[1], a.shape[2]):
        a[r, i, j] = 0.0
