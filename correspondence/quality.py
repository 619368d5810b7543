"""Where a fitted correspondence is weak: per-vertex gaps, unpaired triangles, worst regions,
and the coverage statistics in words; no bpy.

    fit_quality(corr, Vs, Fs, Vt, Ft, markers=None) -> FitQuality
    gap_colors(gap) -> (n, 3) RGB;   UNPAIRED_COLOR, GAP_FULL_SCALE (legend)
    coverage_sentence(stats) -> str;  describe_regions(regions) -> list of str

All gaps are fractions of the other mesh's bounding-box diagonal (the "size" the sentences
speak of), measured in the frame the fitted vertices live in: the other mesh as placed at fit
time.
"""

from dataclasses import dataclass, field

import numpy as np

from scipy.spatial import cKDTree

from ..solver.mesh import bounding_box_diagonal
from .closest import closest_points_fast
from .errors import StaleCorrespondenceError
from .geometry import as_mesh

__all__ = ["FitQuality", "fit_quality", "gap_colors", "coverage_sentence", "describe_regions",
           "UNPAIRED_COLOR", "GAP_FULL_SCALE", "GAP_COLORS"]

# Colour legend of the gap map: a vertex on the other surface is green, one at half the full
# scale yellow, one at or beyond the full scale red; triangles paired with nothing are magenta.
GAP_FULL_SCALE = 0.01            # 1 % of the size
GAP_COLORS = ((0.05, 0.7, 0.15), (0.95, 0.85, 0.1), (0.9, 0.1, 0.05))
UNPAIRED_COLOR = (0.85, 0.1, 0.85)
# Regions: gaps below this never count as weak; regions are at least this far apart.
MIN_REGION_GAP = 0.002           # 0.2 % of the size
REGION_RADIUS = 0.1              # 10 % of the size


@dataclass
class FitQuality:
    """Per-vertex / per-triangle view of a fit.

    source_gap (ns,), target_gap (nt,): each vertex's distance to the other surface (the fitted
        mesh's vertices: to the other mesh; the other mesh's: to the fitted mesh), fraction of
        the other mesh's diagonal; NaN where not measured (loose vertices).
    source_paired (ms,), target_paired (mt,): bool, the triangle has a partner.
    regions: up to ``n_regions`` dicts, worst first: ``gap`` (fraction), ``mesh`` ("source" |
        "target": which mesh shows the gap), ``vertex`` (its vertex), ``marker`` (index into
        the markers passed, nearest to the gap; -1 without markers), ``marker_distance``
        (fraction of the size).
    """
    source_gap: np.ndarray
    target_gap: np.ndarray
    source_paired: np.ndarray
    target_paired: np.ndarray
    regions: list = field(default_factory=list)


def _paired(pairs, col, m):
    out = np.zeros(m, dtype=bool)
    if len(pairs):
        out[pairs[:, col]] = True
    return out


#: points per block of :func:`near_surface_distance`: its temporaries (about 12 candidate
#: triangles a point, a few (candidates, 3) float64 arrays each) stay near 15 MB whatever the mesh
#: size. The gap map of a 2.8M-triangle target: one block for all 1.4M points held 6.2 GiB at the
#: peak and took 23 s; blocks of 4,096: 0.8 GiB, 6-8 s (blocks of 16k-64k: 7.5-9.5 s)
NEAR_BLOCK = 1 << 12


def near_surface_distance(P, V, F, k=2):
    """Distance of each point P (p, 3) to the surface (V, F), searched on the triangles around
    its ``k`` nearest vertices (their 1-rings): exact unless the closest triangle touches none
    of them (then an upper bound). One k-d tree query and ~6 k point-triangle tests per point,
    :data:`NEAR_BLOCK` points at a time (memory bounded by the block, not by the mesh): the gap
    map's cost stays a small part of the fit's. Returns (p,)."""
    P = np.asarray(P, dtype=np.float64)
    k = int(min(k, len(V)))
    tree = cKDTree(V)
    # vertex -> incident triangles (CSR)
    order = np.argsort(F.ravel(), kind="stable")
    tri_of = order // 3
    start = np.searchsorted(F.ravel()[order], np.arange(len(V) + 1))
    deg = np.diff(start)
    out = np.empty(len(P))
    for a in range(0, len(P), NEAR_BLOCK):
        out[a:a + NEAR_BLOCK] = _near_block(P[a:a + NEAR_BLOCK], V, F, k, tree, tri_of, start, deg)
    return out


def _near_block(P, V, F, k, tree, tri_of, start, deg):
    """:func:`near_surface_distance` of one block of points."""
    _, nv = tree.query(P, k=k)
    nv = nv.reshape(len(P), k)
    cand_v = nv.ravel()
    cnt = deg[cand_v]
    owner = np.repeat(np.repeat(np.arange(len(P)), k), cnt)
    offs = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    tris = tri_of[np.repeat(start[cand_v], cnt) + offs]
    Q = closest_points_fast(P[owner], V[F[tris, 0]], V[F[tris, 1]], V[F[tris, 2]])
    d = np.linalg.norm(P[owner] - Q, axis=1)
    out = np.full(len(P), np.inf)
    np.minimum.at(out, owner, d)
    lonely = ~np.isfinite(out)  # points whose nearest vertices are loose: their distance
    if lonely.any():
        out[lonely] = np.linalg.norm(P[lonely] - V[nv[lonely, 0]], axis=1)
    return out


def fit_quality(corr, Vs, Fs, Vt, Ft, markers=None, n_regions=5):
    """Gaps and pairing of ``corr`` (a fitted Correspondence) on its two reference meshes.

    Vs (ns, 3), Fs (ms, 3), Vt (nt, 3), Ft (mt, 3): the meshes as given to the fit (same
    frames). markers: (K, 2) (source_vertex, target_vertex) in the order the artist sees them
    (default ``corr.markers``); regions name indices into it. The fitted mesh's gaps are the
    fit's own exact distances when it carries them (``corr.fitted_gaps``, right after
    ``fit_correspondence``), else ``near_surface_distance``; the other mesh's gaps (to the
    fitted surface) are ``near_surface_distance``.
    """
    Vs, Fs = as_mesh(Vs, Fs, "source")
    Vt, Ft = as_mesh(Vt, Ft, "target")
    if corr.fitted == "source":
        Ff, Vo, Fo, ocol = Fs, Vt, Ft, 1
    else:
        Ff, Vo, Fo, ocol = Ft, Vs, Fs, 0
    X = corr.fitted_vertices
    if X.shape[0] != (Vs.shape[0] if corr.fitted == "source" else Vt.shape[0]):
        raise StaleCorrespondenceError("fit_quality: the correspondence was made for other meshes")
    diag = max(bounding_box_diagonal(Vo), 1e-300)
    used = np.zeros(X.shape[0], dtype=bool)
    used[Ff.ravel()] = True
    own = corr.fitted_gaps
    if own is not None and np.shape(own) == (X.shape[0],):
        gap_f = np.asarray(own, dtype=np.float64).copy()
    else:
        gap_f = np.full(X.shape[0], np.nan)
        gap_f[used] = near_surface_distance(X[used], Vo, Fo) / diag
    used_o = np.zeros(Vo.shape[0], dtype=bool)
    used_o[Fo.ravel()] = True
    gap_o = np.full(Vo.shape[0], np.nan)
    gap_o[used_o] = near_surface_distance(Vo[used_o], X, Ff) / diag
    pairs = np.asarray(corr.pairs, dtype=np.int64).reshape(-1, 2)
    sp_, tp_ = _paired(pairs, 0, Fs.shape[0]), _paired(pairs, 1, Ft.shape[0])
    if corr.fitted == "source":
        sg, tg = gap_f, gap_o
    else:
        sg, tg = gap_o, gap_f
    M = corr.markers if markers is None else np.asarray(markers, dtype=np.int64).reshape(-1, 2)
    regions = _worst_regions(X, gap_f, Vo, gap_o, corr.fitted, M, ocol, diag, n_regions)
    return FitQuality(sg, tg, sp_, tp_, regions)


def _worst_regions(X, gap_f, Vo, gap_o, fitted, M, ocol, diag, n_regions):
    """Greedy: the largest gap, then the largest one farther than REGION_RADIUS from those
    already chosen, ... (a loop over regions only)."""
    other = "target" if fitted == "source" else "source"
    P = np.vstack([X, Vo])
    g = np.concatenate([gap_f, gap_o])
    g = np.where(np.isfinite(g), g, -1.0)
    which = np.concatenate([np.zeros(len(X), bool), np.ones(len(Vo), bool)])
    index = np.concatenate([np.arange(len(X)), np.arange(len(Vo))])
    marker_pos = Vo[M[:, ocol]] if len(M) else np.zeros((0, 3))
    regions = []
    alive = g >= MIN_REGION_GAP
    for _ in range(int(n_regions)):
        if not alive.any():
            break
        i = int(np.flatnonzero(alive)[np.argmax(g[alive])])
        p = P[i]
        alive &= np.linalg.norm(P - p, axis=1) > REGION_RADIUS * diag
        r = {"gap": float(g[i]), "mesh": other if which[i] else fitted, "vertex": int(index[i]),
             "marker": -1, "marker_distance": float("nan")}
        if len(marker_pos):
            d = np.linalg.norm(marker_pos - p, axis=1)
            j = int(np.argmin(d))
            r["marker"], r["marker_distance"] = j, float(d[j] / diag)
        regions.append(r)
    return regions


def gap_colors(gap):
    """(n, 3) RGB in [0, 1] for gaps (fractions of the size): green at 0, yellow at half of
    GAP_FULL_SCALE, red from GAP_FULL_SCALE on; NaN (not measured) is grey."""
    g = np.asarray(gap, dtype=np.float64)
    t = np.clip(np.nan_to_num(g, nan=0.0) / GAP_FULL_SCALE, 0.0, 1.0)[:, None]
    c0, c1, c2 = (np.asarray(c) for c in GAP_COLORS)
    lo = c0 + (c1 - c0) * np.clip(2 * t, 0, 1)
    hi = c1 + (c2 - c1) * np.clip(2 * t - 1, 0, 1)
    out = np.where(t <= 0.5, lo, hi)
    out[~np.isfinite(g)] = 0.5
    return out


def _pct(x):
    x = 100.0 * float(x)
    if x >= 99.95 or x == 0:
        return f"{x:.0f} %"
    return f"{x:.2g} %" if x < 1 else f"{x:.1f} %"


def coverage_sentence(stats):
    """The fit's coverage as an artist would say it, e.g. "target covered 100 %, source
    covered 97 %, gaps: mean 0.08 %, worst 0.65 % of the size" (plus the marker agreement
    when known). ``stats``: ``Correspondence.stats``."""
    stats = stats or {}
    parts = []
    for side in ("target", "source"):
        v = stats.get(f"{side}_paired_fraction")
        if isinstance(v, (int, float)):
            parts.append(f"{side} covered {_pct(v)}")
    mean, worst = stats.get("mean_distance_relative"), stats.get("max_distance_relative")
    if isinstance(mean, (int, float)) and isinstance(worst, (int, float)):
        parts.append(f"gaps: mean {_pct(mean)}, worst {_pct(worst)} of the size")
    text = ", ".join(parts)
    res = stats.get("marker_residual_relative")
    if isinstance(res, (int, float)):
        from .orientation import RESIDUAL_WARNING
        if res > RESIDUAL_WARNING:
            text += (f"; warning: the markers disagree with any rotation and scale by {_pct(res)} "
                     "of the size (different stances, or misplaced markers?)")
        else:
            text += f"; markers agree with a rotation and scale to {_pct(res)}"
    if stats.get("settle_passes"):
        text += f"; settled in {int(stats['settle_passes'])} extra pass(es)"
    return text


def describe_regions(regions, marker_base=1):
    """One line per weak region: "gap 0.65 % on the target near marker 12"."""
    out = []
    for r in regions:
        near = f" near marker {r['marker'] + marker_base}" if r.get("marker", -1) >= 0 else ""
        out.append(f"gap {_pct(r['gap'])} on the {r['mesh']}{near} (vertex {r['vertex']})")
    return out
