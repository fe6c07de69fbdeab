"""Hierarchical radiosity: elements in a quadtree per triangle, links between any two levels.

Hanrahan, Salzman and Aupperle (1991). Uniform patches need ``N^2`` form
factors; here each of the scene's triangles is the root of a quadtree of
elements (the midpoint split into four, ``_CHILDREN``: a child at depth ``d``
is the cell of the barycentric grid of level ``m = 2^d`` that ``make_patches``
would make), and light moves along **links** between elements at whatever
level makes its error small. Two far walls exchange light through one link
between their roots; a floor under a box's shadow edge is linked element by
element.

**The oracle** (``_refine``). A candidate link ``p <- q`` (``p`` gathers from
``q``) is evaluated at seven points ``x_k`` of ``p`` (``LINK_POINTS``: its
centroid and the points ``(2/3, 1/6, 1/6)``; ``CORNER_POINTS``: three near its
corners): ``F_k``, the exact unoccluded form factor from ``x_k`` to the polygon
``q`` (Lambert's contour formula, ``_lambert.py``), times ``V_k``, whether the
segment from ``x_k`` to a random point of ``q`` is unblocked. In units of the
bound ``eps B_ref`` (``B_ref`` per channel: the area-weighted mean radiosity
of the non-emitting surfaces), the link's error is the largest of

- the receiver's: ``rho_p B_q (max_k - min_k of F_k V_k)``, how unequal the
  light is across ``p`` (corners, shadow edges);
- the source's: ``rho_p F_pq (max - min of B over q's children)``, how unequal
  ``q``'s radiosity is (``B`` from the previous pass's solve);
- its whole light, ``BF_WEIGHT rho_p B_q F_pq`` (classic BF refinement): one
  ray per point cannot see that ``q`` is partly hidden, so no link may carry
  much light.

A link over the bound is replaced by four: the larger of ``p`` and ``q``
split (the source when its term dominates), until both are at the smallest
area ``min_area`` (the scene's area over ``elements``). A pair none of whose
points sees the other, though each has a corner in front of the other's
plane, is split too (a box face standing on the floor sees only part of it).

**An accepted link's factor** is the unoccluded factor by quadrature
(``_link_factors``: the adaptive rule of the contour method for near pairs,
``near_factors``, Radon's 7-point rule for the others) times its visible
share. **Visibility samples go where their error would enter the image**: a
link all of whose oracle rays passed is taken as visible; one with a blocked
ray gets ``VISIBILITY_SAMPLES`` kernel-weighted ray pairs (random points on
both, weighted by ``cos cos / r^2``), or ``VISIBILITY_BRIGHT`` when its light
exceeds the bound.

**Exposure** (``_exposure``). The floor under a box, or a box's side where it
pokes through the floor, receives and sends nothing; an element's radiosity
there is a mean over light and darkness, and a piecewise-constant solve then
sends too little from its exposed part (measured: the Cornell box's walls 3 %
dark). So each leaf's exposed share is measured (its points that see some
surface they face, ``EXPOSURE_RAYS`` rays each), partly enclosed leaves are
split ``CONTACT_LEVELS`` further (their links stay), and the operator works
with the exposed parts' radiosities (``_operator_arrays``).

**Passes** (``passes``): pass 0 links the roots and solves (for ``B_ref`` and a
first ``B``); pass 1 refines from the roots with that ``B``, and each later
pass re-examines the last one's links with the last solve's ``B`` (links from
dark sources stay coarse), and solves again. So the hierarchy is refined for
the reflectances and emission of the scene it is prepared from.

**The solve** is over the leaves. The links give ``HierarchicalF``: gathered
at each element from its links, pushed down to the leaves, pulled up as
exposed-area-weighted means, ``push(links(pull(B)))``, a sparse linear
operator, never a matrix. The passes solve with it. But each link's error is
bounded while a leaf gathers through a hundred links or more, and beside an
occluder or in a corner their errors lean the same way (measured on
Mitsuba's Cornell box: the boxes' faces in their own shadow 19 % off).

**Re-gather** (``regathered_operator``). So the renderer's operator gives every
wholly exposed leaf its own row: its centroid gathers the elements through
point-to-element links refined by the last pass's radiosities, as a pixel
sample does (``gather_links``), a collocation at the leaves over the
hierarchy's elements. A leaf partly or wholly enclosed keeps its row of the
links (its centroid may be in the enclosed part). ``RegatheredF`` selects the
rows, ``B_leaf = W + rho * (K @ B)``, solved by Jacobi (``solve`` with a
``FormFactorOperator``) and differentiated implicitly like the dense solves.
Measured on the Cornell box: the boxes from 19 % to under 5 %, the walls
from 2.4 % to under 2 %, for a few seconds more (docs/radiosity.md).

The final gather at each pixel sample uses the hierarchy the same way
(``gather_links``): point-to-element links, refined where a sample's light
from an element, or its spread over the element's children, could exceed
the bound.

**What it does not do well yet** (docs/radiosity.md, measured): every surface
of the Cornell box comes out dark of the path tracer, the walls by 0.3 to
1.8 % and the boxes by 2 to 5 %, most in the red channel, the one with the most interreflected light, where the uniform default is
within 0.5 % on the walls and 1.6 % on the boxes. A gather link's visibility is
one ray to a random point of the element, unbiased for the element's visible
area share but not for its kernel-weighted one; that is the suspect, not
yet measured.

Neighbours: _patches.py (the roots: the scene's triangles, ``make_patches`` at
one patch per face), _form_factors.py (``_contour`` and the visibility
segments), _solve.py (``FormFactorOperator``, which ``HierarchicalF`` is),
_render.py (``prepare(hierarchical=True)``).
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..visibility import ray_backend, shadow_ray_offset
from ._form_factors import (
    _CHILDREN,
    _FAR_POINTS,
    NEAR_DISTANCE,
    PLANE_EPS,
    _contour,
    _evaluate,
    kernel_visibility,
    near_factors,
    points_blocked,
    random_points,
)
from ._patches import Patches, locate, make_patches
from ._solve import FormFactorOperator, solve

__all__ = [
    "Hierarchy",
    "HierarchicalF",
    "RegatheredF",
    "regathered_operator",
    "SparseGather",
    "build_hierarchy",
    "scene_hierarchy",
    "shape_values",
    "gather_links",
    "DEFAULT_EPS",
    "DEFAULT_ELEMENTS",
    "DEFAULT_PASSES",
]

#: A link is split while its error bound exceeds ``eps`` times the mean radiosity of the
#: non-emitting surfaces (module docstring).
DEFAULT_EPS = 2e-3

#: The smallest element's area is the scene's area over this many (so a uniform
#: subdivision to that size would have this many elements); the hierarchy makes
#: elements that small only where the oracle asks.
DEFAULT_ELEMENTS = 20_000

#: Refinement passes after pass 0 (each re-examines the links with the last solve's B).
DEFAULT_PASSES = 2

#: Points of a receiving element a link is evaluated at: its centroid and Radau-like inner points.
LINK_POINTS = np.concatenate([[[1 / 3, 1 / 3, 1 / 3]], _FAR_POINTS])

#: More points, near the receiver's corners, where only the spread is read: a receiver
#: beside a wall sees the rest of the room at grazing angles near their shared edge.
CORNER_POINTS = np.array([[0.9, 0.05, 0.05], [0.05, 0.9, 0.05], [0.05, 0.05, 0.9]])

_ALL_POINTS = np.concatenate([LINK_POINTS, CORNER_POINTS])
_N_ESTIMATE = LINK_POINTS.shape[0]

#: The weight of a link's whole light ``rho_p B_q F_pq`` in its error bound (classic BF refinement, relaxed):
#: one ray per point cannot see that ``q`` is partly hidden, so a link may carry at most
#: ``eps / BF_WEIGHT`` of the reference radiosity.
BF_WEIGHT = 0.1

#: A link whose light exceeds the bound must vary across its receiver by at most this fraction.
UNIFORMITY = 1e9

#: Kernel-weighted visibility rays of an accepted link that one of its oracle rays found blocked, and of such
#: a link whose light exceeds the bound (``BF_WEIGHT`` of the module docstring): the visibility samples go
#: where their error would enter the image.
VISIBILITY_SAMPLES = 16
VISIBILITY_BRIGHT = 64

#: Absolute accuracy of a near link's unoccluded form factor (the adaptive rule's ``tol``).
LINK_TOL = 1e-4

#: Levels a partly enclosed leaf is split further (its links stay where they are; ``build_hierarchy``).
CONTACT_LEVELS = 3

#: Rays from each point of a leaf towards the surfaces it faces; all blocked: the point is enclosed (``_exposure``).
EXPOSURE_RAYS = 16

#: Pairs per kernel call (calls are padded to a multiple of it: one compiled shape).
_PAIR_CHUNK = 1 << 16


# ----------------------------------------------------------------------------- elements


class _Tree:
    """The growing element store (numpy): roots are the scene's triangles, children made by ``split``."""

    def __init__(self, roots: Patches):
        n = roots.count
        cap = max(1024, 8 * n)
        self.n = n
        self.corners = np.zeros((cap, 3, 3))
        self.corners[:n] = roots.corners
        self.root = np.zeros(cap, np.int64)
        self.root[:n] = np.arange(n)
        self.parent = np.full(cap, -1, np.int64)
        self.children = np.full((cap, 4), -1, np.int64)
        self.depth = np.zeros(cap, np.int64)
        self.roots = roots

    def _grow(self, extra):
        need = self.n + extra
        cap = self.corners.shape[0]
        if need <= cap:
            return
        cap = max(need, 2 * cap)
        pad = lambda a, fill: np.concatenate([a, np.full((cap - a.shape[0],) + a.shape[1:], fill, a.dtype)])  # noqa: E731
        self.corners = pad(self.corners, 0.0)
        self.root = pad(self.root, 0)
        self.parent = pad(self.parent, -1)
        self.children = pad(self.children, -1)
        self.depth = pad(self.depth, 0)

    def split(self, idx):
        """Make the four children of the elements ``idx`` that have none yet."""
        idx = np.unique(idx)
        idx = idx[self.children[idx, 0] < 0]
        k = idx.size
        if k == 0:
            return
        self._grow(4 * k)
        ids = self.n + np.arange(4 * k).reshape(k, 4)
        new = np.einsum("cij,kjd->kcid", _CHILDREN, self.corners[idx]).reshape(-1, 3, 3)
        sl = slice(self.n, self.n + 4 * k)
        self.corners[sl] = new
        self.root[sl] = np.repeat(self.root[idx], 4)
        self.parent[sl] = np.repeat(idx, 4)
        self.depth[sl] = np.repeat(self.depth[idx] + 1, 4)
        self.children[idx] = ids
        self.n += 4 * k

    def view(self, name):
        return getattr(self, name)[: self.n]

    @property
    def areas(self):
        return self.roots.areas[self.view("root")] / 4.0 ** self.view("depth")

    @property
    def normals(self):
        return self.roots.normals[self.view("root")]


# ----------------------------------------------------------------------------- kernels


@jax.jit
def _pair_kernel(x, n, tris):
    """(P, K) form factors from points ``x`` (P, K, 3) with normals ``n`` (P, 3) to triangles ``tris`` (P, 3, 3)."""
    xs = tuple(x[:, :, c] for c in range(3))
    ns = tuple(n[:, c][:, None] for c in range(3))
    tri = [tuple(tris[:, v, c][:, None] for c in range(3)) for v in range(3)]
    return _contour(xs, ns, tri)


def _pair_factors(x, n, tris):
    """``_pair_kernel`` in float64, in chunks padded to ``_PAIR_CHUNK`` pairs (one compiled shape per ``K``)."""
    P, K = x.shape[:2]
    out = np.zeros((P, K))
    with jax.enable_x64(True):
        for lo in range(0, P, _PAIR_CHUNK):
            hi = min(lo + _PAIR_CHUNK, P)
            xb = np.zeros((_PAIR_CHUNK, K, 3))
            nb = np.zeros((_PAIR_CHUNK, 3))
            tb = np.zeros((_PAIR_CHUNK, 3, 3))  # zero triangles give 0
            xb[: hi - lo], nb[: hi - lo], tb[: hi - lo] = x[lo:hi], n[lo:hi], tris[lo:hi]
            out[lo:hi] = np.asarray(_pair_kernel(jnp.asarray(xb), jnp.asarray(nb), jnp.asarray(tb)))[: hi - lo]
    return np.clip(out, 0.0, None)


def _points(corners, bary):
    """(E, K, 3) the points ``bary`` (K, 3) of triangles ``corners`` (E, 3, 3)."""
    return np.einsum("kj,ejd->ekd", bary, corners)


def _in_front(corners, plane_corners, plane_normals, tol):
    """Whether some corner of each triangle lies strictly in front of the paired plane."""
    h = np.einsum("ekd,ed->ek", corners - plane_corners[:, :1, :], plane_normals)
    return np.any(h > tol, axis=1)


# ----------------------------------------------------------------------------- hierarchy


@dataclasses.dataclass(frozen=True, eq=False)
class Hierarchy:
    """The elements, their links and what the solve and the display need (numpy, float64).

    Attributes:
        corners: (E, 3, 3) every element (roots first); areas: (E,); normals: (E,).
        root: (E,) the root triangle (a patch of ``roots``); parent: (E,) -1 for a root;
            children: (E, 4) -1 for a leaf; depth: (E,).
        roots: the scene's triangles (``make_patches`` at one patch per face).
        leaves: (L,) the elements without children; leaf_of: (E,) their index among the leaves, -1 otherwise.
        receiver, source, factor: (K,) the links ``receiver <- source`` and their factors (per exposed area:
            ``_operator_arrays``); exposure: (L,) each leaf's exposed share.
        anc_leaf, anc_element, anc_weight: (P,) every (leaf, ancestor-or-self) pair and ``A_leaf / A_element``.
        passes: per pass, a dict of its counts (elements, leaves, links, candidates, rays, seconds).
        measured_links: links of the last pass whose visibility was sampled (a blocked oracle ray).
        min_area, eps: the options; b_ref: (3,) the reference radiosity the error is relative to.
        leaf_estimate: (L, 3) the last pass's radiosities of the leaves (the scene's own reflectances and emission);
            element_estimate: (E, 3) the same pulled up to every element (what the gathers refine by).
    """

    corners: np.ndarray
    areas: np.ndarray
    normals: np.ndarray
    root: np.ndarray
    parent: np.ndarray
    children: np.ndarray
    depth: np.ndarray
    roots: Patches
    leaves: np.ndarray
    leaf_of: np.ndarray
    receiver: np.ndarray
    source: np.ndarray
    factor: np.ndarray
    exposure: np.ndarray
    anc_leaf: np.ndarray
    anc_element: np.ndarray
    anc_weight: np.ndarray
    passes: tuple
    measured_links: int
    min_area: float
    eps: float
    b_ref: np.ndarray
    leaf_estimate: np.ndarray
    element_estimate: np.ndarray

    @property
    def count(self) -> int:
        """The number of leaves (the solve's unknowns)."""
        return int(self.leaves.size)

    @property
    def links(self) -> int:
        return int(self.receiver.size)

    def locate(self, face_index, bary):
        """The leaf containing each surface point (``GBuffer.face_id`` and barycentrics): (...) leaf index, -1 for none."""
        root, lam = locate(self.roots, None, face_index, bary)
        shape = root.shape
        e = root.reshape(-1).copy()
        lam = lam.reshape(-1, 3).copy()
        live = e >= 0
        while True:
            kids = np.where(live, self.children[np.where(live, e, 0), 0], -1)
            go = kids >= 0
            if not go.any():
                break
            lg = lam[go]
            corner = np.argmax(lg, axis=1)
            inner = lg[np.arange(lg.shape[0]), corner] <= 0.5
            child = np.where(inner, 3, corner)
            new = 2.0 * lg
            rows = np.flatnonzero(~inner)
            new[rows, corner[rows]] -= 1.0
            new[inner] = 1.0 - 2.0 * lg[inner]
            lam[go] = np.clip(new, 0.0, 1.0)
            e[go] = self.children[e[go], child]
        out = np.where(e >= 0, self.leaf_of[np.where(e >= 0, e, 0)], -1)
        return out.reshape(shape)


def _ancestors(parent, leaves, areas):
    rows_l, rows_e = [], []
    cur = leaves.copy()
    idx = np.arange(leaves.size)
    while cur.size:
        rows_l.append(idx)
        rows_e.append(cur)
        up = parent[cur]
        keep = up >= 0
        cur, idx = up[keep], idx[keep]
    anc_leaf = np.concatenate(rows_l)
    anc_element = np.concatenate(rows_e)
    return anc_leaf, anc_element, areas[leaves[anc_leaf]] / areas[anc_element]


class _Oracle:
    """Evaluates candidate links: their form factors, visibility and error terms (module docstring)."""

    def __init__(self, tree: _Tree, caster, eps_ray, seed=0):
        self.tree, self.caster, self.eps_ray = tree, caster, eps_ray
        self.rays, self.seconds = 0, 0.0
        self.rng = np.random.default_rng(seed)

    def blocked(self, start, end):
        self.rays += start.shape[0]
        t0 = time.perf_counter()
        out = points_blocked(self.caster, start, end)
        self.seconds += time.perf_counter() - t0
        return out

    def evaluate(self, p, q):
        """(P, K) ``F_k`` unoccluded and ``V_k`` (one ray per point, to a random point of ``q``) for links ``p <- q``."""
        t = self.tree
        x = _points(t.corners[p], _ALL_POINTS)
        Fk = _pair_factors(x, t.normals[p], t.corners[q])
        ii, kk = np.nonzero(Fk > 0.0)
        y = self.random_points(t.corners[q[ii]][:, None])[:, 0]
        V = np.zeros_like(Fk)
        V[ii, kk] = ~self.blocked(x[ii, kk] + self.eps_ray * t.normals[p[ii]], y + self.eps_ray * t.normals[q[ii]])
        return Fk, V

    def random_points(self, corners, n=1):
        return random_points(self.rng, corners, n)

    def kernel_visibility(self, p, q, samples):
        """(P,) the visible share of links ``p <- q``, weighted by the kernel ``cos cos / r^2``: ``samples`` random pairs each."""
        t = self.tree
        return kernel_visibility(self.rng, self.blocked, t.corners[p], t.normals[p], t.corners[q], t.normals[q],
                                 samples, self.eps_ray)


def _refine(tree, oracle, p, q, rho, B, bound, min_area, tol_plane):
    """Refine candidate links ``p <- q`` until each one's error bound is within ``bound`` (3,) per channel.

    ``rho``: (R, 3) per root; ``B``: callable element -> (n, 3) radiosity estimate, or None (pass 0:
    accept every candidate). Returns ``(receiver, source, factor, measured (bool per link), candidates, measured links)``.
    """
    out_p, out_q, out_f, out_m = [], [], [], []
    candidates, n_measured = 0, 0
    while p.size:
        candidates += p.size
        Fk, V = oracle.evaluate(p, q)
        FV = Fk * V
        F = FV[:, :_N_ESTIMATE].mean(axis=1)
        if B is None:
            keep = F > 0.0
            out_p.append(p[keep]), out_q.append(q[keep]), out_f.append(F[keep]), out_m.append(np.zeros(keep.sum(), bool))
            break
        areas = tree.areas
        r = rho[tree.root[p]]
        Bq, dBq = B(q)
        light = np.max(r * Bq / bound, axis=1)  # the source's light at p, in units of the bound
        # the receiver's: a link that matters must be uniform across p to UNIFORMITY, relative, so that
        # the errors of many links that lean the same way (beside a wall) stay within UNIFORMITY together
        spread = FV.max(axis=1) - FV.min(axis=1)
        recv = np.where(light * F > 1.0, spread / np.where(F > 0.0, F, 1.0) / UNIFORMITY, light * spread)
        src = np.max(r * dBq / bound, axis=1) * F
        # the link's light itself: the error of one visibility ray per point is up to all of it
        whole = BF_WEIGHT * light * F
        err = np.maximum(np.maximum(recv, src), whole)
        can_p, can_q = areas[p] >= 2.0 * min_area, areas[q] >= 2.0 * min_area  # children nearest min_area in log
        splittable = can_p | can_q
        unseen = Fk.max(axis=1) == 0.0
        maybe = unseen & splittable & _in_front(tree.corners[p], tree.corners[q], tree.normals[q], tol_plane) \
            & _in_front(tree.corners[q], tree.corners[p], tree.normals[p], tol_plane)
        split = ((err > 1.0) & splittable) | maybe
        done = ~split & ~unseen
        # the accepted links' factors by quadrature (the sampled mean is only the oracle's):
        # unoccluded, times the share of the samples' form factor that the rays saw
        vis = FV.sum(axis=1) / np.where(unseen, 1.0, Fk.sum(axis=1))
        # a ray blocked: the visible share by kernel-weighted samples, more where the link carries more light
        measured = done & (V.min(axis=1) < 1.0)
        for bright in (False, True):
            some = measured & ((whole > BF_WEIGHT) == bright)
            if some.any():
                n_measured += int(some.sum())
                v = oracle.kernel_visibility(p[some], q[some], VISIBILITY_BRIGHT if bright else VISIBILITY_SAMPLES)
                vis[some] = np.where(np.isnan(v), vis[some], v)
        idx = np.flatnonzero(done)
        F = _link_factors(tree, p[idx], q[idx]) * vis[idx]
        keep = F > 0.0
        out_p.append(p[idx][keep]), out_q.append(q[idx][keep]), out_f.append(F[keep])
        out_m.append(measured[idx][keep])
        sp, sq = p[split], q[split]
        a_p, a_q = areas[sp], areas[sq]
        cp, cq = can_p[split], can_q[split]
        by_source = (src[split] > recv[split]) & cq
        split_q = cq & (by_source | ~cp | (a_q > a_p))
        tree.split(np.concatenate([sp[~split_q], sq[split_q]]))
        kids_p = tree.children[sp[~split_q]]
        kids_q = tree.children[sq[split_q]]
        p = np.concatenate([kids_p.reshape(-1), np.repeat(sp[split_q], 4)])
        q = np.concatenate([np.repeat(sq[~split_q], 4), kids_q.reshape(-1)])
    cat = lambda parts, dt: np.concatenate(parts).astype(dt) if parts else np.zeros(0, dt)  # noqa: E731
    return cat(out_p, np.int64), cat(out_q, np.int64), cat(out_f, np.float64), cat(out_m, bool), candidates, n_measured


def _link_factors(tree, p, q):
    """(P,) unoccluded form factors of links ``p <- q``: the adaptive rule for near pairs (``near_factors``),
    Radon's 7-point rule over the receiver for the others."""
    corners, normals, areas = tree.view("corners"), tree.normals, tree.areas
    cp, cq = corners[p], corners[q]
    centre_p, centre_q = cp.mean(axis=1), cq.mean(axis=1)
    diam = lambda c: np.max(np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2), axis=1)  # noqa: E731
    dp, dq = diam(cp), diam(cq)
    near = np.linalg.norm(centre_p - centre_q, axis=1) < NEAR_DISTANCE * np.maximum(dp, dq)
    out = np.zeros(p.size)
    far = np.flatnonzero(~near)
    for lo in range(0, far.size, _PAIR_CHUNK):
        k = far[lo:lo + _PAIR_CHUNK]
        out[k] = _evaluate(cp[k], normals[p[k]], cq[k][:, None], children=False) / areas[p[k]]
    k = np.flatnonzero(near)
    if k.size:
        scale = PLANE_EPS * (np.abs(tree.roots.vertices).max() + 1.0)
        out[k], _, _ = near_factors(cp[k], normals[p[k]], areas[p[k]], centre_p[k], cq[k], normals[q[k]],
                                    centre_q[k], dq[k], LINK_TOL, scale)
    return np.clip(out, 0.0, None)


def _exposure(tree, oracle, elements):
    """(n,) the share of each element's points (``_ALL_POINTS``) that are exposed: not enclosed by the scene.

    A point is enclosed when every one of ``EXPOSURE_RAYS`` rays from it to the
    surfaces it faces (random points on the roots, drawn by their unoccluded form
    factor from it) is blocked: the floor under a box, the part of a box's side
    that pokes through the floor. Such a part receives and sends nothing, so an
    element's radiosity is that of its exposed part (``_operator_arrays``). A
    point that faces nothing (out of an open room) counts as exposed.
    """
    roots = tree.roots
    R, K = roots.count, _ALL_POINTS.shape[0]
    n = elements.size
    if n == 0:
        return np.zeros(0)
    x = _points(tree.view("corners")[elements], _ALL_POINTS).reshape(-1, 3)  # (n K, 3)
    normals = np.repeat(tree.normals[elements], K, axis=0)
    Fr = _pair_factors(np.repeat(x, R, axis=0)[:, None], np.repeat(normals, R, axis=0),
                       np.tile(roots.corners, (n * K, 1, 1)))[:, 0].reshape(n * K, R)
    total = Fr.sum(axis=1)
    faces = np.flatnonzero(total > 0.0)
    exposed = np.ones(n * K, bool)
    if faces.size:
        cdf = np.cumsum(Fr[faces], axis=1) / total[faces, None]
        u = oracle.rng.random((faces.size, EXPOSURE_RAYS))
        target = np.minimum((u[:, :, None] > cdf[:, None, :]).sum(axis=2), R - 1)  # (f, rays) root index
        y = oracle.random_points(roots.corners[target.reshape(-1)][:, None])[:, 0]
        start = np.repeat(x[faces] + oracle.eps_ray * normals[faces], EXPOSURE_RAYS, axis=0)
        end = y + oracle.eps_ray * roots.normals[target.reshape(-1)]
        seen = ~oracle.blocked(start, end)
        exposed[faces] = seen.reshape(faces.size, EXPOSURE_RAYS).any(axis=1)
    return exposed.reshape(n, K).mean(axis=1)


def _operator_arrays(tree, receiver, source, factor, measured, exposure):
    """The leaves and the operator's arrays, over the exposed parts of the elements.

    ``exposure`` (E,) holds each leaf's exposed share. An element's radiosity is its
    exposed part's, and a source's is the mean over its leaves weighted by their
    exposed areas. A link's factor becomes the exposed receiver's:

    - ``measured`` (kernel-weighted visibility samples over both elements, which
      find the hidden parts blocked): divided by the receiver's exposed share;
    - otherwise every oracle ray passed, so the visibility was taken as 1: the
      source's hidden part sends nothing, so it is multiplied by the source's share.
    """
    n = tree.n
    children = tree.view("children")
    leaves = np.flatnonzero(children[:, 0] < 0)
    leaf_of = np.full(n, -1, np.int64)
    leaf_of[leaves] = np.arange(leaves.size)
    areas = tree.areas
    anc_leaf, anc_element, anc_weight = _ancestors(tree.view("parent"), leaves, areas)
    e_leaf = exposure[leaves]
    e_element = np.bincount(anc_element, weights=anc_weight * e_leaf[anc_leaf], minlength=n)  # area-weighted
    anc_weight = anc_weight * e_leaf[anc_leaf] / np.where(e_element > 0.0, e_element, 1.0)[anc_element]
    e_p = e_element[receiver]
    factor = np.where(measured, np.where(e_p > 0.0, factor / np.where(e_p > 0.0, e_p, 1.0), 0.0),
                      factor * e_element[source])
    return leaves, leaf_of, anc_leaf, anc_element, anc_weight, factor


def _grown(a, n):
    """``a`` extended with NaN to length ``n``."""
    return np.concatenate([a, np.full(n - a.size, np.nan)])


def _estimate(n, leaves, anc, receiver, source, factor, rho_leaf, W_leaf):
    """The passes' radiosities of the leaves, and of every element (pulled): the renderer's own operator and
    solve (``HierarchicalF``, Jacobi), in float64."""
    with jax.enable_x64(True):
        op = _operator(n, leaves.size, receiver, source, factor, *anc, jnp.float64)
        B, _ = solve(op, rho_leaf, W_leaf, method="jacobi")
        return np.asarray(B), np.asarray(op.pull(B))


def shape_values(scene) -> tuple[np.ndarray, np.ndarray]:
    """``(kd, W)``, each (S, 3): every shape's reflectance and emitted radiosity ``pi L_e`` (its area light's)."""
    kd = np.array([np.asarray(s.material.kd, dtype=np.float64) * np.ones(3) for s in scene.shapes])
    W = np.zeros_like(kd)
    names = [s.name for s in scene.shapes]
    for light in scene.lights:
        W[names.index(light.shape)] = np.pi * np.asarray(light.intensity) * np.ones(3)
    return kd, W


def scene_hierarchy(scene, **options) -> Hierarchy:
    """``build_hierarchy`` for ``scene``'s own reflectances and emission (``shape_values``); ``options`` are its."""
    kd, W = shape_values(scene)
    return build_hierarchy(scene, lambda r: kd[r.shape], lambda r: W[r.shape], **options)


def build_hierarchy(scene, rho_root, W_root, *, eps=DEFAULT_EPS, elements=DEFAULT_ELEMENTS, passes=DEFAULT_PASSES,
                    backend="auto", progress=None) -> Hierarchy:
    """Elements and links for ``scene`` by link refinement (module docstring).

    Args:
        scene: the scene (its shapes: the roots are their triangles).
        rho_root, W_root: callables ``roots -> (R, 3)``: each root triangle's reflectance and emitted radiosity
            (the oracle's estimates; the renderer's solve takes the parameters again).
        eps: the relative error bound per link (``DEFAULT_EPS``).
        elements: the smallest element is the scene's area over this many.
        passes: refinement passes after pass 0.
        progress: optional ``callable(done, total)`` per pass.
    """
    roots = make_patches(scene, size=1e300)
    tree = _Tree(roots)
    vertices, faces = roots.mesh()
    eps_ray = shadow_ray_offset(vertices)
    caster = ray_backend(backend, vertices, faces, work=float(roots.count) ** 2 * 64 * faces.shape[0], query="occluded")
    oracle = _Oracle(tree, caster, eps_ray)
    rho = np.asarray(rho_root(roots), np.float64)
    W = np.asarray(W_root(roots), np.float64)
    min_area = float(roots.areas.sum()) / float(elements)
    tol_plane = 1e-9 * (1.0 + float(np.abs(vertices).max()))
    R = roots.count
    p0, q0 = np.meshgrid(np.arange(R), np.arange(R), indexing="ij")
    off = p0 != q0
    p0, q0 = p0[off], q0[off]
    stats = []
    links = None
    B_leaf = None
    b_ref = None
    measured_total = 0
    exposure = np.zeros(0)
    for k in range(passes + 1):
        t0 = time.perf_counter()
        rays0, ray_s0 = oracle.rays, oracle.seconds
        if k == 0:
            rec, src, fac, mea, cand, floor = _refine(tree, oracle, p0, q0, rho, None, 0.0, min_area, tol_plane)
        else:
            n = tree.n
            children = tree.view("children")

            def estimate(e, pulled=pulled, children=children.copy(), n=n):
                """The last solve's B of elements ``e`` and the spread over their children; an element made
                in this pass takes its oldest new ancestor's parent's B, and no spread."""
                new = e >= n
                old = e.copy()
                while new.any():
                    old[new] = tree.parent[old[new]]
                    new = old >= n
                kids = children[old]
                has = (kids[:, 0] >= 0) & (old == e)
                Bk = pulled[np.where(kids >= 0, kids, 0)]  # (n, 4, 3)
                spread = np.where(has[:, None], Bk.max(axis=1) - Bk.min(axis=1), 0.0)
                return pulled[old], spread

            # pass 1 starts from the roots (pass 0 dropped the pairs its samples did not see), later ones
            # from the last pass's links: refinement only goes down
            start_p, start_q = (p0, q0) if k == 1 else (links[0], links[1])
            rec, src, fac, mea, cand, floor = _refine(tree, oracle, start_p, start_q, rho, estimate,
                                                 eps * b_ref, min_area, tol_plane)
            measured_total = floor
        exposure = _grown(exposure, tree.n)
        new_leaves = np.flatnonzero((tree.view("children")[:, 0] < 0) & np.isnan(exposure))
        exposure[new_leaves] = _exposure(tree, oracle, new_leaves)
        links = (rec, src, fac, mea)
        leaves, leaf_of, *anc, fac_op = _operator_arrays(tree, *links, exposure)
        rho_leaf = rho[tree.root[leaves]]
        W_leaf = W[tree.root[leaves]]
        B_leaf, pulled = _estimate(tree.n, leaves, anc, rec, src, fac_op, rho_leaf, W_leaf)
        non_emitting = np.all(W_leaf == 0.0, axis=1)
        a = tree.areas[leaves]
        if non_emitting.any():
            b_ref = (a[non_emitting, None] * B_leaf[non_emitting]).sum(axis=0) / a[non_emitting].sum()
        else:
            b_ref = (a[:, None] * B_leaf).sum(axis=0) / a.sum()
        stats.append({"pass": k, "elements": int(tree.n), "leaves": int(leaves.size), "links": int(rec.size),
                      "candidates": int(cand), "rays": int(oracle.rays - rays0), "measured_links": int(floor),
                      "ray_seconds": oracle.seconds - ray_s0,
                      "seconds": time.perf_counter() - t0})
        if progress is not None:
            progress(k + 1, passes + 1)
    # where an element is partly enclosed (the floor along a box's foot), its exposed share decides its
    # radiosity: split its leaves there, not its links, so that the share is known finely
    t0 = time.perf_counter()
    for _ in range(CONTACT_LEVELS):
        leaves = np.flatnonzero(tree.view("children")[:, 0] < 0)
        partly = leaves[(exposure[leaves] > 0.0) & (exposure[leaves] < 1.0)]
        if partly.size == 0:
            break
        tree.split(partly)
        exposure = _grown(exposure, tree.n)
        new_leaves = np.flatnonzero((tree.view("children")[:, 0] < 0) & np.isnan(exposure))
        exposure[new_leaves] = _exposure(tree, oracle, new_leaves)
    leaves, leaf_of, anc_leaf, anc_element, anc_weight, fac_op = _operator_arrays(tree, *links, exposure)
    B_leaf, B_element = _estimate(tree.n, leaves, (anc_leaf, anc_element, anc_weight), links[0], links[1], fac_op,
                                  rho[tree.root[leaves]], W[tree.root[leaves]])
    stats.append({"pass": "contact", "elements": int(tree.n), "leaves": int(leaves.size), "links": int(links[0].size),
                  "candidates": 0, "rays": 0, "measured_links": 0, "ray_seconds": 0.0,
                  "seconds": time.perf_counter() - t0})
    freeze = lambda a: np.asarray(a).copy()  # noqa: E731
    return Hierarchy(
        corners=freeze(tree.view("corners")), areas=freeze(tree.areas), normals=freeze(tree.normals),
        root=freeze(tree.view("root")), parent=freeze(tree.view("parent")), children=freeze(tree.view("children")),
        depth=freeze(tree.view("depth")), roots=roots, leaves=leaves, leaf_of=leaf_of,
        receiver=links[0], source=links[1], factor=fac_op, exposure=exposure[leaves].copy(),
        anc_leaf=anc_leaf, anc_element=anc_element, anc_weight=anc_weight,
        passes=tuple(stats), measured_links=measured_total, min_area=min_area, eps=float(eps), b_ref=np.asarray(b_ref),
        leaf_estimate=B_leaf, element_estimate=B_element,
    )


# ----------------------------------------------------------------------------- the operator


class HierarchicalF(FormFactorOperator):
    """The hierarchy's form factors as an operator on leaf radiosities: ``push(links(pull(x)))``.

    ``x`` (L, C) leaf values; ``pull`` area-averages them up to every element,
    each link ``receiver <- source`` carries ``factor * pulled[source]``, and
    ``push`` adds what every ancestor gathered to its leaves. ``.T`` is the
    adjoint (the backward pass's transposed solve).
    """

    receiver: jnp.ndarray
    source: jnp.ndarray
    factor: jnp.ndarray
    anc_leaf: jnp.ndarray
    anc_element: jnp.ndarray
    anc_weight: jnp.ndarray
    n_elements: int = eqx.field(static=True)
    n_leaves: int = eqx.field(static=True)
    transposed: bool = eqx.field(static=True, default=False)

    @property
    def shape(self):
        return (self.n_leaves, self.n_leaves)

    @property
    def dtype(self):
        return self.factor.dtype

    def astype(self, dtype):
        return dataclasses.replace(self, factor=self.factor.astype(dtype), anc_weight=self.anc_weight.astype(dtype))

    @property
    def T(self):
        return dataclasses.replace(self, transposed=not self.transposed)

    def entries(self):
        return self.factor

    def pull(self, x):
        """(E, C) every element's area-weighted mean of the leaf values ``x`` (L, C)."""
        return jax.ops.segment_sum(self.anc_weight[:, None] * x[self.anc_leaf], self.anc_element,
                                   num_segments=self.n_elements)

    def _links(self, y, reverse):
        to, frm = (self.source, self.receiver) if reverse else (self.receiver, self.source)
        return jax.ops.segment_sum(self.factor[:, None] * y[frm], to, num_segments=self.n_elements)

    def __matmul__(self, x):
        if not self.transposed:
            pushed = self._links(self.pull(x), False)[self.anc_element]
            return jax.ops.segment_sum(pushed, self.anc_leaf, num_segments=self.n_leaves)
        up = jax.ops.segment_sum(x[self.anc_leaf], self.anc_element, num_segments=self.n_elements)  # push^T
        back = self._links(up, True)
        return jax.ops.segment_sum(self.anc_weight[:, None] * back[self.anc_element], self.anc_leaf,
                                   num_segments=self.n_leaves)  # pull^T


def _operator(n_elements, n_leaves, receiver, source, factor, anc_leaf, anc_element, anc_weight, dtype):
    f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    i = lambda a: jnp.asarray(a, jnp.int32)  # noqa: E731
    return HierarchicalF(receiver=i(receiver), source=i(source), factor=f(factor), anc_leaf=i(anc_leaf),
                         anc_element=i(anc_element), anc_weight=f(anc_weight), n_elements=int(n_elements),
                         n_leaves=int(n_leaves))


def hierarchical_operator(h: Hierarchy, dtype) -> HierarchicalF:
    """The operator of hierarchy ``h``'s links in ``dtype``."""
    return _operator(h.areas.size, h.count, h.receiver, h.source, h.factor, h.anc_leaf, h.anc_element, h.anc_weight,
                     dtype)


class RegatheredF(FormFactorOperator):
    """Rows of ``gathered`` at the leaves ``mask`` selects, of ``links`` at the others; ``.T`` the adjoint.

    ``pull`` is the hierarchy's (both operators share its elements).
    """

    gathered: HierarchicalF
    links: HierarchicalF
    mask: jnp.ndarray  # (L,) 1.0 where a leaf's row is gathered
    transposed: bool = eqx.field(static=True, default=False)

    @property
    def shape(self):
        return self.links.shape

    @property
    def dtype(self):
        return self.links.dtype

    def astype(self, dtype):
        return dataclasses.replace(self, gathered=self.gathered.astype(dtype), links=self.links.astype(dtype),
                                   mask=self.mask.astype(dtype))

    @property
    def T(self):
        return dataclasses.replace(self, transposed=not self.transposed)

    def entries(self):
        return jnp.concatenate([self.gathered.entries(), self.links.entries()])

    def pull(self, x):
        return self.links.pull(x)

    def __matmul__(self, x):
        m = self.mask[:, None]
        if not self.transposed:
            return m * (self.gathered @ x) + (1.0 - m) * (self.links @ x)
        return self.gathered.T @ (m * x) + self.links.T @ ((1.0 - m) * x)


def regathered_operator(h: Hierarchy, kd_leaf, B_elements, bound, dtype, *, backend="auto") -> RegatheredF:
    """The solve's operator: each wholly exposed leaf's row gathered at its centroid (module docstring, "Re-gather").

    ``kd_leaf`` (L, 3) the leaves' reflectances and ``B_elements`` (E, 3) the
    last pass's radiosities refine the leaves' gather links as they do a
    pixel's (``gather_links``, to ``bound``). A leaf partly or wholly enclosed
    keeps its row of the links (its centroid may lie in the enclosed part).
    """
    whole = np.flatnonzero(h.exposure >= 1.0)
    x = h.corners[h.leaves[whole]].mean(axis=1)
    rows, els, vals = gather_links(h, x, h.normals[h.leaves[whole]], kd_leaf[whole], B_elements, bound, backend=backend)
    gathered = _operator(h.areas.size, h.count, h.leaves[whole][rows], els, vals, h.anc_leaf, h.anc_element,
                         h.anc_weight, dtype)
    mask = np.zeros(h.count)
    mask[whole] = 1.0
    return RegatheredF(gathered, hierarchical_operator(h, dtype), jnp.asarray(mask, dtype))


# ----------------------------------------------------------------------------- the final gather


class SparseGather(eqx.Module):
    """The final gather's factors as (sample, element, value) triples: ``G (S, E)`` without its zeros.

    ``apply(values_e)`` gives (Hs, Ws, C) ``sum_e G[s, e] values_e``; ``take(index)``
    keeps some samples (a fit's pixels), as ``take_samples`` does for a dense gather.
    """

    sample: jnp.ndarray
    element: jnp.ndarray
    value: jnp.ndarray
    layout: tuple = eqx.field(static=True)

    def apply(self, values):
        n = int(np.prod(self.layout))
        out = jax.ops.segment_sum(self.value[:, None] * values[self.element], self.sample, num_segments=n)
        return out.reshape(*self.layout, values.shape[-1])

    def take(self, index):
        """The samples ``index`` ((k,) or (k, s) flat sample indices into this layout), in that order."""
        index = np.asarray(index)
        flat = index.reshape(-1)
        order = np.argsort(flat, kind="stable")
        sample = np.asarray(self.sample)
        lo = np.searchsorted(flat[order], sample, side="left")
        hi = np.searchsorted(flat[order], sample, side="right")
        count = hi - lo  # how often each triple's sample is read (usually 0 or 1)
        triple = np.repeat(np.arange(sample.size), count)
        rank = np.arange(triple.size) - np.repeat(np.cumsum(count) - count, count)
        position = order[np.repeat(lo, count) + rank]
        element, value = np.asarray(self.element), np.asarray(self.value)
        return SparseGather(jnp.asarray(position, jnp.int32), jnp.asarray(element[triple], jnp.int32),
                            jnp.asarray(value[triple], self.value.dtype), tuple(index.shape))

    @property
    def pairs(self) -> int:
        return int(self.value.shape[0])


def gather_links(h: Hierarchy, x, n, kd, B_elements, bound, *, backend="auto", seed=0):
    """The final gather's point-to-element links: ``(sample row, element, G)`` for points ``x`` (M, 3), normals ``n``.

    From every root, an element is replaced by its children while
    ``max_c kd_c max(BF_WEIGHT B_ec, spread_ec) / bound_c F_xe > 1`` (its light, or how unequal its
    radiosity is over its children, could carry a visible error); each
    kept link is the exact unoccluded point-to-element form factor times
    whether the segment to a random point of the element is unblocked (seeded: reproducible).
    """
    vertices, faces = h.roots.mesh()
    eps_ray = shadow_ray_offset(vertices)
    M = x.shape[0]
    R = h.roots.count
    rows = np.repeat(np.arange(M), R)
    els = np.tile(np.arange(R), M)
    out_r, out_e, out_f = [], [], []
    kd = np.broadcast_to(kd, (M, 3))
    # how unequal each element's radiosity is over its children: its mean is what the link carries
    kids_all = h.children
    has = kids_all[:, 0] >= 0
    Bk = B_elements[np.where(kids_all >= 0, kids_all, 0)]
    spread = np.where(has[:, None], Bk.max(axis=1) - Bk.min(axis=1), 0.0)
    while rows.size:
        F = _pair_factors(x[rows][:, None, :], n[rows], h.corners[els])[:, 0]
        kids = h.children[els, 0]
        light = np.maximum(BF_WEIGHT * B_elements[els], spread[els])
        split = (F > 0.0) & (kids >= 0) & (np.max(kd[rows] * light / bound, axis=1) * F > 1.0)
        done = (F > 0.0) & ~split
        out_r.append(rows[done]), out_e.append(els[done]), out_f.append(F[done])
        sr, se = rows[split], els[split]
        rows = np.repeat(sr, 4)
        els = h.children[se].reshape(-1)
    rows, els, F = (np.concatenate(a) for a in (out_r, out_e, out_f))
    caster = ray_backend(backend, vertices, faces, work=float(rows.size) * faces.shape[0], query="occluded")
    rng = np.random.default_rng(seed)
    blocked = np.zeros(rows.size, bool)
    for lo in range(0, rows.size, 1 << 20):
        hi = min(lo + (1 << 20), rows.size)
        start = x[rows[lo:hi]] + eps_ray * n[rows[lo:hi]]
        # a random point of the element: its expected visibility is the visible share, hidden parts included
        end = random_points(rng, h.corners[els[lo:hi]][:, None])[:, 0] + eps_ray * h.normals[els[lo:hi]]
        blocked[lo:hi] = points_blocked(caster, start, end)
    keep = ~blocked
    return rows[keep], els[keep], F[keep]

