"""Sparse assembly into a fixed CSC pattern over the free degrees of freedom.

The pattern is built once per model from the tets (12x12 blocks); per-tet values are
scattered into its data array with precomputed indices (np.bincount), far cheaper than
building a coo matrix every Newton iteration (docs/speed-accuracy.md). Contact entries outside
the pattern (coupling between different bodies) extend it; the linear solver then
redoes its symbolic analysis, and only then.
DOF order: vertex-major, (x, y, z) per vertex, as ipctk uses.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class Pattern:
    """A symmetric CSC sparsity pattern over n free DOFs (both triangles stored)."""

    def __init__(self, tets: np.ndarray, free_index: np.ndarray):
        """tets (T, 4); free_index (3N,) maps a full DOF to its free index or -1 (pinned)."""
        self.free_index = free_index
        self.n = int((free_index >= 0).sum())
        dofs = (3 * tets[:, :, None] + np.arange(3)[None, None]).reshape(len(tets), 12)
        fd = free_index[dofs]  # (T, 12)
        rows = np.broadcast_to(fd[:, :, None], (len(tets), 12, 12)).reshape(-1)
        cols = np.broadcast_to(fd[:, None, :], (len(tets), 12, 12)).reshape(-1)
        keep = (rows >= 0) & (cols >= 0)
        diag = np.arange(self.n)
        self._set_keys(np.unique(np.concatenate([cols[keep] * self.n + rows[keep], diag * self.n + diag])))
        # scatter map for per-tet 12x12 blocks (flattened), -1 where pinned
        key = np.where(keep, cols * self.n + rows, -1)
        pos = np.searchsorted(self.keys, np.where(key >= 0, key, 0))
        # int32: the kernel's scatter streams this map (T x 144) every assembly, faster than int64
        self.block_pos = np.where(keep, pos, self.nnz).astype(np.int32)  # dump slot at index nnz
        self.version = 0

    def _set_keys(self, keys: np.ndarray):
        self.keys = keys
        self.nnz = len(keys)
        cols = keys // self.n
        self.indices = (keys % self.n).astype(np.int32)
        self.indptr = np.searchsorted(cols, np.arange(self.n + 1)).astype(np.int32)

    def scatter_blocks(self, blocks: np.ndarray) -> np.ndarray:
        """Sum per-tet blocks (T, 12, 12) into a data array (nnz,)."""
        out = np.bincount(self.block_pos.reshape(-1), weights=blocks.reshape(-1), minlength=self.nnz + 1)
        return out[: self.nnz]

    def add_sparse(self, data: np.ndarray, mat: sp.spmatrix) -> np.ndarray:
        """data + mat (over free DOFs), extending the pattern if mat has new entries.

        Returns the (possibly re-laid-out) data array; ``version`` increments on extension.
        """
        coo = mat.tocoo()
        if coo.nnz == 0:
            return data
        key = coo.col.astype(np.int64) * self.n + coo.row
        pos = np.searchsorted(self.keys, key)
        pos_c = np.minimum(pos, self.nnz - 1)
        missing = self.keys[pos_c] != key
        if missing.any():
            new_keys = np.union1d(self.keys, key[missing])
            remap = np.searchsorted(new_keys, self.keys)
            new_data = np.zeros(len(new_keys))
            new_data[remap] = data
            self.block_pos = np.where(self.block_pos >= self.nnz, len(new_keys),
                                      remap[np.minimum(self.block_pos, self.nnz - 1)]).astype(np.int32)
            self._set_keys(new_keys)
            self.version += 1
            data = new_data
            pos = np.searchsorted(self.keys, key)
        data = data.copy()
        np.add.at(data, pos, coo.data)
        return data

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))
