"""Ray casting of a sensor's beams into a procedural scene (heightfield + primitives)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Object kinds in the primitive table (column 0).
BOX, CYLINDER, ELLIPSOID = 0, 1, 2
# Primitive table columns: kind, cx, cy, cz0, a, b, c, yaw, class_id, albedo
# box: a = half length (x), b = half width (y), c = height, cz0 = base z
# cylinder: a = radius, c = height, cz0 = base z
# ellipsoid: centre (cx, cy, cz0), semi-axes a, b, c


@njit(cache=True, nogil=True)
def _terrain(hf, x0, y0, res, x, y):
    """Bilinear height at (x, y); returns (h, gx, gy); outside the grid: edge clamped."""
    ny, nx = hf.shape
    fx = (x - x0) / res
    fy = (y - y0) / res
    if fx < 0.0:
        fx = 0.0
    if fy < 0.0:
        fy = 0.0
    if fx > nx - 1.001:
        fx = nx - 1.001
    if fy > ny - 1.001:
        fy = ny - 1.001
    ix = int(fx)
    iy = int(fy)
    tx = fx - ix
    ty = fy - iy
    h00 = hf[iy, ix]
    h10 = hf[iy, ix + 1]
    h01 = hf[iy + 1, ix]
    h11 = hf[iy + 1, ix + 1]
    h = (h00 * (1 - tx) + h10 * tx) * (1 - ty) + (h01 * (1 - tx) + h11 * tx) * ty
    gx = ((h10 - h00) * (1 - ty) + (h11 - h01) * ty) / res
    gy = ((h01 - h00) * (1 - tx) + (h11 - h10) * tx) / res
    return h, gx, gy


@njit(cache=True, nogil=True)
def _hit_terrain(hf, x0, y0, res, lip, ox, oy, oz, dx, dy, dz, tmax):
    """First intersection distance of the ray with the heightfield, or -1."""
    dh = math.sqrt(dx * dx + dy * dy)
    t = 0.0
    h, gx, gy = _terrain(hf, x0, y0, res, ox, oy)
    above = oz - h
    if above <= 0.0:
        return -1.0
    t_prev = 0.0
    for _ in range(4000):
        # Conservative step: the ray descends by -dz per unit t, the terrain rises at most
        # lip * dh per unit t.
        rate = lip * dh - dz
        if rate <= 1e-6:
            step = 2.0 * res if above > 0.05 else res
            if above > 10.0 and dz >= 0.0:
                return -1.0
        else:
            step = above / rate
        if step < 0.02:
            step = 0.02
        t_prev = t
        t += step
        if t > tmax:
            return -1.0
        px = ox + dx * t
        py = oy + dy * t
        pz = oz + dz * t
        h, gx, gy = _terrain(hf, x0, y0, res, px, py)
        above = pz - h
        if above <= 0.0:
            lo = t_prev
            hi = t
            for _k in range(20):  # bisection to ~1 um
                mid = 0.5 * (lo + hi)
                hm, gx, gy = _terrain(hf, x0, y0, res, ox + dx * mid, oy + dy * mid)
                if oz + dz * mid - hm > 0.0:
                    lo = mid
                else:
                    hi = mid
            return hi
    return -1.0


@njit(cache=True, nogil=True)
def _hit_prim(p, ox, oy, oz, dx, dy, dz):
    """Distance to primitive row ``p`` along the ray and the outward normal, or (-1, ...)."""
    kind = int(p[0])
    cx = p[1]
    cy = p[2]
    cz = p[3]
    a = p[4]
    b = p[5]
    c = p[6]
    if kind == 0:  # yawed box, base at cz, height c
        cs = math.cos(p[7])
        sn = math.sin(p[7])
        lx = (ox - cx) * cs + (oy - cy) * sn
        ly = -(ox - cx) * sn + (oy - cy) * cs
        lz = oz - (cz + 0.5 * c)
        ldx = dx * cs + dy * sn
        ldy = -dx * sn + dy * cs
        ldz = dz
        tn = -1e30
        tf = 1e30
        axis = -1
        sign = 1.0
        half = (a, b, 0.5 * c)
        org = (lx, ly, lz)
        dirs = (ldx, ldy, ldz)
        for k in range(3):
            if abs(dirs[k]) < 1e-12:
                if abs(org[k]) > half[k]:
                    return -1.0, 0.0, 0.0, 0.0
            else:
                t1 = (-half[k] - org[k]) / dirs[k]
                t2 = (half[k] - org[k]) / dirs[k]
                s = -1.0
                if t1 > t2:
                    t1, t2 = t2, t1
                    s = 1.0
                if t1 > tn:
                    tn = t1
                    axis = k
                    sign = s
                if t2 < tf:
                    tf = t2
                if tn > tf:
                    return -1.0, 0.0, 0.0, 0.0
        if tn <= 1e-6 or axis < 0:
            return -1.0, 0.0, 0.0, 0.0
        nlx = sign if axis == 0 else 0.0
        nly = sign if axis == 1 else 0.0
        nlz = sign if axis == 2 else 0.0
        return tn, nlx * cs - nly * sn, nlx * sn + nly * cs, nlz
    if kind == 1:  # vertical cylinder
        fx = ox - cx
        fy = oy - cy
        qa = dx * dx + dy * dy
        if qa < 1e-12:
            return -1.0, 0.0, 0.0, 0.0
        qb = 2.0 * (fx * dx + fy * dy)
        qc = fx * fx + fy * fy - a * a
        disc = qb * qb - 4.0 * qa * qc
        if disc < 0.0:
            return -1.0, 0.0, 0.0, 0.0
        t = (-qb - math.sqrt(disc)) / (2.0 * qa)
        if t <= 1e-6:
            return -1.0, 0.0, 0.0, 0.0
        z = oz + dz * t
        if z < cz or z > cz + c:
            # top cap
            if dz < 0.0 and oz > cz + c:
                tt = (cz + c - oz) / dz
                hx = fx + dx * tt
                hy = fy + dy * tt
                if hx * hx + hy * hy <= a * a:
                    return tt, 0.0, 0.0, 1.0
            return -1.0, 0.0, 0.0, 0.0
        nx = (fx + dx * t) / a
        ny = (fy + dy * t) / a
        return t, nx, ny, 0.0
    # ellipsoid
    fx = (ox - cx) / a
    fy = (oy - cy) / b
    fz = (oz - cz) / c
    ex = dx / a
    ey = dy / b
    ez = dz / c
    qa = ex * ex + ey * ey + ez * ez
    qb = 2.0 * (fx * ex + fy * ey + fz * ez)
    qc = fx * fx + fy * fy + fz * fz - 1.0
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0.0:
        return -1.0, 0.0, 0.0, 0.0
    t = (-qb - math.sqrt(disc)) / (2.0 * qa)
    if t <= 1e-6:
        return -1.0, 0.0, 0.0, 0.0
    nx = (fx + ex * t) / a
    ny = (fy + ey * t) / b
    nz = (fz + ez * t) / c
    nn = math.sqrt(nx * nx + ny * ny + nz * nz) + 1e-12
    return t, nx / nn, ny / nn, nz / nn


@njit(cache=True, nogil=True)
def cast_rays(
    dirs, origin, hf, cls_grid, albedo_grid, x0, y0, res, lip, prims, bin_start, bin_items,
    n_bins, tmax,
):
    """Cast every ray; return (t, class, albedo, cos_incidence) per ray (t = -1: no hit).

    Parameters
    ----------
    dirs : float64 (M, 3)
        Unit ray directions in the world frame.
    origin : float64 (3,)
    hf, cls_grid, albedo_grid : (NY, NX) heightfield, its class ids and albedo
    prims : float64 (P, 10) primitive table; bin_start/bin_items: CSR lists of primitives per
        azimuth bin (n_bins over [-pi, pi)).
    """
    m = dirs.shape[0]
    t_out = np.full(m, -1.0)
    c_out = np.zeros(m, dtype=np.int32)
    a_out = np.zeros(m)
    cos_out = np.zeros(m)
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    ny, nx = hf.shape
    for i in range(m):
        dx = dirs[i, 0]
        dy = dirs[i, 1]
        dz = dirs[i, 2]
        best = tmax
        bcls = 0
        balb = 0.0
        bcos = 0.0
        hit = False
        az = math.atan2(dy, dx)
        b = int((az + math.pi) / (2.0 * math.pi) * n_bins)
        if b < 0:
            b = 0
        if b >= n_bins:
            b = n_bins - 1
        for k in range(bin_start[b], bin_start[b + 1]):
            j = bin_items[k]
            if j < 0 or j >= prims.shape[0]:
                continue
            t, nx_, ny_, nz_ = _hit_prim(prims[j], ox, oy, oz, dx, dy, dz)
            if 0.0 < t < best:
                best = t
                bcls = int(prims[j, 8])
                balb = prims[j, 9]
                bcos = abs(nx_ * dx + ny_ * dy + nz_ * dz)
                hit = True
        tt = _hit_terrain(hf, x0, y0, res, lip, ox, oy, oz, dx, dy, dz, best)
        if tt > 0.0 and tt < best:
            px = ox + dx * tt
            py = oy + dy * tt
            h, gx, gy = _terrain(hf, x0, y0, res, px, py)
            ix = int((px - x0) / res + 0.5)
            iy = int((py - y0) / res + 0.5)
            ix = min(max(ix, 0), nx - 1)
            iy = min(max(iy, 0), ny - 1)
            best = tt
            bcls = cls_grid[iy, ix]
            balb = albedo_grid[iy, ix]
            nn = math.sqrt(gx * gx + gy * gy + 1.0)
            bcos = abs(-gx * dx - gy * dy + dz) / nn
            hit = True
        if hit:
            t_out[i] = best
            c_out[i] = bcls
            a_out[i] = balb
            cos_out[i] = bcos
    return t_out, c_out, a_out, cos_out
