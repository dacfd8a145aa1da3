"""Isotropic remeshing of a closed triangle surface that lies on an implicit surface.

Botsch & Kobbelt (2004): repeat {split edges > 4/3 L, collapse edges < 4/5 L, flip edges
towards valence 6, tangential smoothing}, projecting every vertex back onto the zero
level set. Every operation keeps a closed 2-manifold (collapses check the link
condition) and is rejected if a changed triangle would turn against the field's normal,
so folds cannot appear. Deterministic: edges are visited in a sorted order.
"""
from __future__ import annotations

import math

import numpy as np

from rbadv.mesh.generators.implicit import Field, gradient, project

_NORMAL_DOT = 0.3  # a collapsed/flipped triangle's unit normal: least dot with the field's
_MOVE_DOT = 0.0  # a triangle changed by smoothing/projection must not turn past perpendicular


def _mid(a: tuple, b: tuple) -> tuple:
    return ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2, (a[2] + b[2]) / 2)


def _unit_sum(a: tuple, b: tuple) -> tuple:
    x, y, z = a[0] + b[0], a[1] + b[1], a[2] + b[2]
    n = math.sqrt(x * x + y * y + z * z) or 1.0
    return (x / n, y / n, z / n)


class _Surface:
    def __init__(self, vertices: np.ndarray, faces: np.ndarray, field: Field, step: float):
        self.field, self.step = field, step
        self.x: list[tuple] = [tuple(map(float, p)) for p in vertices]  # positions [m]
        self.faces: list[list[int] | None] = [list(map(int, f)) for f in faces]
        self.vf: list[set[int]] = [set() for _ in self.x]
        for i, f in enumerate(self.faces):
            for v in f:
                self.vf[v].add(i)
        self.alive = [True] * len(self.x)
        self.n_alive = len(self.x)
        self.normals: list[tuple | None] = [None] * len(self.x)  # unit field normals
        self.dirty: set[int] = set()  # vertices placed off the level set since the last projection
        self.refresh_normals()

    # -- geometry helpers ------------------------------------------------------------
    def refresh_normals(self, ids=None):
        """Recompute the unit field normals of vertices ``ids`` (default: all live)."""
        if ids is None:
            ids = [i for i, a in enumerate(self.alive) if a]
        ids = [int(i) for i in ids]
        if not ids:
            return
        g = gradient(self.field, np.array([self.x[i] for i in ids]), self.step)
        g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)
        for i, n in zip(ids, g.tolist()):
            self.normals[i] = tuple(n)

    def neighbours(self, v: int) -> set[int]:
        out = set()
        for fi in self.vf[v]:
            out.update(self.faces[fi])
        out.discard(v)
        return out

    def edge_faces(self, a: int, b: int) -> list[int]:
        return sorted(fi for fi in self.vf[a] if b in self.faces[fi])

    def _face_ok(self, f, pos: dict, nrm: dict) -> bool:
        """Is triangle ``f`` non-degenerate and facing along the field's normal, with the
        positions/normals in ``pos``/``nrm`` replacing the current ones? (Plain floats:
        this runs once per candidate triangle.)"""
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = (pos.get(v) or self.x[v] for v in f)
        ux, uy, uz = bx - ax, by - ay, bz - az
        vx, vy, vz = cx - ax, cy - ay, cz - az
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        ln = math.sqrt(nx * nx + ny * ny + nz * nz)
        if ln <= 1e-14 * (ux * ux + uy * uy + uz * uz) or ln == 0.0:
            return False
        rx = ry = rz = 0.0
        for v in f:
            n = nrm.get(v) or self.normals[v]
            rx, ry, rz = rx + n[0], ry + n[1], rz + n[2]
        lr = math.sqrt(rx * rx + ry * ry + rz * rz)
        return (nx * rx + ny * ry + nz * rz) > _NORMAL_DOT * ln * lr

    def _set_face(self, fi: int, f: list[int]):
        for v in self.faces[fi]:
            self.vf[v].discard(fi)
        self.faces[fi] = f
        for v in f:
            self.vf[v].add(fi)

    def _add_face(self, f: list[int]) -> int:
        self.faces.append(f)
        fi = len(self.faces) - 1
        for v in f:
            self.vf[v].add(fi)
        return fi

    def _add_vertex(self, p: np.ndarray, n: np.ndarray) -> int:
        self.x.append(p)
        self.vf.append(set())
        self.alive.append(True)
        self.n_alive += 1
        self.normals.append(n)
        return len(self.x) - 1

    def edges(self) -> np.ndarray:
        f = np.array([f for f in self.faces if f is not None], dtype=np.int64)
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        return np.unique(np.sort(e, axis=1), axis=0)

    @staticmethod
    def _rotate_to(f: list[int], a: int) -> list[int]:
        k = f.index(a)
        return f[k:] + f[:k]

    # -- operations ---------------------------------------------------------------------
    def split(self, a: int, b: int) -> bool:
        fs = self.edge_faces(a, b)
        if len(fs) != 2:
            return False
        mid = _mid(self.x[a], self.x[b])  # projected in batch after the pass
        m = self._add_vertex(mid, _unit_sum(self.normals[a], self.normals[b]))
        self.dirty.add(m)
        for fi in fs:
            f = self.faces[fi]
            if f[(f.index(a) + 1) % 3] == b:  # directed a -> b
                _, _, c = self._rotate_to(f, a)
                self._set_face(fi, [a, m, c])
                self._add_face([m, b, c])
            else:  # directed b -> a
                _, _, d = self._rotate_to(f, b)
                self._set_face(fi, [b, m, d])
                self._add_face([m, a, d])
        return True

    def collapse(self, a: int, b: int, max_len: float) -> bool:
        fs = self.edge_faces(a, b)
        if len(fs) != 2:
            return False
        opp = {v for fi in fs for v in self.faces[fi]} - {a, b}
        na, nb = self.neighbours(a), self.neighbours(b)
        if (na & nb) != opp or len(opp) != 2:
            return False
        if self.n_alive <= 4:
            return False
        p = _mid(self.x[a], self.x[b])  # projected in batch after the pass
        ring = (na | nb) - {a, b}
        if any(math.dist(p, self.x[w]) > max_len for w in ring):
            return False
        n = _unit_sum(self.normals[a], self.normals[b])
        pos, nrm = {a: p}, {a: n}
        changed = []
        for fi in (self.vf[a] | self.vf[b]) - set(fs):
            f = [a if v == b else v for v in self.faces[fi]]
            if not self._face_ok(f, pos, nrm):
                return False
            changed.append((fi, f))
        for fi in fs:
            for v in self.faces[fi]:
                self.vf[v].discard(fi)
            self.faces[fi] = None
        for fi, f in changed:
            self._set_face(fi, f)
        self.x[a], self.normals[a] = p, n
        self.dirty.add(a)
        self.alive[b] = False
        self.n_alive -= 1
        self.vf[b] = set()
        return True

    def flip(self, a: int, b: int, valence: dict) -> bool:
        fs = self.edge_faces(a, b)
        if len(fs) != 2:
            return False
        f1, f2 = self.faces[fs[0]], self.faces[fs[1]]
        if f1[(f1.index(a) + 1) % 3] != b:
            f1, f2 = f2, f1
            fs = [fs[1], fs[0]]
        c = self._rotate_to(f1, a)[2]
        d = self._rotate_to(f2, b)[2]
        if c == d or d in self.neighbours(c):
            return False
        va, vb, vc, vd = (valence[v] for v in (a, b, c, d))
        if va <= 3 or vb <= 3:
            return False
        before = (va - 6) ** 2 + (vb - 6) ** 2 + (vc - 6) ** 2 + (vd - 6) ** 2
        after = (va - 7) ** 2 + (vb - 7) ** 2 + (vc - 5) ** 2 + (vd - 5) ** 2
        if after >= before:
            return False
        n1, n2 = [a, d, c], [d, b, c]
        if not (self._face_ok(n1, {}, {}) and self._face_ok(n2, {}, {})):
            return False
        self._set_face(fs[0], n1)
        self._set_face(fs[1], n2)
        valence[a] -= 1
        valence[b] -= 1
        valence[c] += 1
        valence[d] += 1
        return True

    def bad_faces(self, face_ids, min_dot: float = _MOVE_DOT) -> list[int]:
        """Those of the live faces ``face_ids`` that are degenerate or whose unit normal
        has a dot below ``min_dot`` with the field's normal."""
        ids = np.array(sorted(face_ids), dtype=np.int64)
        if len(ids) == 0:
            return []
        f = np.array([self.faces[i] for i in ids], dtype=np.int64)
        x = np.array([[self.x[v] for v in row] for row in f.tolist()])  # (F, 3, 3)
        nv = np.array([[self.normals[v] for v in row] for row in f.tolist()])
        p0, p1, p2 = x[:, 0], x[:, 1], x[:, 2]
        n = np.cross(p1 - p0, p2 - p0)
        ln = np.linalg.norm(n, axis=1)
        ref = nv.sum(1)
        ref /= np.maximum(np.linalg.norm(ref, axis=1, keepdims=True), 1e-300)
        scale = np.maximum(((p1 - p0) ** 2).sum(1), 1e-300)
        ok = (ln > 1e-14 * scale) & ((n * ref).sum(1) > min_dot * ln)
        return ids[~ok].tolist()

    def _move(self, ids: np.ndarray, new: np.ndarray):
        """Move vertices ``ids`` to ``new``; a move that spoils a triangle is shortened
        (1/2, 1/4) and finally undone."""
        old = {int(i): self.x[i] for i in ids}
        goal = {int(i): tuple(p) for i, p in zip(np.asarray(ids).tolist(), new.tolist())}
        for i, p in goal.items():
            self.x[i] = p
        self.refresh_normals(goal)
        around = set().union(*(self.vf[i] for i in goal)) if goal else set()
        for frac in (0.5, 0.25, 0.0):
            bad = self.bad_faces(around)
            revert = {v for fi in bad for v in self.faces[fi] if v in old and self.x[v] != old[v]}
            if not revert:
                break
            for v in revert:
                o, g = old[v], goal[v]
                self.x[v] = tuple(o[k] + frac * (g[k] - o[k]) for k in range(3))
        self.refresh_normals(goal)

    def project_all(self, only_dirty: bool = False):
        """Project the live vertices (only those created or moved by splits and
        collapses since the last call if ``only_dirty``) onto the level set."""
        if only_dirty:
            ids = np.array(sorted(v for v in self.dirty if self.alive[v]), dtype=np.int64)
        else:
            ids = np.array([i for i, a in enumerate(self.alive) if a], dtype=np.int64)
        self.dirty = set()
        if len(ids) == 0:
            return
        self._move(ids, project(self.field, np.array([self.x[i] for i in ids]), self.step))

    def relax(self, weight: float = 0.5):
        """Tangential uniform-Laplacian smoothing of all vertices, then projection."""
        e = self.edges()
        n = len(self.x)
        x = np.array(self.x)
        acc = np.zeros((n, 3))
        cnt = np.zeros(n)
        np.add.at(acc, e[:, 0], x[e[:, 1]])
        np.add.at(acc, e[:, 1], x[e[:, 0]])
        np.add.at(cnt, e.ravel(), 1.0)
        ids = np.flatnonzero(cnt > 0)
        nrm = np.array([self.normals[i] for i in ids])
        delta = acc[ids] / cnt[ids, None] - x[ids]
        delta -= (delta * nrm).sum(1, keepdims=True) * nrm
        self._move(ids, project(self.field, x[ids] + weight * delta, self.step))

    def compact(self) -> tuple[np.ndarray, np.ndarray]:
        f = np.array([f for f in self.faces if f is not None], dtype=np.int64)
        used = np.unique(f)
        remap = -np.ones(len(self.x), dtype=np.int64)
        remap[used] = np.arange(len(used))
        return np.array(self.x)[used], remap[f]


def remesh(vertices: np.ndarray, faces: np.ndarray, field: Field, edge_length,
           *, iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Remesh the closed outward surface (vertices (N, 3) [m], faces (F, 3)) lying on the
    zero set of ``field`` to edges of about ``edge_length`` [m]: a number, or a sizing
    function of positions (N, 3) -> (N,) [m] evaluated at edge midpoints. Returns the
    new (vertices, faces), a closed 2-manifold on the level set."""
    if callable(edge_length):
        sizing = edge_length
    else:
        value = float(edge_length)

        def sizing(p):
            return np.full(len(p), value)

    step = 1e-3 * float(sizing(np.asarray(vertices, np.float64)).min())
    s = _Surface(project(field, vertices, step), faces, field, step)

    def edge_targets():
        e = s.edges()
        x = np.array(s.x)
        ln = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
        target = sizing((x[e[:, 0]] + x[e[:, 1]]) / 2)
        return e, ln / target, target

    for _ in range(iterations):
        e, r, target = edge_targets()
        for k in np.argsort(-r, kind="stable"):
            if r[k] <= 4.0 / 3.0:
                break
            a, b = map(int, e[k])
            if math.dist(s.x[a], s.x[b]) > 4.0 / 3.0 * target[k]:
                s.split(a, b)
        s.project_all(only_dirty=True)
        e, r, target = edge_targets()
        for k in np.argsort(r, kind="stable"):
            if r[k] >= 0.8:
                break
            a, b = map(int, e[k])
            if s.alive[a] and s.alive[b] and math.dist(s.x[a], s.x[b]) < 0.8 * target[k]:
                s.collapse(a, b, 4.0 / 3.0 * target[k])
        s.project_all(only_dirty=True)
        e = s.edges()
        valence = {}
        for v in e.ravel():
            valence[int(v)] = valence.get(int(v), 0) + 1
        for a, b in e:
            s.flip(int(a), int(b), valence)
        s.relax()
    for _ in range(3):  # vertices whose projection was cut short get more tries
        s.project_all()
    return s.compact()
