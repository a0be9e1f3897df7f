"""n_T, "the altitude of the nearest peak" (Eq. mass), by the three rules of DESIGN 1.1.

nearest  the height of the nearest local maximum (8-neighbour, plateaus included) by
         Euclidean distance on the torus; ties go to the higher peak; n_T >= n.
         Found exactly by searching square rings of growing radius until no ring can
         hold a nearer maximum, so the cost per site grows with its distance to a peak.
window   the largest n in the square of half-width r around the site.
ascent   each site points to its highest strictly higher neighbour (ties: the first in
         row-major neighbour order); pointer jumping p <- p[p] gives every site its top.
One site per loop index in every layout; ``layout`` (kernels.lattice) says whether the
loop runs on the thread pool.
"""
import taichi as ti

from .lattice import ARR3, NEIGHBOURS, is_local_max, loop_chunks, wrap

# the four sides of the square ring of radius rho, walked by t = 0 .. 2*rho:
# (dx, dy) = (cx_r*rho + cx_t*t, cy_r*rho + cy_t*t)
RING_SIDES = ((-1, 1, -1, 0), (-1, 1, 1, 0), (-1, 0, -1, 1), (1, 0, -1, 1))


@ti.kernel
def mark_local_maxima(n: ARR3, peak: ARR3, layout: ti.template()):
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for r, i, j in ti.ndrange(n.shape[0], n.shape[1], n.shape[2]):
        peak[r, i, j] = ti.i8(1) if is_local_max(n, r, i, j) else ti.i8(0)


@ti.kernel
def nearest_peak_height(n: ARR3, peak: ARR3, nT: ARR3, layout: ti.template()):
    N = n.shape[1]
    M = n.shape[2]
    max_rho = ti.max(N, M)
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for r, i, j in ti.ndrange(n.shape[0], n.shape[1], n.shape[2]):
        best_d2 = 2 * max_rho * max_rho + 1
        best_h = n[r, i, j]
        rho = 0
        while rho <= max_rho and rho * rho <= best_d2:
            for t in range(2 * rho + 1):
                for cx_r, cx_t, cy_r, cy_t in ti.static(RING_SIDES):
                    dx = cx_r * rho + cx_t * t
                    dy = cy_r * rho + cy_t * t
                    a = wrap(i + dx, N)
                    b = wrap(j + dy, M)
                    if peak[r, a, b] == 1:
                        d2 = dx * dx + dy * dy
                        h = n[r, a, b]
                        if d2 < best_d2 or (d2 == best_d2 and h > best_h):
                            best_d2 = d2
                            best_h = h
            rho += 1
        nT[r, i, j] = ti.max(best_h, n[r, i, j])


@ti.kernel
def window_max(n: ARR3, nT: ARR3, radius: ti.i32, layout: ti.template()):
    N = n.shape[1]
    M = n.shape[2]
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for r, i, j in ti.ndrange(n.shape[0], n.shape[1], n.shape[2]):
        h = n[r, i, j]
        for di in range(-radius, radius + 1):
            for dj in range(-radius, radius + 1):
                h = ti.max(h, n[r, wrap(i + di, N), wrap(j + dj, M)])
        nT[r, i, j] = h


@ti.kernel
def ascent_pointers(n: ARR3, ptr: ARR3, layout: ti.template()):
    N = n.shape[1]
    M = n.shape[2]
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for r, i, j in ti.ndrange(n.shape[0], n.shape[1], n.shape[2]):
        best = i * M + j
        h = n[r, i, j]
        for di, dj in ti.static(NEIGHBOURS):
            a = wrap(i + di, N)
            b = wrap(j + dj, M)
            if n[r, a, b] > h:
                h = n[r, a, b]
                best = a * M + b
        ptr[r, i, j] = best


@ti.kernel
def jump_pointers(src: ARR3, dst: ARR3, layout: ti.template()):
    M = src.shape[2]
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for r, i, j in ti.ndrange(src.shape[0], src.shape[1], src.shape[2]):
        p = src[r, i, j]
        dst[r, i, j] = src[r, p // M, p % M]


@ti.kernel
def gather_by_pointer(n: ARR3, ptr: ARR3, nT: ARR3, layout: ti.template()):
    M = n.shape[2]
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for r, i, j in ti.ndrange(n.shape[0], n.shape[1], n.shape[2]):
        p = ptr[r, i, j]
        nT[r, i, j] = n[r, p // M, p % M]
