"""Small meshes made by code for the solver tests (no bpy)."""
import numpy as np


def icosphere(subdivisions=2, radius=1.0, center=(0.0, 0.0, 0.0)):
    """Icosphere: (V (n, 3), F (m, 3)); midpoint subdivision, projected to the sphere."""
    V, F = icosahedron()
    for _ in range(subdivisions):
        V, F = midpoint_subdivide(V, F)
        V = V / np.linalg.norm(V, axis=1)[:, None]
    return V * radius + np.asarray(center, dtype=float), F


def icosahedron():
    t = (1 + 5 ** 0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
                  [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                  [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                  [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    return V / np.linalg.norm(V, axis=1)[:, None], F


def midpoint_subdivide(V, F):
    """Split every triangle into four (no smoothing): the surface is unchanged.

    Returns (V2, F2); child triangles of parent t are rows t, m+t, 2m+t, 3m+t of F2.
    """
    m = len(F)
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(E, axis=0, return_inverse=True)
    mid = len(V) + inv.reshape(-1).reshape(3, m).T
    V2 = np.vstack([V, (V[uniq[:, 0]] + V[uniq[:, 1]]) / 2])
    a, b, c = F.T
    ab, bc, ca = mid.T
    F2 = np.concatenate([np.stack([a, ab, ca], 1), np.stack([b, bc, ab], 1), np.stack([c, ca, bc], 1),
                         np.stack([ab, bc, ca], 1)])
    return V2, F2


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def wobble(V, k, amplitude=0.25, drift=(0.3, -0.1, 0.05), seed=0):
    """A non-rigid animation (k, n, 3): bulges, twist and a global drift and rotation."""
    rng = np.random.default_rng(seed)
    out = []
    for f in range(k):
        s = 1 + amplitude * np.sin(f + 2.0 * V[:, :1] + rng.normal(size=(1, 3)) * 0.0)
        X = V * s
        R = rotation([0.3, 1.0, 0.2], 0.4 * f)
        out.append(X @ R.T + np.asarray(drift) * f)
    return np.array(out)


def wavy_grid(nx, ny, z=0.0):
    """A wavy open grid of quads on [0, 1]^2: (V (nx*ny, 3), quads ((nx-1)*(ny-1), 4))."""
    x, y = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), z + 0.1 * np.sin(3 * x.ravel()) * y.ravel()], 1)
    idx = np.arange(nx * ny).reshape(nx, ny)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1)
    return V, quads.reshape(-1, 4)
