"""A small multifrontal sparse Cholesky (numpy + LAPACK/BLAS); chosen through ``sparse.factorize``.

Why: the fitting matrix (fitted vertices + fourth vertices, neighbours sharing a vertex) is
refactored five times per fit. SuperLU and the bundled cholespy (reference BLAS) spend most
of their time in slow dense kernels; here the fill-reducing order is a geometric nested
dissection (the unknowns have positions), the elimination tree is the dissection tree, and
every front is factored with numpy's optimised dense Cholesky / triangular solve / GEMM.
The symbolic analysis is done once per sparsity pattern; ``factor(values)`` is numeric only.

Shapes: the matrix is (N, N) SPD given as scipy CSC with sorted indices; positions (N, 3).
The BLAS thread limit (one thread: the fronts are small) is the caller's: ``sparse.MultifrontalFactor``.
"""

import numpy as np
import scipy.sparse as sp
from scipy.linalg.blas import dsyrk, dtrsm
from scipy.linalg.lapack import dpotrf

from .errors import MeshError

__all__ = ["nested_dissection", "MultifrontalCholesky"]

# child updates up to this size are scattered in one fancy-indexing call, larger ones one
# contiguous column run at a time (fewer Python calls vs. less memory traffic)
_SMALL_UPDATE = 100


def _undirected_edges(rows, cols, N):
    """Each undirected edge once (int32 rows < cols), whichever direction(s) the caller stored: a
    pattern that is symmetric in value but not in structure (scipy's sparse products drop entries
    that sum to exactly 0.0, which happens on one side of the diagonal only) must still be
    separated. Self-loops are dropped."""
    rows = np.asarray(rows, np.int64)
    cols = np.asarray(cols, np.int64)
    lo, hi = np.minimum(rows, cols), np.maximum(rows, cols)
    ekey = np.unique(lo[lo != hi] * N + hi[lo != hi])
    return (ekey // N).astype(np.int32), (ekey % N).astype(np.int32)


def _active_parts(label, active, leaf):
    """The active nodes grouped by label: (idx (a,) sorted by label, part (a,) part number, small
    (a,) bool: in a part of at most ``leaf`` nodes)."""
    idx = np.flatnonzero(active)
    idx = idx[np.argsort(label[idx], kind="stable")]
    lab = label[idx]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    cnt = np.diff(np.r_[starts, idx.size])
    part = np.repeat(np.arange(starts.size), cnt)
    return idx, part, cnt[part] <= leaf


def _best_split(pos, idx, part, rows, cols, N, axes):
    """Split every part (nodes idx (a,) in contiguous groups ``part``) at a
    coordinate median; keep per part the split whose one-sided separator is smallest.
    Returns (side (a,) 0|1 per node, sep (N,) bool: separator nodes)."""
    starts = np.flatnonzero(np.r_[True, part[1:] != part[:-1]])
    cnt = np.diff(np.r_[starts, idx.size])
    part = np.repeat(np.arange(starts.size), cnt)       # renumbered 0..p-1
    P = pos[idx]
    nparts = starts.size
    best_size = np.full(nparts, np.iinfo(np.int64).max)
    best_side = np.zeros(idx.size, np.int64)
    best_sep = np.zeros(N, bool)
    side = np.full(N, -1, np.int8)
    for a in range(3 if axes == "best" else 1):
        if axes == "best":
            coord = P[:, a]
        else:
            lo = np.minimum.reduceat(P, starts, axis=0)
            hi = np.maximum.reduceat(P, starts, axis=0)
            coord = P[np.arange(idx.size), np.argmax(hi - lo, axis=1)[part]]
        o = np.lexsort((coord, part))
        rank = np.empty(idx.size, np.int64)
        rank[o] = np.arange(idx.size) - starts[part[o]]
        side_local = (rank >= cnt[part] // 2).astype(np.int64)
        side[idx] = side_local
        sr = side[rows]
        cross = np.flatnonzero(sr != side[cols])
        cr, cc, scr = rows[cross], cols[cross], sr[cross]
        for want in (0, 1):                  # one-sided separator from either half
            cand = np.zeros(N, bool)
            cand[cr[scr == want]] = True
            cand[cc[scr != want]] = True
            size = np.bincount(part, weights=cand[idx], minlength=nparts)
            better = size < best_size
            if better.any():
                best_size[better] = size[better]
                bp = better[part]
                best_side[bp] = side_local[bp]
                nodes = idx[bp]
                best_sep[nodes] = cand[nodes]
    return best_side, best_sep


def _tree_order(label, depth):
    """(order (N,) elimination order, node (N,) tree-node id in post-order) from the dissection's
    labels and depths."""
    N = label.shape[0]
    D = int(depth.max()) + 1
    key = (label << (D - depth)) | ((np.int64(1) << (D - depth)) - 1)
    order = np.lexsort((-depth, key))
    # tree-node id per node: (key, depth) groups, numbered in post-order
    ks, ds = key[order], depth[order]
    newnode = np.r_[True, (ks[1:] != ks[:-1]) | (ds[1:] != ds[:-1])]
    node = np.empty(N, np.int64)
    node[order] = np.cumsum(newnode) - 1
    return order, node


def nested_dissection(pos, rows, cols, leaf=64, axes="best"):
    """Geometric nested dissection of a graph whose nodes have positions.

    pos: (N, 3); rows, cols: (E,) edges (either or both directions; self-loops ignored).
    Parts larger than ``leaf`` are split at a coordinate median (axes="best": of the x, y
    or z axis, whichever gives the smallest separator; "longest": the longest bounding-box
    axis); the nodes of one half adjacent to the other half form the separator (the
    smaller of the two one-sided separators).
    Returns (order (N,) permutation, node (N,) int64 tree-node id in post-order rank,
    depth (N,), label (N,)).
    """
    N = pos.shape[0]
    rows, cols = _undirected_edges(rows, cols, N)
    label = np.zeros(N, np.int64)
    depth = np.zeros(N, np.int64)
    active = np.ones(N, bool)
    d = 0
    while active.any():
        idx, part, small = _active_parts(label, active, leaf)
        active[idx[small]] = False
        depth[idx[small]] = d
        if small.all():
            break
        idx, part = idx[~small], part[~small]
        side_local, best_sep = _best_split(pos, idx, part, rows, cols, N, axes)
        sep = idx[best_sep[idx]]
        # edges that stay inside one part of the next level (the others never matter again)
        side = np.full(N, -1, np.int8)
        side[idx] = side_local
        side[sep] = -1
        sr = side[rows]
        keep = (sr == side[cols]) & (sr >= 0)
        rows, cols = rows[keep], cols[keep]
        label[idx] = 2 * label[idx] + side_local
        active[sep] = False
        depth[sep] = d
        label[sep] //= 2
        d += 1
        if d > 60:  # cannot happen for sane inputs; keep keys within int64
            rest = np.flatnonzero(active)
            active[rest] = False
            depth[rest] = d
            break
    order, node = _tree_order(label, depth)
    return order, node, depth, label


def _permuted_lower(pr, pc, N):
    """The lower triangle of the permuted matrix over the union of the stored pattern and its
    transpose (an entry stored on one side only is mirrored). pr, pc: (nnz,) permuted row and
    column of each stored entry (CSC order). Returns (src (e,) index of each lower entry's value in
    the stored data -- for an entry stored on both sides the permuted-lower one --, prow (e,),
    pcol (e,)) sorted by column, then row."""
    upper = pr < pc
    prow = np.where(upper, pc, pr)
    pcol = np.where(upper, pr, pc)
    ekey = pcol * N + prow                      # column-major: by column, then row
    o = np.lexsort((upper, ekey))
    ekey = ekey[o]
    first = np.r_[True, ekey[1:] != ekey[:-1]] if ekey.size else np.zeros(0, bool)
    src = o[first]
    return src, prow[src], pcol[src]


def _elimination_tree(nd_sorted, dep_sorted, lab_sorted):
    """The dissection tree: nodes are contiguous ranges of the permuted order (node ids
    ``nd_sorted`` (N,) in that order, with their depths and labels). Returns (bounds (t+1,),
    parent (t,) int64 (-1 at the root), children: list of t lists)."""
    n_nodes = int(nd_sorted[-1]) + 1
    bounds = np.searchsorted(nd_sorted, np.arange(n_nodes + 1))
    dep = dep_sorted[bounds[:-1]]
    lab = lab_sorted[bounds[:-1]]
    ids = {(int(a), int(b)): i for i, (a, b) in enumerate(zip(dep, lab))}
    parent = np.full(n_nodes, -1, np.int64)
    for i in range(n_nodes):
        dd, ll = int(dep[i]), int(lab[i])
        for up in range(1, dd + 1):
            j = ids.get((dd - up, ll >> up))
            if j is not None:
                parent[i] = j
                break
    children = [[] for _ in range(n_nodes)]
    for i in range(n_nodes):
        if parent[i] >= 0:
            children[parent[i]].append(i)
    return bounds, parent, children


class MultifrontalCholesky:
    """Symbolic analysis of an SPD pattern; ``factor(data)`` then ``solve(b)``.

    A: scipy CSC (N, N), symmetric pattern, sorted indices; its ``data`` array layout is
    what ``factor`` expects. pos: (N, 3) positions of the unknowns (for the dissection).
    """

    def __init__(self, A, pos, leaf=64):
        A = sp.csc_matrix(A)
        A.sort_indices()
        N = A.shape[0]
        self.N = N
        self.nnz = A.nnz
        arow = A.indices.astype(np.int64)
        acol = np.repeat(np.arange(N, dtype=np.int64), np.diff(A.indptr))
        order, node, depth, label = nested_dissection(pos, arow, acol, leaf)
        self.perm = order
        inv = np.empty(N, np.int64)
        inv[order] = np.arange(N)
        self._src, prow, pcol = _permuted_lower(inv[arow], inv[acol], N)
        del arow, acol
        bounds, self.parent, children = _elimination_tree(node[order], depth[order], label[order])
        self._setup_fronts(prow, pcol, bounds, children)
        self._factors = None

    def _setup_fronts(self, prow, pcol, bounds, children):
        """Per tree node (post-order) its front: the node's columns p0:p1 plus the rows below
        (``structs``), where its matrix entries go (``flat``) and how its children's updates map
        into it. prow/pcol: the permuted lower entries sorted by column."""
        N = self.N
        n_nodes = len(children)
        col_ptr = np.searchsorted(pcol, np.arange(N + 1))
        structs = [None] * n_nodes
        self.nodes = []
        loc = np.full(N, -1, np.int64)
        for i in range(n_nodes):          # post-order: children first
            p0, p1 = int(bounds[i]), int(bounds[i + 1])
            e0, e1 = int(col_ptr[p0]), int(col_ptr[p1])
            r = prow[e0:e1]
            parts = [r[r >= p1]] + [structs[c] for c in children[i]]
            st = np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
            st = st[st >= p1]
            structs[i] = st
            f_idx = np.concatenate([np.arange(p0, p1), st])
            f = f_idx.size
            loc[f_idx] = np.arange(f)
            flat = (pcol[e0:e1] - p0) * f + loc[prow[e0:e1]]     # (row, col), column-major
            kids = [c for c in children[i] if structs[c].size]   # children with an update
            child_maps = [self._runs(loc[structs[c]]) for c in kids]
            self.nodes.append((p0, p1, f, flat, np.arange(e0, e1), child_maps, kids))
            loc[f_idx] = -1
        self.structs = structs

    @staticmethod
    def _runs(cm):
        """Contiguous runs of a child's (increasing) positions in its parent front:
        (positions, [(c0, c1, a), ...]) meaning child columns c0:c1 -> parent a:a+c1-c0."""
        if cm.size == 0:
            return cm, []
        if cm.size <= _SMALL_UPDATE:
            return cm, None
        br = np.flatnonzero(np.diff(cm) != 1) + 1
        st = np.r_[0, br]
        en = np.r_[br, cm.size]
        return cm, list(zip(st.tolist(), en.tolist(), cm[st].tolist()))

    def _parallel_plan(self, min_work=1e8):
        """Two disjoint subtrees (node ranges) that can be factored concurrently, or []."""
        n = len(self.nodes)
        first = np.arange(n)
        work = np.array([float(f) ** 2 * (p1 - p0) for p0, p1, f, *_ in self.nodes])
        sub = work.copy()
        for i in range(n):                       # post-order: children before parents
            p = self.parent[i]
            if p >= 0:
                first[p] = min(first[p], first[i])
                sub[p] += sub[i]
        kids = [c for c in range(n) if self.parent[c] == n - 1]
        if len(kids) < 2 or sub[n - 1] < min_work:   # small problems: not worth threads
            return []
        kids = sorted(kids, key=lambda c: -sub[c])[:2]
        return [(int(first[c]), c + 1) for c in kids]

    def _factor_range(self, lo, hi, vals, updates, factors):
        for i in range(lo, hi):
            p0, p1, f, flat, erange, child_maps, kids = self.nodes[i]
            if factors[i] is not None:
                continue
            F = np.zeros((f, f), order="F")
            F.T.ravel()[flat] = vals[erange]
            for (cm, runs), c in zip(child_maps, kids):
                U = updates.pop(c)
                if runs is None:                 # small update: one scatter of the whole block
                    F[cm[:, None], cm[None, :]] += U
                else:
                    for c0, c1, a in runs:       # lower triangle, one column run at a time
                        F[cm[c0:], a:a + (c1 - c0)] += U[c0:, c0:c1]
            npv = p1 - p0
            L11, info = dpotrf(F[:npv, :npv], lower=1, clean=1, overwrite_a=0)
            if info != 0:
                raise MeshError("the system is not positive definite (numerically singular); "
                                "check for unpaired loose geometry")
            if f > npv:
                L21 = dtrsm(1.0, L11, F[npv:, :npv], side=1, lower=1, trans_a=1)
                updates[i] = dsyrk(-1.0, L21, beta=1.0, c=F[npv:, npv:], lower=1, overwrite_c=1)
            else:
                L21 = np.zeros((0, npv))
            factors[i] = (L11, L21)               # column-major, as LAPACK returns them

    def factor(self, data, threads=1):
        """Numeric factorization for values ``data`` (aligned with A.data). Fronts are
        column-major; only their lower triangles are formed and used. With threads > 1
        the root's two largest subtrees are factored concurrently (LAPACK releases the GIL)."""
        vals = np.asarray(data, dtype=np.float64)[self._src]
        updates = {}
        factors = [None] * len(self.nodes)
        if not hasattr(self, "_plan"):
            self._plan = self._parallel_plan()
        if threads > 1 and self._plan:
            from concurrent.futures import ThreadPoolExecutor
            with ThreadPoolExecutor(max_workers=len(self._plan)) as ex:
                futs = [ex.submit(self._factor_range, lo, hi, vals, updates, factors)
                        for lo, hi in self._plan]
                for fu in futs:
                    fu.result()
        self._factor_range(0, len(self.nodes), vals, updates, factors)
        self._factors = factors
        return self

    def solve(self, b):
        """Solve A x = b for b (N,) or (N, k)."""
        if self._factors is None:
            raise RuntimeError("factor() first")
        b = np.asarray(b, dtype=np.float64)
        one = b.ndim == 1
        y = (b[:, None] if one else b)[self.perm].copy()
        self._substitute(y)
        x = np.empty_like(y)
        x[self.perm] = y
        return x[:, 0] if one else x

    def _substitute(self, y):
        for (p0, p1, f, *_), (L11, L21), st in zip(self.nodes, self._factors, self.structs):
            yp = dtrsm(1.0, L11, y[p0:p1], lower=1)
            y[p0:p1] = yp
            if st.size:
                y[st] -= L21 @ yp
        for (p0, p1, f, *_), (L11, L21), st in zip(reversed(self.nodes), reversed(self._factors),
                                                   reversed(self.structs)):
            r = y[p0:p1]
            if st.size:
                r = r - L21.T @ y[st]
            y[p0:p1] = dtrsm(1.0, L11, r, lower=1, trans_a=1)
