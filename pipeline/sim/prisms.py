"""The world's prisms as the faces a camera at o_w can see: the objects within reach (and, given
the view, those whose bounding sphere meets it), their side faces that face o_w (back faces
culled) and the top / bottom caps o_w is below / above, as world-frame vertex arrays with their
normals, trainIds and object ids (camera.py projects and draws them).

Speed: the per-face part (``_faces_kernel``: moving the vertices, the edges' normals, culling,
building the face arrays) is one numba kernel doing the numpy reference's operations
(``_faces_reference``, ``RSS_NUMBA=0``) on the same float64 values: the same faces bit for bit
in the same order (tests compare them); ~2 ms of array operations a frame before."""

from __future__ import annotations

import numpy as np

from pipeline.numba_kernels import jit, use_kernels
from pipeline.sim.raycast import candidates
from pipeline.sim.world import World


def visible_faces(world: World, t_us: int, o_w: np.ndarray, reach: float, view: tuple | None = None,
                  kernel: bool | None = None) -> tuple:
    """World-frame faces visible from o_w (back faces culled): list of (F, M, 3) vertex arrays
    (the sides (F, 4, 3): a at z top, b at z top, b at z bottom, a at z bottom; the caps (F, M,
    3)), world normals (F, 3), trainIds (F,), object ids (F,). view = (R_cw, t_cw, planes of
    camera._view_planes) also drops the objects whose bounding sphere lies wholly outside one of
    the planes (with 1 mm to spare): none of their faces would reach screen.screen_polys'
    output, and the others keep their order. kernel None = RSS_NUMBA."""
    near = candidates(world, o_w, t_us, reach)          # |centres_at(t) - o_w| - radius < reach
    if view is not None:
        R_cw, t_cw, planes = view
        c = world.centre[near] + world.vel[near] * ((t_us - world.t0_us) / 1e6)      # centres_at(t)[near]
        m_c = np.c_[c, 0.5 * (world.z_top[near] + world.z_bot[near])] @ R_cw.T + t_cw
        rho = np.hypot(world.radius[near], 0.5 * (world.z_top[near] - world.z_bot[near]))
        out = (m_c @ planes[:, :3].T - planes[:, 3] < -(rho[:, None] + 1e-3)).any(axis=1)
        near = near[~out]
    if use_kernels(kernel):
        side, caps, n_w, ids = _faces_kernel(world.verts, world.vel, (t_us - world.t0_us) / 1e6, near, world.z_top,
                                             world.z_bot, float(o_w[0]), float(o_w[1]), float(o_w[2]))
    else:
        side, caps, n_w, ids = _faces_reference(world, t_us, o_w, near)
    return [side, caps], n_w, world.train_id[ids], ids


def _faces_reference(world: World, t_us: int, o_w: np.ndarray, near: np.ndarray) -> tuple:
    V = world.verts_at(t_us, near)                                # (K, M, 2)
    M = V.shape[1]
    zt, zb = world.z_top[near], world.z_bot[near]
    E = np.roll(V, -1, axis=1) - V
    Nxy = np.stack([E[..., 1], -E[..., 0]], axis=-1)
    # every edge of the padded polygon that has a length (the closing edge is the last one)
    facing = ((o_w[None, None, :2] - V) * Nxy).sum(-1) > 1e-9
    kk, jj = np.nonzero(facing & (np.linalg.norm(E, axis=-1) > 1e-6))
    a, b = V[kk, jj], np.roll(V, -1, axis=1)[kk, jj]
    side = np.stack([np.c_[a, zt[kk]], np.c_[b, zt[kk]], np.c_[b, zb[kk]], np.c_[a, zb[kk]]], axis=1)
    n_side = np.c_[Nxy[kk, jj] / np.linalg.norm(Nxy[kk, jj], axis=1, keepdims=True), np.zeros(len(kk))]
    top = np.nonzero(o_w[2] < zt)[0]
    bot = np.nonzero(o_w[2] > zb)[0]
    caps = np.concatenate([np.concatenate([V[top], zt[top, None, None].repeat(M, 1)], -1),
                           np.concatenate([V[bot], zb[bot, None, None].repeat(M, 1)], -1)])
    n_caps = np.r_[np.tile([0.0, 0.0, -1.0], (len(top), 1)), np.tile([0.0, 0.0, 1.0], (len(bot), 1))]
    ids = np.r_[near[kk], near[top], near[bot]]
    return side, caps, np.r_[n_side, n_caps], ids


@jit
def _faces_kernel(verts, vel, dt, near, z_top, z_bot, ox, oy, oz):
    """_faces_reference object by object: the vertices at dt s (verts + vel dt), each edge's
    normal (e_y, -e_x), the edges with a length that face (ox, oy), then the caps."""
    K, M = len(near), verts.shape[1]
    V = np.empty((K, M, 2))
    keep = np.zeros((K, M), np.bool_)
    ns = 0
    for q in range(K):
        k = near[q]
        for j in range(M):
            V[q, j, 0] = verts[k, j, 0] + vel[k, 0] * dt
            V[q, j, 1] = verts[k, j, 1] + vel[k, 1] * dt
        for j in range(M):
            j2 = (j + 1) % M
            e0 = V[q, j2, 0] - V[q, j, 0]
            e1 = V[q, j2, 1] - V[q, j, 1]
            f = (ox - V[q, j, 0]) * e1 + (oy - V[q, j, 1]) * -e0
            if f > 1e-9 and np.sqrt(e0 * e0 + e1 * e1) > 1e-6:
                keep[q, j] = True
                ns += 1
    ntop, nbot = 0, 0
    for q in range(K):
        ntop += oz < z_top[near[q]]
        nbot += oz > z_bot[near[q]]
    side = np.empty((ns, 4, 3))
    caps = np.empty((ntop + nbot, M, 3))
    n_w = np.zeros((ns + ntop + nbot, 3))
    ids = np.empty(ns + ntop + nbot, np.int64)
    p = 0
    for q in range(K):
        k = near[q]
        zt, zb = z_top[k], z_bot[k]
        for j in range(M):
            if not keep[q, j]:
                continue
            j2 = (j + 1) % M
            ax, ay, bx, by = V[q, j, 0], V[q, j, 1], V[q, j2, 0], V[q, j2, 1]
            side[p, 0, 0], side[p, 0, 1], side[p, 0, 2] = ax, ay, zt
            side[p, 1, 0], side[p, 1, 1], side[p, 1, 2] = bx, by, zt
            side[p, 2, 0], side[p, 2, 1], side[p, 2, 2] = bx, by, zb
            side[p, 3, 0], side[p, 3, 1], side[p, 3, 2] = ax, ay, zb
            n0, n1 = by - ay, -(bx - ax)
            nrm = np.sqrt(n0 * n0 + n1 * n1)
            n_w[p, 0], n_w[p, 1] = n0 / nrm, n1 / nrm
            ids[p] = k
            p += 1
    for cap in range(2):
        for q in range(K):
            k = near[q]
            z = z_top[k] if cap == 0 else z_bot[k]
            if (cap == 0 and oz < z) or (cap == 1 and oz > z):
                for j in range(M):
                    caps[p - ns, j, 0], caps[p - ns, j, 1], caps[p - ns, j, 2] = V[q, j, 0], V[q, j, 1], z
                n_w[p, 2] = -1.0 if cap == 0 else 1.0
                ids[p] = k
                p += 1
    return side, caps, n_w, ids
