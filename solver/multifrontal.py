"""A small multifrontal sparse Cholesky (numpy + LAPACK/BLAS); chosen through ``sparse.factorize``.

Why: the fitting matrix (fitted vertices + fourth vertices, neighbours sharing a vertex) is
refactored five times per fit. SuperLU and the bundled cholespy (reference BLAS) spend most
of their time in slow dense kernels; here every front is factored with numpy's optimised dense
Cholesky / triangular solve / GEMM. The fill-reducing order (``ordering="auto"``, issue 12) is
SuperLU's minimum degree on A + A^T (from an incomplete factorization that keeps no fill: the order
only); the elimination tree (a union-find over a minimum spanning tree) and the factor's column
counts (the skeleton method, vectorised) are computed here; the fronts are small whole subtrees
and relaxed supernodes above them. ``"nested_dissection"``
(also the fallback): a geometric nested dissection (the unknowns have positions) whose tree is
the elimination tree. The symbolic analysis is done once per sparsity pattern;
``factor(values)`` is numeric only.

Shapes: the matrix is (N, N) SPD given as scipy CSC with sorted indices; positions (N, 3).
The BLAS thread limit (one thread: the fronts are small) is the caller's: ``sparse.MultifrontalFactor``.
"""

import numpy as np
import scipy.sparse as sp
from scipy.linalg.blas import dsyrk, dtrsm
from scipy.linalg.lapack import dpotrf

from .errors import MeshError

__all__ = ["nested_dissection", "MultifrontalCholesky"]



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


def _one_sided(A):
    """(k, r, c): the stored entries of the canonical CSC matrix A (N, N) whose mirror is not
    stored: their indices k in ``A.data`` (sorted) and positions (r, c), int64. Empty for a
    structurally symmetric A (the usual case: one transpose and a comparison)."""
    P = sp.csc_matrix((np.ones(A.nnz, np.int8), A.indices, A.indptr), shape=A.shape)
    PT = P.T.tocsc()
    PT.sort_indices()
    if np.array_equal(PT.indptr, A.indptr) and np.array_equal(PT.indices, A.indices):
        z = np.zeros(0, np.int64)
        return z, z, z
    D = (P - PT).tocoo()
    sel = D.data > 0                                # stored at (r, c), not at (c, r)
    r, c = D.row[sel].astype(np.int64), D.col[sel].astype(np.int64)
    N = A.shape[0]
    keys = np.repeat(np.arange(N, dtype=np.int64), np.diff(A.indptr)) * N + A.indices
    k = np.searchsorted(keys, c * N + r)            # CSC order: keys ascending
    o = np.argsort(k)
    return k[o], r[o], c[o]


def _permuted_lower(A, inv):
    """The lower triangle of the permuted matrix over the union of the stored pattern and its
    transpose (an entry stored on one side only is mirrored). A: canonical CSC (N, N) (sorted
    indices, no duplicates); inv (N,): the new position of each unknown. Returns (src (e,) index
    of each lower entry's value in ``A.data`` -- for an entry stored on both sides the one stored
    at the permuted-lower position --, prow (e,), pcol (e,)) sorted by column, then row.

    Only the entries stored at a lower (or diagonal) permuted position and the one-sided ones
    take part (about half of the entries; no duplicate positions), so one sort of their keys."""
    N = A.shape[0]
    pr = inv[A.indices]
    pc = np.repeat(inv, np.diff(A.indptr))
    keep = pr >= pc
    keep[_one_sided(A)[0]] = True                   # mirrored where it lands in the upper part
    src = np.flatnonzero(keep)
    pr, pc = pr[src], pc[src]
    prow, pcol = np.maximum(pr, pc), np.minimum(pr, pc)
    o = np.argsort(pcol * N + prow)                 # column-major: by column, then row
    return src[o], prow[o], pcol[o]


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


def _dissection_plan(pos, arow, acol, leaf):
    """(order, bounds, parent) of the geometric nested dissection: node i eliminates the
    permuted columns bounds[i]:bounds[i+1]; parent (n_nodes,) -1 for roots (post-order)."""
    order, node, depth, label = nested_dissection(pos, arow, acol, leaf)
    bounds, parent, _children = _elimination_tree(node[order], depth[order], label[order])
    return order, bounds, parent


def _postorder(parent):
    """A post-order (N,) of the forest ``parent`` (N,) (-1 = root, parent[j] > j): the
    reversed depth-first pre-order from a virtual root above the roots (every node after all
    its descendants, every subtree contiguous)."""
    from scipy.sparse.csgraph import depth_first_order
    N = parent.size
    src = np.where(parent >= 0, parent, N)
    G = sp.csr_matrix((np.ones(N), (src, np.arange(N))), shape=(N + 1, N + 1))
    pre = depth_first_order(G, N, directed=True, return_predecessors=False)
    return np.ascontiguousarray(pre[1:][::-1]).astype(np.int64)


def _subtree_sizes(parent):
    """(N,) number of columns in each column's subtree (itself included); parent[j] > j."""
    N = parent.size
    size = np.ones(N, np.int64)
    for j, p in enumerate(parent.tolist()):
        if p >= 0:
            size[p] += size[j]
    return size


def _supernodes(parent, cc, leaf=128, size=None):
    """Bounds (n_nodes + 1,) of the fronts for a post-ordered elimination tree.

    parent: (N,) column etree (parent[j] > j, -1 = root; post-order: every subtree is the
    contiguous range ending at its root); cc: (N,) column counts of the factor (diagonal
    included). Whole subtrees of at most ``leaf`` columns become one front (few Python steps
    for the many small leaves a minimum degree order has); above them, fundamental supernodes
    (chains of equal structure) are merged with the next one when it is their parent and few
    explicit zeros result (CHOLMOD's relaxation rule). Any partition into consecutive columns
    is correct (the symbolic analysis computes the exact structures); this one only decides
    the fronts' sizes."""
    N = parent.size
    if size is None:
        size = _subtree_sizes(parent)
    j = np.arange(N)
    psize = np.where(parent >= 0, size[np.maximum(parent, 0)], leaf + 1)
    top = (size <= leaf) & (psize > leaf)             # roots of the small subtrees
    block_start = np.zeros(N + 1, bool)
    block_start[(j - size + 1)[top]] = True
    covered = np.zeros(N + 1, np.int64)
    np.add.at(covered, (j - size + 1)[top], 1)
    np.add.at(covered, j[top] + 1, -1)
    covered = np.cumsum(covered[:N]) > 0
    nchild = np.bincount(parent[parent >= 0], minlength=N)
    same = np.zeros(N, bool)                          # column j+1 continues j's supernode
    same[:-1] = (parent[:-1] == j[:-1] + 1) & (cc[:-1] == cc[1:] + 1) & (nchild[1:] == 1)
    brk = np.ones(N + 1, bool)                        # a front starts at column k
    brk[1:N] = ~same[:-1]
    brk[1:N] &= ~(covered[1:] & ~block_start[1:N])    # inside a block: no new front
    brk[1:N] |= block_start[1:N]
    brk[1:N] |= covered[:-1] & ~covered[1:]           # leaving a block
    starts = np.flatnonzero(brk[:N])
    ends = np.r_[starts[1:], N]
    csum = np.r_[0, np.cumsum(cc.astype(np.int64))]
    out = [0]
    a = 0                                             # current group [a, b)
    for s, e in zip(starts[1:].tolist(), ends[1:].tolist()):
        if parent[s - 1] == s and not covered[s] and not covered[s - 1]:
            ncol = e - a
            dense = ncol * (ncol + 1) // 2 + ncol * (int(cc[e - 1]) - 1)
            z = 1.0 - (csum[e] - csum[a]) / dense
            if (ncol <= 4 or (ncol <= 16 and z < 0.8) or (ncol <= 48 and z < 0.1)
                    or z < 0.05):
                continue                              # merged: the group grows to [a, e)
        out.append(s)
        a = s
    out.append(N)
    return np.asarray(out, np.int64)


def _minimum_degree_order(A):
    """SuperLU's minimum degree order of A + A^T (N,) (new position -> original unknown), or None
    when SuperLU cannot give one. Taken from an incomplete factorization that drops every
    off-diagonal entry (``spilu``: the same ``perm_c`` as a full ``splu``, about a third of its
    time; the factor itself is thrown away)."""
    import scipy.sparse.linalg as spla
    N = A.shape[0]
    if N < 2:
        return None
    try:
        ilu = spla.spilu(A, permc_spec="MMD_AT_PLUS_A", drop_tol=1e300, fill_factor=1.0,
                         options=dict(SymmetricMode=True), diag_pivot_thresh=0.0)
    except RuntimeError:
        return None
    perm_c = np.asarray(ilu.perm_c, np.int64)
    if perm_c.shape != (N,) or not np.array_equal(np.sort(perm_c), np.arange(N)):
        return None
    return np.argsort(perm_c)


def _lower_rows(prow, pcol, N):
    """The strictly lower part of the pattern (prow, pcol) (:func:`_permuted_lower`'s positions:
    each once, sorted by column then row) as a CSR matrix (N, N) of int8 ones: row i holds its
    columns k < i, increasing (a CSC matrix turned into CSR: a stable counting sort)."""
    off = prow != pcol
    r, c = prow[off], pcol[off]
    return sp.csc_matrix((np.ones(r.size, np.int8), r, np.searchsorted(c, np.arange(N + 1))),
                         shape=(N, N)).tocsr()


def _etree(low):
    """The elimination tree (N,) (parent, -1 at roots) of the symmetric pattern whose strictly
    lower part is ``low`` (CSR, :func:`_lower_rows`).

    Liu's rule (column i adopts the root of every subtree that holds one of its lower neighbours)
    depends only on which of the vertices 0..i-1 are connected through vertices < i, so it is run
    on a minimum spanning tree of the graph with edge weights max(i, k) (the same connectivity
    below every threshold, N - 1 edges instead of nnz): scipy's spanning tree (the weights are
    the row numbers, already in order), then one union-find pass with path compression."""
    from scipy.sparse.csgraph import minimum_spanning_tree
    N = low.shape[0]
    rows = np.repeat(np.arange(1, N + 1, dtype=np.float64), np.diff(low.indptr))   # > 0: an edge
    T = minimum_spanning_tree(sp.csr_matrix((rows, low.indices, low.indptr), shape=(N, N))).tocoo()
    hi = np.maximum(T.row, T.col).astype(np.int64)
    lo = np.minimum(T.row, T.col).astype(np.int64)
    o = np.argsort(hi, kind="stable")
    parent = [-1] * N
    anc = list(range(N))
    for k, i in zip(lo[o].tolist(), hi[o].tolist()):
        r = k
        while anc[r] != r:
            r = anc[r]
        while anc[k] != r:                            # path compression
            anc[k], k = r, anc[k]
        if r != i:
            parent[r] = i
            anc[r] = i
    return np.asarray(parent, np.int64)


def _column_counts(low, parent, size):
    """Column counts (N,) of the Cholesky factor (diagonal included) of the symmetric pattern whose
    strictly lower part is ``low`` (CSR, :func:`_lower_rows`), for a post-ordered elimination
    tree ``parent`` (N,) with subtree sizes ``size`` (N,).

    The skeleton method of Gilbert, Ng and Peyton, vectorised: the row subtree of row i is the
    union of the tree paths from its leaves up to i; a neighbour k of row i (k < i, in post-order)
    is a leaf when its subtree starts after every earlier neighbour's (a running maximum per
    row); each leaf adds one to its path, each further leaf of the same row removes one at the
    lowest common ancestor with the previous leaf (found by binary lifting), every column counts
    itself, and the counts are the subtree sums of these differences."""
    N = parent.size
    j = np.arange(N, dtype=np.int64)
    first = j - size + 1                              # first column of each subtree
    ri = np.repeat(j, np.diff(low.indptr))
    kc = low.indices.astype(np.int64)
    key = ri * (N + 1) + first[kc] + 1                # per row: increasing k, first[k] in [0, N)
    run = np.maximum.accumulate(key) if key.size else key
    before = np.empty_like(run)
    before[1:] = run[:-1]
    if run.size:
        starts = np.r_[True, ri[1:] != ri[:-1]]
        before[starts] = ri[starts] * (N + 1)         # no earlier neighbour in the row
    leaf = key > before
    lr, lk = ri[leaf], kc[leaf]
    delta = np.bincount(lk, minlength=N).astype(np.int64)
    later = np.flatnonzero(np.r_[False, lr[1:] == lr[:-1]])
    a, b = lk[later - 1], lk[later]                   # previous leaf < this leaf, same row
    if a.size:
        # binary lifting: the lowest ancestor of a whose label is >= b is the common ancestor
        up = np.append(np.where(parent >= 0, parent, N), N)
        levels = [up]
        while not np.all(levels[-1][:-1] == N) and len(levels) < 64:
            levels.append(levels[-1][levels[-1]])
        for U in reversed(levels):
            cand = U[a]
            a = np.where(cand < b, cand, a)
        delta -= np.bincount(parent[a], minlength=N)
    nonroot = parent >= 0
    nchild = np.bincount(parent[nonroot], minlength=N)
    delta += nchild == 0                              # a leaf of the tree: its own diagonal
    delta -= np.bincount(parent[nonroot], minlength=N)
    cs = np.cumsum(delta)
    return cs - np.where(first > 0, cs[np.maximum(first - 1, 0)], 0)


def _minimum_degree_plan(A):
    """(order, bounds, None, (src, prow, pcol)) from SuperLU's minimum degree ordering of A + A^T
    (post-ordered), with :func:`_permuted_lower` of that order, or None when SuperLU gives none
    (the caller falls back to the dissection).

    The order comes from ``spilu`` (:func:`_minimum_degree_order`); the elimination tree, its
    post-order and the column counts that size the supernodes are computed here
    (:func:`_etree`, :func:`_column_counts`); the exact structures of the fronts are computed
    by the symbolic analysis."""
    order = _minimum_degree_order(A)
    if order is None:
        return None
    N = A.shape[0]
    j = np.arange(N)
    inv = np.empty(N, np.int64)
    inv[order] = j
    src, prow, pcol = _permuted_lower(A, inv)
    parent = _etree(_lower_rows(prow, pcol, N))
    size = _subtree_sizes(parent)
    nonroot = parent >= 0
    # post-order: each subtree the range of columns ending at its root (an equivalent order, the
    # same fill; SuperLU's minimum degree order usually needs it)
    if not np.all(j[nonroot] - size[nonroot] >= (j - size)[parent[nonroot]]):
        post = _postorder(parent)
        rank = np.empty(N, np.int64)
        rank[post] = j
        order = order[post]
        parent = np.where(parent[post] >= 0, rank[np.maximum(parent[post], 0)], -1)
        size = size[post]                             # subtree sizes do not depend on labels
        # the lower triangle relabelled (a factor entry's row is an ancestor of its column:
        # still below the diagonal), sorted again by column, then row
        prow, pcol = rank[prow], rank[pcol]
        o = np.argsort(pcol * N + prow)
        src, prow, pcol = src[o], prow[o], pcol[o]
    cc = _column_counts(_lower_rows(prow, pcol, N), parent, size)
    return order, _supernodes(parent, cc, size=size), None, (src, prow, pcol)


class MultifrontalCholesky:
    """Symbolic analysis of an SPD pattern; ``factor(data)`` then ``solve(b)``.

    A: scipy CSC (N, N), symmetric pattern, sorted indices; its ``data`` array layout is
    what ``factor`` expects. pos: (N, 3) positions of the unknowns (for the dissection; may be
    None with the minimum degree order). ordering: "auto" / "minimum_degree" (SuperLU's minimum
    degree; falls back to the dissection when SuperLU gives no order) or "nested_dissection".
    ``self.ordering`` says which was used.
    """

    def __init__(self, A, pos=None, leaf=64, ordering="auto"):
        A = sp.csc_matrix(A)
        A.sort_indices()
        N = A.shape[0]
        self.N = N
        self.nnz = A.nnz
        self._plan = None  # the concurrent subtrees of factor(threads > 1), made on first use
        order, bounds, parent, lower = self._ordering(A, pos, leaf, ordering)
        self.perm = order
        if lower is None:
            inv = np.empty(N, np.int64)
            inv[order] = np.arange(N)
            lower = _permuted_lower(A, inv)
        self._src, prow, pcol = lower
        self._lower_cache = {}   # update size u -> its lower triangle's indices (_lower_entries)
        self._setup_fronts(prow, pcol, bounds, parent)
        # the factorization needs only the flat indices
        self._lower_cache = {u: (None, flat) for u, (_mask, flat) in self._lower_cache.items()}
        self._factors = None

    def _ordering(self, A, pos, leaf, ordering):
        """(order, bounds, parent or None, the permuted lower triangle or None) of the chosen
        fill-reducing ordering; sets ``ordering``."""
        if ordering in ("auto", "minimum_degree"):
            plan = _minimum_degree_plan(A)
            if plan is not None:
                self.ordering = "minimum_degree"
                return plan
        if pos is None:
            raise MeshError("the nested dissection ordering needs the unknowns' positions")
        self.ordering = "nested_dissection"
        acol = np.repeat(np.arange(A.shape[0], dtype=np.int64), np.diff(A.indptr))
        return _dissection_plan(pos, A.indices.astype(np.int64), acol, leaf) + (None,)

    def _setup_fronts(self, prow, pcol, bounds, parent):
        """Per tree node (post-order) its front: the node's columns p0:p1 plus the rows below
        (``structs``), where its matrix entries go (``flat``) and how its children's updates map
        into it. prow/pcol: the permuted lower entries sorted by column. parent None (the minimum
        degree order): the assembly tree follows from the structure, a node's parent being the
        node that eliminates the first row of its update (always a later node)."""
        N, n_nodes = self.N, bounds.size - 1
        children = [[] for _ in range(n_nodes)]
        node_of = None
        if parent is not None:
            for i in range(n_nodes):
                if parent[i] >= 0:
                    children[parent[i]].append(i)
        else:
            parent = np.full(n_nodes, -1, np.int64)
            node_of = np.repeat(np.arange(n_nodes), np.diff(bounds))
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
            if st.size and node_of is not None:
                parent[i] = node_of[st[0]]
                children[parent[i]].append(i)
            f_idx = np.concatenate([np.arange(p0, p1), st])
            f = f_idx.size
            loc[f_idx] = np.arange(f)
            flat = (pcol[e0:e1] - p0) * f + loc[prow[e0:e1]]     # (row, col), column-major
            kids = [c for c in children[i] if structs[c].size]   # children with an update
            child_maps = [self._update_map(loc[structs[c]], f) for c in kids]
            self.nodes.append((p0, p1, f, flat, np.arange(e0, e1), child_maps, kids))
            loc[f_idx] = -1
        self.structs = structs
        self.parent = parent

    def _update_map(self, cm, f):
        """Where a child's update (u, u) goes in its parent front (f, f): cm (u,) its rows'
        (increasing) positions in the front. Returns (pidx, u): the column-major flat positions in
        the front of the update's lower triangle, in the update's column-major order (the order of
        :meth:`_lower_entries`); int32 when the front allows."""
        u = cm.size
        dt = np.int32 if f * f < 2 ** 31 else np.int64
        cm = cm.astype(dt)
        # entry (row c, column r <= c) of the update goes to front column cm[r], row cm[c]
        return (cm[:, None] * dt(f) + cm)[self._lower_entries(u)[0]], u

    def _lower_entries(self, u):
        """(mask, flat) of the lower triangle of a (u, u) matrix in column-major order: mask
        (u, u) bool, True at [r, c] for r <= c (column r, row c), and flat = r * u + c its
        column-major flat indices, in that order (cached per size u)."""
        got = self._lower_cache.get(u)
        if got is None:
            mask = np.triu(np.ones((u, u), bool))
            flat = np.flatnonzero(mask)
            got = self._lower_cache[u] = (mask, flat.astype(np.int32) if u * u < 2 ** 31 else flat)
        return got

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
        if self.ordering != "nested_dissection" or len(kids) < 2 or sub[n - 1] < min_work:   # small problems: not worth threads
            return []
        kids = sorted(kids, key=lambda c: -sub[c])[:2]
        return [(int(first[c]), c + 1) for c in kids]

    def _factor_range(self, lo, hi, vals, updates, factors):
        for i in range(lo, hi):
            p0, p1, f, flat, erange, child_maps, kids = self.nodes[i]
            if factors[i] is not None:
                continue
            F = np.zeros((f, f), order="F")
            Fflat = F.T.ravel()                  # column-major view of F
            Fflat[flat] = vals[erange]
            for (pidx, u), c in zip(child_maps, kids):
                # extend-add: the child's lower triangle at its flat positions in this front
                # (distinct within one child: one scatter-add; an entry sums its children in
                # child order)
                np.add.at(Fflat, pidx, updates.pop(c).T.ravel().take(self._lower_entries(u)[1]))
            npv = p1 - p0
            L11, info = dpotrf(F[:npv, :npv], lower=1, clean=1, overwrite_a=0)
            if info != 0:
                raise MeshError("the system is not positive definite (numerically singular)")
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
        if threads > 1:
            if self._plan is None:
                self._plan = self._parallel_plan()
            if self._plan:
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
