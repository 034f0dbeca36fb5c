"""Per-pixel loops of the renderer, compiled with numba.

Serial and ``nogil``: the simulator renders several images at once on threads, which is
both simpler and safer than nesting numba's own thread pool inside them. ``cache=True``
keeps the compiled code in ``__pycache__`` so only the first run pays for compilation.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def bilinear_rgb(texture, origin_x, origin_y, spacing, x, y, out):  # pragma: no cover
    """Bilinear ``(ty, tx, 3)`` texture lookup at world ``x, y`` (clamped at the border)."""
    ty, tx = texture.shape[0], texture.shape[1]
    for n in range(x.shape[0]):
        fx = min(max((x[n] - origin_x) / spacing, 0.0), tx - 1.0)
        fy = min(max((y[n] - origin_y) / spacing, 0.0), ty - 1.0)
        j = min(int(fx), tx - 2)
        i = min(int(fy), ty - 2)
        wx = fx - j
        wy = fy - i
        for c in range(3):
            top = texture[i, j, c] * (1.0 - wx) + texture[i, j + 1, c] * wx
            bottom = texture[i + 1, j, c] * (1.0 - wx) + texture[i + 1, j + 1, c] * wx
            out[n, c] = top * (1.0 - wy) + bottom * wy


@njit(cache=True, nogil=True)
def shadow_rays(points, normals, hit, strobes, bias):  # pragma: no cover
    """Shadow rays from surface points to the strobes, for Embree occlusion queries.

    Returns origins ``(N*K, 3)`` (``bias`` off the surface along the normal, so a ray does
    not hit its own face), unit directions ``(N*K, 3)`` float32 and lengths ``(N*K,)``
    float32 (zero for pixels that miss the terrain).
    """
    n_pts = points.shape[0]
    k_str = strobes.shape[0]
    origins = np.zeros((n_pts * k_str, 3), np.float64)
    dirs = np.zeros((n_pts * k_str, 3), np.float32)
    length = np.zeros(n_pts * k_str, np.float32)
    for n in range(n_pts):
        for k in range(k_str):
            m = n * k_str + k
            if not hit[n]:
                dirs[m, 2] = 1.0
                continue
            for c in range(3):
                origins[m, c] = points[n, c] + bias * normals[n, c]
            dx = strobes[k, 0] - origins[m, 0]
            dy = strobes[k, 1] - origins[m, 1]
            dz = strobes[k, 2] - origins[m, 2]
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            dirs[m, 0] = dx / r
            dirs[m, 1] = dy / r
            dirs[m, 2] = dz / r
            length[m] = r
    return origins, dirs, length


@njit(cache=True, nogil=True, fastmath=True)
def beam_at(cos_beam, mode, beam_exponent, consts):  # pragma: no cover
    """The beam profile of :func:`seacolour.simulate.render.beam_profile` (``cos_beam > 0``).

    ``mode`` 0: ``cos ** beam_exponent``; 1: the reflector profile with ``consts`` from
    :func:`seacolour.simulate.render.beam_constants`.
    """
    if mode == 0:
        return cos_beam * cos_beam if beam_exponent == 2.0 else cos_beam ** beam_exponent
    alpha = math.acos(min(cos_beam, 1.0))
    t = (alpha - consts[0]) / consts[1]
    edge = (alpha - consts[3]) / consts[4]
    if edge > 700.0:  # exp would overflow: far outside the soft edge
        return 0.0
    return (1.0 + consts[2] * math.exp(-0.5 * t * t)) / (1.0 + math.exp(edge)) / consts[5]


@njit(cache=True, nogil=True, fastmath=True)
def shade_physical(points, normals, albedo, dist, hit, visible, strobes, axes, attenuation,
                   colours, beam_mode, beam_exponent, beam_consts, gain, vignetting,
                   backscatter, backscatter_rate, ambient, out):  # pragma: no cover
    """Strobe- and sun-lit, attenuated, vignetted radiance plus backscatter.

    The physical model of the render module docstring, before auto-exposure; ``colours``
    is ``(K, 3)`` (per-strobe output), ``ambient`` the image's ``A(λ)`` (read units).
    """
    n_pts = points.shape[0]
    k_str = strobes.shape[0]
    sunlit = ambient[0] > 0.0 or ambient[1] > 0.0 or ambient[2] > 0.0
    for n in range(n_pts):
        if not hit[n]:
            for c in range(3):
                out[n, c] = backscatter[c]
            continue
        d = dist[n]
        light0 = 0.0
        light1 = 0.0
        light2 = 0.0
        for k in range(k_str):
            if not visible[n, k]:
                continue
            vx = points[n, 0] - strobes[k, 0]
            vy = points[n, 1] - strobes[k, 1]
            vz = points[n, 2] - strobes[k, 2]
            r = math.sqrt(vx * vx + vy * vy + vz * vz)
            lx, ly, lz = vx / r, vy / r, vz / r
            cos_beam = lx * axes[k, 0] + ly * axes[k, 1] + lz * axes[k, 2]
            cos_inc = -(lx * normals[n, 0] + ly * normals[n, 1] + lz * normals[n, 2])
            if cos_beam <= 0.0 or cos_inc <= 0.0:
                continue
            beam = beam_at(cos_beam, beam_mode, beam_exponent, beam_consts)
            power = beam * cos_inc / (r * r)
            light0 += power * colours[k, 0] * math.exp(-attenuation[0] * r)
            light1 += power * colours[k, 1] * math.exp(-attenuation[1] * r)
            light2 += power * colours[k, 2] * math.exp(-attenuation[2] * r)
        scatter = 1.0 - math.exp(-backscatter_rate * d)
        scale = gain * vignetting[n]
        out[n, 0] = scale * albedo[n, 0] * light0 * math.exp(-attenuation[0] * d) \
            + backscatter[0] * scatter
        out[n, 1] = scale * albedo[n, 1] * light1 * math.exp(-attenuation[1] * d) \
            + backscatter[1] * scatter
        out[n, 2] = scale * albedo[n, 2] * light2 * math.exp(-attenuation[2] * d) \
            + backscatter[2] * scatter
        if sunlit and normals[n, 2] > 0.0:  # downwelling light on surfaces facing up
            up = vignetting[n] * normals[n, 2]
            for c in range(3):
                out[n, c] += up * albedo[n, c] * ambient[c] * math.exp(-attenuation[c] * d)


@njit(cache=True, nogil=True)
def composite_snow(expected, alpha, width, height, particles):  # pragma: no cover
    """Draw particles over an image, far to near, as soft-edged discs (in place).

    ``expected`` is the ``(H*W, 3)`` image, ``alpha`` the ``(H*W,)`` coverage so far;
    ``particles`` rows are ``(u, v, radius_px, peak_alpha, L_r, L_g, L_b)``, sorted far to
    near: a particle covers ``peak_alpha * clip(radius + 0.5 - distance, 0, 1)`` of a pixel
    (distance from the pixel centre, in pixels; an anti-aliased disc) and replaces that
    share of what lies behind it with its radiance ``L``.
    """
    for m in range(particles.shape[0]):
        u = particles[m, 0]
        v = particles[m, 1]
        rad = particles[m, 2]
        peak = particles[m, 3]
        i0 = max(0, int(math.floor(v - rad - 1.0)))
        i1 = min(height - 1, int(math.ceil(v + rad + 1.0)))
        j0 = max(0, int(math.floor(u - rad - 1.0)))
        j1 = min(width - 1, int(math.ceil(u + rad + 1.0)))
        for i in range(i0, i1 + 1):
            dy = i + 0.5 - v
            for j in range(j0, j1 + 1):
                dx = j + 0.5 - u
                cover = rad + 0.5 - math.sqrt(dx * dx + dy * dy)
                if cover <= 0.0:
                    continue
                a = peak * min(cover, 1.0)
                n = i * width + j
                for c in range(3):
                    expected[n, c] = (1.0 - a) * expected[n, c] + a * particles[m, 4 + c]
                alpha[n] = 1.0 - (1.0 - alpha[n]) * (1.0 - a)


@njit(cache=True, nogil=True)
def shade_eq7(a, albedo, dist, hit, attenuation, offset, out):  # pragma: no cover
    """Eq. 7: ``a(u, v, λ) · R · exp(-b(λ) d) + c(λ)``; a miss (d = inf) gives c."""
    for n in range(albedo.shape[0]):
        for c in range(3):
            if hit[n]:
                out[n, c] = a[n, c] * albedo[n, c] * math.exp(-attenuation[c] * dist[n]) \
                    + offset[c]
            else:
                out[n, c] = offset[c]
