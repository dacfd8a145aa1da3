"""rbadv.sim.assembly: the CSC pattern's scatter of per-tet blocks and its extension by new
entries equal dense assembly."""
import numpy as np
import scipy.sparse as sp

from rbadv.sim.assembly import Pattern


def _dense(tets, free_index, blocks):
    n = int((free_index >= 0).sum())
    A = np.zeros((n, n))
    for t, blk in zip(tets, blocks):
        dofs = (3 * t[:, None] + np.arange(3)).reshape(-1)
        f = free_index[dofs]
        for i in range(12):
            for j in range(12):
                if f[i] >= 0 and f[j] >= 0:
                    A[f[i], f[j]] += blk[i, j]
    return A


def test_scatter_blocks_and_add_sparse_match_dense_assembly():
    rng = np.random.default_rng(3)
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5]])
    N = 6
    free_index = np.arange(3 * N)
    free_index[[0, 1, 2]] = -1  # vertex 0 pinned
    free_index[free_index >= 0] = np.arange((free_index >= 0).sum())
    blocks = rng.standard_normal((len(tets), 12, 12))
    blocks = blocks + blocks.transpose(0, 2, 1)
    p = Pattern(tets, free_index)
    A = p.matrix(p.scatter_blocks(blocks)).toarray()
    np.testing.assert_allclose(A, _dense(tets, free_index, blocks), atol=1e-13)
    # a coupling the tets do not have (vertex 1 with vertex 5): the pattern grows
    n = p.n
    r, c = free_index[3], free_index[15]
    extra = sp.coo_matrix(([2.5, 2.5], ([r, c], [c, r])), shape=(n, n))
    v0 = p.version
    data = p.add_sparse(p.scatter_blocks(blocks), extra)
    assert p.version == v0 + 1
    np.testing.assert_allclose(p.matrix(data).toarray(), A + extra.toarray(), atol=1e-13)
    # the grown pattern still scatters blocks to the right places
    np.testing.assert_allclose(p.matrix(p.scatter_blocks(blocks)).toarray(), A, atol=1e-13)
