"""Procedural quadrupeds: box-modelled quad cage -> Catmull-Clark limit surface at a chosen size.

Coordinates: object space, metres-ish units, **+X forward, +Y left, +Z up**, feet on z = 0
(before the optional placement ``scale``/``rotation_z``/``location``).

Every creature of every kind is built from the same cage topology (174 vertices, 172 quads),
only positions differ; the cage vertices and the first Catmull-Clark level's edge and face
points keep the same indices at every resolution (``n_level1`` = 174 + 344 + 172 = 690 first
indices), and they sit exactly on the limit surface. So a vertex index below ``n_level1``
names the same surface point on a horse at 2,000 triangles, a horse at 84,000 triangles and a
camel: these are the landmarks and the automatic marker pairs.

The surface at any resolution is the flat-quad surface through limit-surface points of a
Catmull-Clark level L >= 1 (chord refinement adds points on those flat quads), so two
resolutions of the same kind and shape are the same surface to well under 0.1 % of the
bounding-box diagonal on average (measured in tests/test_procedural_creature.py).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .errors import ProceduralError
from .rig import bone_rest_matrices
from .subdivision import catmull_clark, chord_refine, limit_positions, quad_edges, triangulate_quads

__all__ = [
    "KINDS",
    "BONES",
    "BONE_PARENTS",
    "Creature",
    "make_creature",
    "marker_pairs",
    "vertex_normals",
    "bump",
    "place",
]

LEGS = ("FL", "FR", "HL", "HR")  # front/hind, left/right
_LEG_SUFFIX = {"FL": ("front", "L"), "FR": ("front", "R"), "HL": ("hind", "L"), "HR": ("hind", "R")}

BONES = ["hips", "chest", "neck.1", "neck.2", "head", "tail.1", "tail.2", "tail.3"]
for _leg in LEGS:
    _fh, _lr = _LEG_SUFFIX[_leg]
    BONES += [f"thigh_{_fh}.{_lr}", f"shin_{_fh}.{_lr}", f"foot_{_fh}.{_lr}"]
_B = {name: i for i, name in enumerate(BONES)}
BONE_PARENTS = np.array(
    [-1, 0, 1, 2, 3, 0, 5, 6]
    + sum(([1 if leg[0] == "F" else 0, 8 + 3 * n, 9 + 3 * n] for n, leg in enumerate(LEGS)), []),
    dtype=np.int64,
)

# Shape parameters (lengths in object units, angles in degrees).
_DEFAULTS = dict(
    body_length=1.6, body_width=0.55, body_height=0.62, hump=0.0, withers=0.05,
    leg_length=1.0, leg_thickness=0.17, knee_scale=0.78, hoof_scale=1.2,
    neck_length=0.75, neck_angle=55.0, neck_curve=0.0, neck_thickness=0.3,
    head_length=0.6, head_angle=35.0, head_scale=1.3,
    tail_length=0.7, tail_angle=35.0, tail_droop=15.0, tail_thickness=0.12,
)
KINDS = {
    "horse": dict(),
    "camel": dict(body_length=1.5, body_width=0.62, body_height=0.66, hump=0.38, withers=0.0,
                  leg_length=1.3, leg_thickness=0.15, knee_scale=0.7, hoof_scale=1.5,
                  neck_length=1.1, neck_angle=-5.0, neck_curve=35.0, neck_thickness=0.24,
                  head_length=0.5, head_angle=5.0, head_scale=1.35,
                  tail_length=0.5, tail_angle=60.0, tail_droop=5.0, tail_thickness=0.08),
    "cat": dict(body_length=0.5, body_width=0.17, body_height=0.17, withers=0.0,
                leg_length=0.24, leg_thickness=0.055, knee_scale=0.85, hoof_scale=1.15,
                neck_length=0.1, neck_angle=45.0, neck_thickness=0.1,
                head_length=0.13, head_angle=10.0, head_scale=1.7,
                tail_length=0.45, tail_angle=-30.0, tail_droop=-15.0, tail_thickness=0.04),
    "lion": dict(body_length=1.7, body_width=0.6, body_height=0.62, withers=0.06,
                 leg_length=0.75, leg_thickness=0.2, knee_scale=0.85, hoof_scale=1.25,
                 neck_length=0.35, neck_angle=40.0, neck_thickness=0.45,
                 head_length=0.5, head_angle=15.0, head_scale=1.2,
                 tail_length=0.85, tail_angle=40.0, tail_droop=12.0, tail_thickness=0.07),
    "elephant": dict(body_length=2.4, body_width=1.3, body_height=1.4, withers=0.1,
                     leg_length=1.4, leg_thickness=0.42, knee_scale=0.9, hoof_scale=1.15,
                     neck_length=0.3, neck_angle=20.0, neck_thickness=0.7,
                     head_length=1.1, head_angle=65.0, head_scale=1.15,
                     tail_length=0.8, tail_angle=70.0, tail_droop=5.0, tail_thickness=0.08),
    "dog": dict(body_length=0.8, body_width=0.28, body_height=0.3, withers=0.02,
                leg_length=0.45, leg_thickness=0.08, knee_scale=0.85, hoof_scale=1.2,
                neck_length=0.3, neck_angle=50.0, neck_thickness=0.14,
                head_length=0.3, head_angle=20.0, head_scale=1.4,
                tail_length=0.35, tail_angle=-20.0, tail_droop=10.0, tail_thickness=0.05),
}

N_CAGE = 174
N_CAGE_QUADS = 172


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-12:
        axis = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


class _Cage:
    def __init__(self):
        self.P: list = []
        self.W: list = []
        self.faces: list = []

    def add(self, p, w) -> int:
        self.P.append(np.asarray(p, dtype=np.float64))
        self.W.append(dict(w))
        return len(self.P) - 1

    def center(self, f) -> np.ndarray:
        return np.mean([self.P[v] for v in self.faces[f]], axis=0)

    def normal(self, f) -> np.ndarray:
        p = np.array([self.P[v] for v in self.faces[f]])
        n = np.cross(p[2] - p[0], p[3] - p[1])
        return n / np.linalg.norm(n)

    def extrude(self, f, center, direction, scale, w):
        """Replace face f by a cap ring moved to ``center``, turned to ``direction``; returns (ring, sides)."""
        old = list(self.faces[f])
        P = np.array([self.P[v] for v in old])
        c = P.mean(axis=0)
        R = _rotation_between(self.normal(f), np.asarray(direction, dtype=np.float64))
        new = np.asarray(center) + ((P - c) * np.asarray(scale, dtype=np.float64)) @ R.T
        ring = [self.add(p, w) for p in new]
        sides = []
        for k in range(4):
            self.faces.append([old[k], old[(k + 1) % 4], ring[(k + 1) % 4], ring[k]])
            sides.append(len(self.faces) - 1)
        self.faces[f] = ring
        return ring, sides


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _build_cage(p: dict):
    """Quad cage of the creature: returns dict with P (174,3), quads (172,4), W (174,b),
    specs {name: ('v', id) | ('e', a, b) | ('f', face)}, heads, tails (b,3)."""
    L, Wd, H = p["body_length"], p["body_width"], p["body_height"]
    Lg = p["leg_length"]
    zb = Lg
    cg = _Cage()
    vid = {}
    for i in range(5):
        for j in range(4):
            for k in range(3):
                if i in (0, 4) or j in (0, 3) or k in (0, 2):
                    x = -L / 2 + L * i / 4
                    y = -Wd / 2 + Wd * j / 3
                    z = zb + H * k / 2
                    if k == 2 and j in (1, 2):
                        z += p["hump"] * {0: 0.0, 1: 0.45, 2: 1.0, 3: 0.45, 4: 0.0}[i]
                    if k == 2 and i == 4:
                        z += p["withers"]
                    wc = {0: 0.0, 1: 0.0, 2: 0.5, 3: 1.0, 4: 1.0}[i]
                    w = {}
                    if wc < 1:
                        w[_B["hips"]] = 1 - wc
                    if wc > 0:
                        w[_B["chest"]] = wc
                    vid[i, j, k] = cg.add((x, y, z), w)
    F = {}
    for i in range(4):
        for j in range(3):
            F["bottom", i, j] = len(cg.faces)
            cg.faces.append([vid[i, j, 0], vid[i, j + 1, 0], vid[i + 1, j + 1, 0], vid[i + 1, j, 0]])
            F["top", i, j] = len(cg.faces)
            cg.faces.append([vid[i, j, 2], vid[i + 1, j, 2], vid[i + 1, j + 1, 2], vid[i, j + 1, 2]])
    for j in range(3):
        for k in range(2):
            F["front", j, k] = len(cg.faces)
            cg.faces.append([vid[4, j, k], vid[4, j + 1, k], vid[4, j + 1, k + 1], vid[4, j, k + 1]])
            F["back", j, k] = len(cg.faces)
            cg.faces.append([vid[0, j, k], vid[0, j, k + 1], vid[0, j + 1, k + 1], vid[0, j + 1, k]])
    for i in range(4):
        for k in range(2):
            F["left", i, k] = len(cg.faces)
            cg.faces.append([vid[i, 3, k], vid[i, 3, k + 1], vid[i + 1, 3, k + 1], vid[i + 1, 3, k]])
            F["right", i, k] = len(cg.faces)
            cg.faces.append([vid[i, 0, k], vid[i + 1, 0, k], vid[i + 1, 0, k + 1], vid[i, 0, k + 1]])

    specs = {}
    heads = np.zeros((len(BONES), 3))
    tails = np.zeros((len(BONES), 3))
    zc = zb + H / 2
    heads[_B["hips"]] = (-L / 2, 0, zc)
    tails[_B["hips"]] = (0, 0, zc)
    heads[_B["chest"]] = (0, 0, zc)
    tails[_B["chest"]] = (L / 2, 0, zc)

    # --- legs -------------------------------------------------------------------------
    t = p["leg_thickness"]
    for leg in LEGS:
        fh, lr = _LEG_SUFFIX[leg]
        i = 3 if leg[0] == "F" else 0
        j = 2 if leg[1] == "L" else 0
        f = F["bottom", i, j]
        bt, bs, bf = _B[f"thigh_{fh}.{lr}"], _B[f"shin_{fh}.{lr}"], _B[f"foot_{fh}.{lr}"]
        c0 = cg.center(f)
        down = (0.0, 0.0, -1.0)
        rings = []
        plan = [
            (zb - 0.22 * Lg, (t / (L / 4), t / (Wd / 3), 1.0), {bt: 1.0}),
            (zb - 0.48 * Lg, (p["knee_scale"],) * 2 + (1.0,), {bt: 0.5, bs: 0.5}),
            (zb - 0.72 * Lg, (0.95, 0.95, 1.0), {bs: 1.0}),
            (0.12 * Lg, (1.05, 1.05, 1.0), {bs: 0.5, bf: 0.5}),
            (0.0, (p["hoof_scale"],) * 2 + (1.0,), {bf: 1.0}),
        ]
        centers = [c0]
        for z, s, w in plan:
            ring, sides = cg.extrude(f, (c0[0], c0[1], z), down, s, w)
            rings.append(ring)
            centers.append(np.array((c0[0], c0[1], z)))
        # corner order of the bottom face: 0=(i,j) back-right, 1=(i,j+1) back-left,
        # 2=(i+1,j+1) front-left, 3=(i+1,j) front-right
        outer = (1, 2) if leg[1] == "L" else (3, 0)
        specs[f"hoof.{leg}"] = ("f", f)
        specs[f"fetlock.{leg}"] = ("e", rings[3][2], rings[3][3])
        specs[f"cannon.{leg}"] = ("e", rings[2][2], rings[2][3])
        specs[f"knee.{leg}"] = ("e", rings[1][2], rings[1][3])
        specs[f"knee_back.{leg}"] = ("e", rings[1][0], rings[1][1])
        specs[f"thigh.{leg}"] = ("e", rings[0][outer[0]], rings[0][outer[1]])
        specs[f"heel.{leg}"] = ("e", rings[4][0], rings[4][1])
        heads[bt] = c0 + (0, 0, 0.3 * H)
        tails[bt] = centers[2]
        heads[bs] = centers[2]
        tails[bs] = centers[4]
        heads[bf] = centers[4]
        tails[bf] = centers[5]

    # --- neck and head ---------------------------------------------------------------
    f = F["front", 1, 1]
    c = cg.center(f)
    tn = p["neck_thickness"]
    Ln = p["neck_length"]
    b1, b2, bh = _B["neck.1"], _B["neck.2"], _B["head"]

    def neck_dir(n):
        a = math.radians(p["neck_angle"] + p["neck_curve"] * (n - 1))
        return np.array((math.cos(a), 0.0, math.sin(a)))

    heads[b1] = c
    c1 = c + neck_dir(0) * 0.3 * Ln
    n1, _ = cg.extrude(f, c1, neck_dir(0), (1.0, tn / (Wd / 3), tn / (H / 2)), {b1: 1.0})
    c2 = c1 + neck_dir(1) * 0.35 * Ln
    n2, _ = cg.extrude(f, c2, neck_dir(1), (0.92,) * 3, {b1: 0.5, b2: 0.5})
    dn = neck_dir(2)
    c3 = c2 + dn * 0.35 * Ln
    n3, _ = cg.extrude(f, c3, dn, (0.88,) * 3, {b2: 0.5, bh: 0.5})
    tails[b1] = heads[b2] = c2
    tails[b2] = heads[bh] = c3
    # ring corner order (front face): 0 bottom-right, 1 bottom-left, 2 top-left, 3 top-right
    specs["neck_base"] = ("e", n1[2], n1[3])
    specs["throat"] = ("e", n1[0], n1[1])
    specs["neck_mid"] = ("e", n2[2], n2[3])
    specs["neck_top"] = ("e", n3[2], n3[3])
    specs["neck_side.L"] = ("e", n2[1], n2[2])
    specs["neck_side.R"] = ("e", n2[3], n2[0])
    b = math.radians(p["head_angle"])
    dh = np.array((math.cos(b), 0.0, -math.sin(b)))
    Lh = p["head_length"]
    dm = _unit(dn + dh)
    ch1 = c3 + dm * 0.22 * Lh
    h1, _ = cg.extrude(f, ch1, dm, (p["head_scale"],) * 3, {bh: 1.0})
    ch2 = ch1 + dh * 0.45 * Lh
    h2, s2 = cg.extrude(f, ch2, dh, (0.82,) * 3, {bh: 1.0})
    ch3 = ch2 + dh * 0.33 * Lh
    h3, s3 = cg.extrude(f, ch3, dh, (0.78,) * 3, {bh: 1.0})
    tails[bh] = ch3
    specs["head_top"] = ("e", h1[2], h1[3])
    specs["ear.L"] = ("v", h1[2])
    specs["ear.R"] = ("v", h1[3])
    specs["jaw.L"] = ("v", h1[1])
    specs["jaw.R"] = ("v", h1[0])
    specs["eye.L"] = ("f", s2[1])
    specs["eye.R"] = ("f", s2[3])
    specs["forehead"] = ("f", s2[2])
    specs["chin"] = ("e", h2[0], h2[1])
    specs["nose"] = ("f", f)
    specs["muzzle_top"] = ("e", h3[2], h3[3])
    specs["mouth"] = ("e", h3[0], h3[1])

    # --- tail ------------------------------------------------------------------------
    f = F["back", 1, 1]
    c = cg.center(f)
    Lt = p["tail_length"]
    tt = p["tail_thickness"]
    t1b, t2b, t3b = _B["tail.1"], _B["tail.2"], _B["tail.3"]
    heads[t1b] = c
    pts = [c]
    plan = [(0.2, (1.0, tt / (Wd / 3), tt / (H / 2)), {t1b: 1.0}),
            (0.3, (0.85,) * 3, {t1b: 0.5, t2b: 0.5}),
            (0.3, (0.8,) * 3, {t2b: 0.5, t3b: 0.5}),
            (0.2, (0.6,) * 3, {t3b: 1.0})]
    tr = []
    for n, (frac, s, w) in enumerate(plan):
        ang = math.radians(p["tail_angle"] + p["tail_droop"] * n)
        d = np.array((-math.cos(ang), 0.0, -math.sin(ang)))
        pts.append(pts[-1] + d * frac * Lt)
        ring, _ = cg.extrude(f, pts[-1], d, s, w)
        tr.append(ring)
    tails[t1b] = heads[t2b] = pts[2]
    tails[t2b] = heads[t3b] = pts[3]
    tails[t3b] = pts[4]
    # back-face ring order: 0 bottom-right, 1 top-right, 2 top-left, 3 bottom-left
    specs["tail_base"] = ("e", tr[0][1], tr[0][2])
    specs["tail_mid"] = ("e", tr[1][1], tr[1][2])
    specs["tail_tip"] = ("f", f)

    # --- body landmarks --------------------------------------------------------------
    for i in range(4):
        specs[f"spine.{i}"] = ("f", F["top", i, 1])
    specs["croup"] = ("e", vid[1, 1, 2], vid[1, 2, 2])
    specs["back"] = ("e", vid[2, 1, 2], vid[2, 2, 2])
    specs["withers"] = ("e", vid[3, 1, 2], vid[3, 2, 2])
    specs["belly.0"] = ("f", F["bottom", 1, 1])
    specs["belly.1"] = ("f", F["bottom", 2, 1])
    specs["chest"] = ("f", F["front", 1, 0])
    specs["rump"] = ("f", F["back", 1, 0])
    for side, j in (("L", 3), ("R", 0)):
        specs[f"hip.{side}"] = ("f", F["left" if side == "L" else "right", 0, 1])
        specs[f"shoulder.{side}"] = ("f", F["left" if side == "L" else "right", 3, 1])
        specs[f"flank.{side}"] = ("v", vid[2, j, 1])
        specs[f"belly_side.{side}"] = ("v", vid[2, j, 0])
        specs[f"back_side.{side}"] = ("v", vid[2, j, 2])

    P = np.array(cg.P)
    quads = np.array(cg.faces, dtype=np.int64)
    W = np.zeros((len(P), len(BONES)))
    for v, w in enumerate(cg.W):
        for bi, x in w.items():
            W[v, bi] = x
    assert len(P) == N_CAGE and len(quads) == N_CAGE_QUADS
    return dict(P=P, quads=quads, W=W, specs=specs, heads=heads, tails=tails)


@dataclasses.dataclass
class Creature:
    """A procedural quadruped (all arrays float64 / int64; object space, +X forward, +Z up).

    vertices ``(n,3)``; quads ``(q,4)`` (the polygons, CCW from outside); triangles ``(2q,3)``
    (quad ``f`` -> rows ``2f, 2f+1``); tri_to_quad ``(2q,)``; landmarks ``{name: vertex index}``
    (indices < ``n_level1``, identical for every kind and resolution); bones (names, parents
    precede children); bone_heads/bone_tails ``(b,3)``; bone_parents ``(b,)`` (-1 root);
    bone_rest ``(b,4,4)`` Blender ``Bone.matrix_local`` for roll 0; weights ``(n,b)`` rows sum
    to 1, at most ``max_influences`` non-zero per row; forward/left/up ``(3,)`` unit axes of
    the creature in object space (after placement).
    """

    kind: str
    params: dict
    vertices: np.ndarray
    quads: np.ndarray
    triangles: np.ndarray
    tri_to_quad: np.ndarray
    landmarks: dict
    bones: list
    bone_heads: np.ndarray
    bone_tails: np.ndarray
    bone_parents: np.ndarray
    bone_rest: np.ndarray
    weights: np.ndarray
    forward: np.ndarray
    left: np.ndarray
    up: np.ndarray
    level: int
    n_cage: int = N_CAGE
    n_level1: int = N_CAGE + 2 * N_CAGE_QUADS + N_CAGE_QUADS

    @property
    def polygons(self) -> list:
        """Polygons as a list of lists of vertex indices (the quads)."""
        return self.quads.tolist()

    @property
    def loops(self):
        """``(loop_start (q,), loop_total (q,), corner_verts (4q,))`` int64, Blender-style."""
        q = len(self.quads)
        return np.arange(q, dtype=np.int64) * 4, np.full(q, 4, dtype=np.int64), self.quads.ravel().copy()

    @property
    def diagonal(self) -> float:
        """Bounding-box diagonal of the rest vertices."""
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))

    def normals(self) -> np.ndarray:
        """Area-weighted unit vertex normals ``(n,3)`` of the rest mesh."""
        return vertex_normals(self.vertices, self.triangles)

    def landmark_position(self, name: str) -> np.ndarray:
        return self.vertices[self._lm(name)].copy()

    def landmark_normal(self, name: str) -> np.ndarray:
        """Unit outward surface normal at a landmark (area-weighted vertex normal)."""
        i = self._lm(name)
        mask = np.any(self.triangles == i, axis=1)
        return vertex_normals(self.vertices, self.triangles[mask])[i]

    def _lm(self, name):
        try:
            return self.landmarks[name]
        except KeyError:
            raise ProceduralError(f"unknown landmark {name!r}") from None


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(n,3)``; vertices in no triangle get (0,0,0)."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(triangles, dtype=np.int64)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N = np.zeros_like(V)
    for c in range(3):
        N[:, c] = np.bincount(F.ravel(), weights=np.repeat(fn[:, c], 3), minlength=len(V))
    ln = np.linalg.norm(N, axis=1, keepdims=True)
    return np.divide(N, ln, out=np.zeros_like(N), where=ln > 0)


def place(points: np.ndarray, scale: float = 1.0, rotation_z: float = 0.0, location=(0.0, 0.0, 0.0)):
    """``p -> location + scale * Rz(rotation_z degrees) p`` for ``(..., 3)`` points."""
    a = math.radians(rotation_z)
    R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
    return np.asarray(location, dtype=np.float64) + scale * (np.asarray(points, dtype=np.float64) @ R.T)


def _prune_weights(W: np.ndarray, max_influences: int) -> np.ndarray:
    """Zero tiny weights, keep the ``max_influences`` largest per row, renormalise rows to 1."""
    W = np.where(W > 1e-6, W, 0.0)
    if max_influences and W.shape[1] > max_influences:
        rank = np.argsort(-W, axis=1, kind="stable")
        mask = np.zeros(W.shape, dtype=bool)
        np.put_along_axis(mask, rank[:, :max_influences], True, axis=1)
        W = np.where(mask, W, 0.0)
    return W / W.sum(axis=1, keepdims=True)


def make_creature(kind: str = "horse", target_triangles: int = 5000, seed: int = 0,
                  triangulation: str = "alternate", scale: float = 1.0, rotation_z: float = 0.0,
                  location=(0.0, 0.0, 0.0), max_influences: int = 4, **shape) -> Creature:
    """Build a procedural quadruped.

    kind: one of ``KINDS`` (horse, camel, cat, lion, elephant, dog); ``**shape`` overrides any
    shape parameter (see ``_DEFAULTS``: body_length, leg_length, neck_length, neck_angle, ...).
    target_triangles: wanted triangle count (hit within ~2 % above ~1,400; the minimum is
    1,376 = Catmull-Clark level 1). The result has ``V = T/2 + 2`` vertices (closed genus 0).
    seed: picks which chords are refined and, with ``triangulation="random"``, the diagonals.
    triangulation: "alternate" | "random" | "fixed" | "shortest" (see subdivision.triangulate_quads).
    scale / rotation_z (degrees, about +Z) / location: placement applied last to vertices,
    bones and axes. max_influences: skin weights kept per vertex (renormalised).
    Deterministic given all arguments. Raises ProceduralError on bad input.
    """
    if kind not in KINDS:
        raise ProceduralError(f"unknown creature kind {kind!r} (choose from {', '.join(KINDS)})")
    bad = set(shape) - set(_DEFAULTS)
    if bad:
        raise ProceduralError(f"unknown shape parameter(s): {', '.join(sorted(bad))}")
    try:
        target_triangles = int(target_triangles)
    except (TypeError, ValueError):
        raise ProceduralError("target_triangles must be an integer") from None
    if target_triangles < 1 or target_triangles > 5_000_000:
        raise ProceduralError("target_triangles must be between 1 and 5,000,000")
    if not (np.isfinite(scale) and scale > 0):
        raise ProceduralError("scale must be a positive finite number")
    params = dict(_DEFAULTS)
    params.update(KINDS[kind])
    params.update(shape)
    for k, v in params.items():
        if not np.isfinite(v):
            raise ProceduralError(f"shape parameter {k} must be finite")
    for k in ("body_length", "body_width", "body_height", "leg_length", "leg_thickness", "neck_length",
              "neck_thickness", "head_length", "head_scale", "tail_length", "tail_thickness",
              "knee_scale", "hoof_scale"):
        if params[k] <= 0:
            raise ProceduralError(f"shape parameter {k} must be positive")
    rng = np.random.default_rng(seed)
    cage = _build_cage(params)
    target_quads = max(1, int(round(target_triangles / 2)))
    level = 1
    while level < 6 and N_CAGE_QUADS * 4 ** (level + 1) <= target_quads:
        level += 1
    X = np.concatenate([cage["P"], cage["W"]], axis=1)
    X, quads = catmull_clark(X, cage["quads"], level)
    X = limit_positions(X, quads)
    X, quads, parity = chord_refine(X, quads, target_quads, rng)
    V = X[:, :3]
    W = _prune_weights(X[:, 3:], max_influences)
    tris, t2q = triangulate_quads(quads, triangulation, X=V, parity=parity, rng=rng)

    # landmarks -> level-1 vertex indices
    edges, _, _ = quad_edges(cage["quads"], N_CAGE)
    keys = edges[:, 0] * N_CAGE + edges[:, 1]
    landmarks = {}
    for name, s in cage["specs"].items():
        if s[0] == "v":
            landmarks[name] = int(s[1])
        elif s[0] == "e":
            a, b = sorted(s[1:])
            e = int(np.searchsorted(keys, a * N_CAGE + b))
            assert keys[e] == a * N_CAGE + b, name
            landmarks[name] = N_CAGE + e
        else:
            landmarks[name] = N_CAGE + len(edges) + int(s[1])

    heads, tails = cage["heads"], cage["tails"]
    fwd, left, up = np.eye(3)
    if scale != 1.0 or rotation_z != 0.0 or np.any(np.asarray(location) != 0):
        V = place(V, scale, rotation_z, location)
        heads = place(heads, scale, rotation_z, location)
        tails = place(tails, scale, rotation_z, location)
        fwd, left, up = place(np.eye(3), 1.0, rotation_z)
    return Creature(
        kind=kind, params=params, vertices=np.ascontiguousarray(V), quads=quads, triangles=tris,
        tri_to_quad=t2q, landmarks=landmarks, bones=list(BONES), bone_heads=heads, bone_tails=tails,
        bone_parents=BONE_PARENTS.copy(), bone_rest=bone_rest_matrices(heads, tails), weights=W,
        forward=fwd, left=left, up=up, level=level,
    )


def marker_pairs(creature_a: Creature, creature_b: Creature, count: int | None = None) -> np.ndarray:
    """Marker pairs ``(K,2)`` int64 ``(vertex in a, vertex in b)`` at corresponding points.

    count None: every named landmark (sorted by name, ~60). A smaller count keeps a spread
    subset of the landmarks (farthest-point order on ``a``); a larger one (up to
    ``n_level1`` = 690) adds cage and level-1 points in farthest-point order. Both creatures
    come from the same cage topology, so both columns hold the same indices.
    """
    if not isinstance(creature_a, Creature) or not isinstance(creature_b, Creature):
        raise ProceduralError("marker_pairs needs two Creature objects")
    names = sorted(creature_a.landmarks)
    ids = np.array([creature_a.landmarks[n] for n in names], dtype=np.int64)
    if count is None:
        return np.stack([ids, ids], axis=1)
    count = int(count)
    n1 = creature_a.n_level1
    if count < 1 or count > n1:
        raise ProceduralError(f"marker count must be between 1 and {n1}")
    P = creature_a.vertices[:n1]
    if count <= len(ids):
        pool = ids
        chosen = [pool[0]]
    else:
        pool = np.arange(n1, dtype=np.int64)
        chosen = list(ids)
    d = np.min(np.linalg.norm(P[pool][:, None, :] - P[np.array(chosen)][None, :, :], axis=2), axis=1)
    while len(chosen) < count:
        j = int(np.argmax(d))
        chosen.append(int(pool[j]))
        d = np.minimum(d, np.linalg.norm(P[pool] - P[pool[j]], axis=1))
    out = np.array(chosen, dtype=np.int64)
    return np.stack([out, out], axis=1)


def bump(vertices: np.ndarray, triangles: np.ndarray, center: int, height: float, radius: float) -> np.ndarray:
    """A smooth bump: vertices within ``radius`` (Euclidean) of vertex ``center`` move along the
    center's unit normal by ``height * (1 - (d/radius)^2)^3``; the apex moves by exactly
    ``height``. Returns new ``(n,3)`` vertices."""
    V = np.asarray(vertices, dtype=np.float64)
    if not (0 <= int(center) < len(V)):
        raise ProceduralError("bump center is not a vertex index")
    if not (radius > 0 and np.isfinite(radius) and np.isfinite(height)):
        raise ProceduralError("bump radius must be positive and height finite")
    F = np.asarray(triangles, dtype=np.int64)
    F = F[np.any(F == center, axis=1)]
    n = vertex_normals(V, F)[center]
    d = np.linalg.norm(V - V[center], axis=1) / radius
    fall = np.where(d < 1, (1 - np.minimum(d, 1) ** 2) ** 3, 0.0)
    return V + height * fall[:, None] * n[None, :]
