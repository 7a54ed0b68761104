"""Batched weighted EPnP (Lepetit, Moreno-Noguer and Fua, IJCV 2009): the layer's initial pose.

Each correspondence gives two linear equations in the camera coordinates of four control
points; the equations are scaled by the correspondence's weights (``(B, M, 2)``, one per image
coordinate), so zero-weight points drop out. The control points are the weighted centroid
and the centroid displaced along the principal axes of the weighted 3D points. Planar point
sets (third principal axis below ``PLANAR_RATIO`` of the first) use three control points: the
fourth one is pinned out of the null space. The null space comes from a 4x4 eigenproblem
instead of the paper's 12x12: given the depths of the control points, their x and y
coordinates solve two small linear least-squares problems, so they are eliminated (see
:func:`_null_space`). The pose is the best, by weighted reprojection cost, of the paper's three
linearised null-space estimates, each refined by five Gauss-Newton steps on the control-point
distances, and aligned to the 3D points by weighted Procrustes (:func:`_procrustes`, with
Horn's quaternion solution, :func:`_rotation`).

Layout, for speed: every sum over the points comes from one ``(B, 10, M) @ (B, M, 6)`` product
of the centred points' moments ``[1, X, X_k X_l]`` against the six per-point weightings (the
covariance and the five blocks of the normal matrix, :func:`_moments`); the per-point arrays
are coordinates first, ``(B, k, M)``. Everything after that works on tiny matrices, written out
entry by entry on arrays with the batch last (``(..., B)``): a 4x4 solve is a few dozen
operations on ``(B,)`` rows (:func:`_solve_augmented`, :func:`_matmul`), far cheaper than a
batched LAPACK call on ``B`` tiny matrices; fixed linear maps of such entries (Horn's matrix,
a quaternion's rotation) are one matrix product over all of them. The 3x3 principal axes
have a closed form (:func:`_eigh3`); only the 4x4 null space goes to LAPACK.

The per-point work (the moments and the candidates' reprojection costs) runs in the dtype of
the inputs, everything after the sums over the points in float64, with no Python loop over
the batch: float32 inputs, already rounded to float32, give the float64 inputs' start to about
float32 accuracy. The result is a starting point for Levenberg-Marquardt, not differentiated.
No input makes it raise: where the covariance or the matrix handed to the eigen solver is not
finite, that problem's pose is NaN, and a non-positive pivot of a solve gives non-finite values
rather than an error (the caller checks).
"""

from __future__ import annotations

import itertools

import torch

from .reprojection import PlanarProblem, weighted_cost

__all__ = ["weighted_epnp"]

PLANAR_RATIO = 1e-3
"""Point sets whose third principal standard deviation is below this fraction of the first are planar."""

_PAIRS = torch.tensor(list(itertools.combinations(range(4), 2)))  # (6, 2) control-point pairs
_GN_STEPS = 5
_NEWTON_STEPS = 3
"""Newton steps polishing the largest eigenvalue of Horn's matrix (:func:`_rotation`)."""
_PRODUCT = {pair: 4 + n for n, pair in enumerate(itertools.combinations_with_replacement(range(1, 4), 2))}
_OUTER = torch.tensor(
    [[max(k, j) if min(k, j) == 0 else _PRODUCT[min(k, j), max(k, j)] for j in range(4)] for k in range(4)]
)
"""``(4, 4)``: each entry of ``[1; X][1; X]^T`` as an index into ``[1, X_1, X_2, X_3, X_k X_l (k <= l)]``."""
_SUBSETS = [[0, 1, 2, 3, 7], [0, 1, 4, 7, 7], [0, 1, 4, 2, 5]]
_SYSTEMS = (torch.tensor(_SUBSETS)[:, :, None], torch.tensor([s + [6] for s in _SUBSETS])[:, None])
"""Per linearised estimate, the rows ``(3, 5, 1)`` and columns ``(3, 1, 6)`` of its augmented normal
equations in the Gram matrix of :func:`_initial_betas` (7: a zero row and column, the padding)."""
_READ_BACK = torch.tensor([[0, 1, 2, 3], [0, 4, 5, 5], [0, 4, 3, 5]])
"""``(3, 4)``: per estimate, where its ``beta`` come from among ``[b1, b12/b1, b13/b1, b14/b1, +-sqrt(b22), 0]``
(``b1k`` is the ``k``-th solved product; ``b13`` of the third estimate is its fourth)."""


def _finite_or_identity(matrix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``matrix`` ``(B, n, n)`` with every non-finite matrix replaced by the identity, and ``(B,)`` all finite.

    LAPACK's eigen solvers raise on non-finite input; this keeps one bad problem from failing
    the batch.
    """
    finite = torch.isfinite(matrix).flatten(1).all(-1)
    eye = torch.eye(matrix.shape[-1], dtype=matrix.dtype, device=matrix.device)
    return torch.where(finite[:, None, None], matrix, eye), finite


# ----------------------------------------------------------------------------- tiny matrices, batch last


def _solve_augmented(M: torch.Tensor) -> torch.Tensor:
    """``A^-1 b`` ``(n, k, *batch)`` from the augmented matrix ``M = [A | b]`` ``(n, n + k, *batch)``.

    ``A`` symmetric positive definite: Gaussian elimination without pivoting (stable for these
    matrices), one multiply-add per row and unknown; a non-positive pivot gives non-finite
    entries, never an error.
    """
    n = M.shape[0]
    rows = []  # per unknown, its row after elimination: the coefficients of the later unknowns, then the k sides
    for i in range(n):
        rows.append(M[0, 1:] / M[0, :1])
        if i < n - 1:
            M = torch.addcmul(M[1:, 1:], M[1:, :1], rows[-1][None], value=-1)
    x = M.new_empty((n,) + rows[-1].shape)
    x[-1] = rows[-1]
    for i in reversed(range(n - 1)):
        later = n - 1 - i
        torch.addcmul(rows[i][later:], rows[i][:1], x[i + 1], value=-1, out=x[i])
        for j in range(1, later):
            x[i].addcmul_(rows[i][j : j + 1], x[i + 1 + j], value=-1)
    return x


def _matmul(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """``A @ B`` ``(n, m, *batch)`` for ``A`` ``(n, k, *batch)``, ``B`` ``(k, m, *batch)``: ``k`` multiply-adds."""
    out = A[:, 0, None] * B[0][None]
    for j in range(1, A.shape[1]):
        out = torch.addcmul(out, A[:, j, None], B[j][None])
    return out


def _eigvalsh3(A: torch.Tensor) -> torch.Tensor:
    """Eigenvalues ``(3, *batch)``, descending, of symmetric ``A`` ``(3, 3, *batch)``, in closed form.

    The trigonometric solution of the characteristic cubic (Smith, CACM 1961), accurate to
    rounding of ``||A||`` except where two eigenvalues nearly coincide (then to about
    ``sqrt(eps) ||A||``): :func:`_rotation` needs no more of it than a start for Newton.
    """
    m = (A[0, 0] + A[1, 1] + A[2, 2]) / 3
    K = A - m * torch.eye(3, dtype=A.dtype, device=A.device).view((3, 3) + (1,) * (A.dim() - 2))
    p = (K.square().sum((0, 1)) / 6).sqrt()
    det = K[0, 0] * (K[1, 1] * K[2, 2] - K[1, 2] * K[2, 1]) - K[0, 1] * (K[1, 0] * K[2, 2] - K[1, 2] * K[2, 0])
    det = det + K[0, 2] * (K[1, 0] * K[2, 1] - K[1, 1] * K[2, 0])
    ratio = 0.5 * det / torch.where(p > 0, p, 1.0) ** 3
    phi = torch.arccos(ratio.clamp(-1, 1)) / 3
    first = m + 2 * p * torch.cos(phi)
    last = m + 2 * p * torch.cos(phi + 2 * torch.pi / 3)
    return torch.stack([first, 3 * m - first - last, last])


def _eigh3(A: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigenvalues ``(3, *batch)``, descending, and eigenvectors ``(3, 3, *batch)`` of symmetric ``A (3, 3, *batch)``.

    The eigenvectors are the columns, orthonormal. In closed form, robust to repeated
    eigenvalues (the scheme of Eberly, "A robust eigensolver for 3x3 symmetric matrices", 2014):
    of the closed-form eigenvalues (:func:`_eigvalsh3`), the one farther from the middle one is
    at least half their spread from both others, so its eigenvector is accurate as the largest
    cross product of two rows of ``A - lambda I``; the other two eigenpairs are those of ``A``
    restricted to the plane orthogonal to it, a 2x2 symmetric problem solved by one rotation
    angle. The far eigenvalue is the Rayleigh quotient of its vector; a multiple of the identity
    gets the standard basis. ``A`` is first scaled to a largest entry of 1 (no overflow or
    underflow in the products).
    """
    batch = A.shape[2:]
    tiny = torch.finfo(A.dtype).tiny
    norm = A.abs().amax((0, 1)).clamp_min(tiny)
    A = A / norm
    lam = _eigvalsh3(A)
    first = (lam[0] - lam[1]) >= (lam[1] - lam[2])  # the largest eigenvalue is the far one
    eye = torch.eye(3, dtype=A.dtype, device=A.device).view((3, 3) + (1,) * len(batch))
    r0, r1, r2 = (A - torch.where(first, lam[0], lam[2]) * eye).unbind(0)
    crosses = torch.stack([torch.linalg.cross(a, b, dim=0) for a, b in ((r0, r1), (r0, r2), (r1, r2))])
    largest, pick = crosses.square().sum(1).max(0)
    far = crosses.gather(0, pick[None, None].expand((1, 3) + batch))[0] / largest.sqrt().clamp_min(tiny)
    far = torch.where(largest > 0, far, eye[:, 0])
    fx, fy, fz = far.unbind(0)
    zero = torch.zeros_like(fx)
    u = torch.where(fx.abs() > fy.abs(), torch.stack([-fz, zero, fx]), torch.stack([zero, fz, -fy]))
    u = u / u.square().sum(0).sqrt().clamp_min(tiny)  # (u, w): an orthonormal basis of the plane orthogonal to far
    w = torch.linalg.cross(far, u, dim=0)
    Au, Aw, Af = (_matmul(A, v[:, None])[:, 0] for v in (u, w, far))
    a, b, c = (u * Au).sum(0), (u * Aw).sum(0), (w * Aw).sum(0)  # the 2x2 problem [[a, b], [b, c]]
    theta = 0.5 * torch.atan2(2 * b, a - c)
    high, low = theta.cos() * u + theta.sin() * w, theta.cos() * w - theta.sin() * u
    middle, radius = 0.5 * (a + c), torch.hypot(0.5 * (a - c), b)
    pair = [middle + radius, middle - radius]
    rayleigh = (far * Af).sum(0)
    values = norm * torch.where(first, torch.stack([rayleigh] + pair), torch.stack(pair + [rayleigh]))
    vectors = torch.where(first, torch.stack([far, high, low], 1), torch.stack([high, low, far], 1))
    return values, vectors


def _adjugate_table() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Index tables for :func:`_adjugate` of a symmetric 4x4 matrix.

    Per entry ``(i, j)``, ``i <= j``, of the adjugate (row-major upper triangle, ``(10, 3)`` each):
    three entries of the matrix, three of its 2x2 minors (:func:`_minors`: rows 0-1 first, then
    rows 2-3) and three signs, whose products sum to the entry; and ``(16,)``, each entry of the
    full adjugate as an index into the ten. Entry ``[i, j]`` is the cofactor of ``(j, i)``: the
    determinant of the 3x3 matrix without row ``j`` and column ``i``, expanded along the row that
    shares ``j``'s row pair (``{0, 1}`` or ``{2, 3}``), against the 2x2 minors of the other pair.
    """
    pair = {p: n for n, p in enumerate(itertools.combinations(range(4), 2))}
    upper = list(itertools.combinations_with_replacement(range(4), 2))
    entries, minors, signs = [], [], []
    for i, j in upper:
        rows, cols = [r for r in range(4) if r != j], [c for c in range(4) if c != i]
        expand, offset = (1 - j, 6) if j < 2 else (5 - j, 0)
        for c in cols:
            entries.append(4 * expand + c)
            minors.append(offset + pair[tuple(x for x in cols if x != c)])
            signs.append((-1) ** (i + j + rows.index(expand) + cols.index(c)))
    full = [upper.index((min(i, j), max(i, j))) for i in range(4) for j in range(4)]
    return (
        torch.tensor(entries).view(10, 3),
        torch.tensor(minors).view(10, 3),
        torch.tensor(signs, dtype=torch.float64).view(10, 3),
        torch.tensor(full),
    )


_ADJUGATE = _adjugate_table()


def _minor_table() -> tuple[torch.Tensor, torch.Tensor]:
    """Index tables for :func:`_minors` and :func:`_det4`.

    ``(4, 12)``: per 2x2 minor ``A[r, i] A[r + 1, j] - A[r, j] A[r + 1, i]`` (rows ``r = 0``,
    then ``r = 2``, columns in the order of :data:`_PAIRS`) its four factors as indices into the
    flattened matrix; and ``(6,)``: the Laplace signs of the determinant's expansion along
    rows 0-1 (pair ``k`` of rows 0-1 against the complementary pair ``5 - k`` of rows 2-3).
    """
    i, j = _PAIRS.unbind(-1)
    rows = torch.tensor([0, 2]).repeat_interleave(6)
    i, j = i.repeat(2), j.repeat(2)
    factors = torch.stack([4 * rows + i, 4 * rows + 4 + j, 4 * rows + j, 4 * rows + 4 + i])
    return factors, torch.tensor([1.0, -1.0, 1.0, 1.0, -1.0, 1.0], dtype=torch.float64)


_MINORS, _LAPLACE = _minor_table()


def _minors(A: torch.Tensor) -> torch.Tensor:
    """The 2x2 minors of rows 0-1, then of rows 2-3, of ``A`` ``(4, 4, *batch)``, ``(12, *batch)``.

    Columns in the order of :data:`_PAIRS` (``01, 02, 03, 12, 13, 23``).
    """
    a, b, c, d = A.reshape((16,) + A.shape[2:])[_MINORS.to(A.device)]
    return torch.addcmul(a * b, c, d, value=-1)


def _det4(minors: torch.Tensor) -> torch.Tensor:
    """The determinant of a 4x4 matrix from its :func:`_minors` (Laplace expansion along rows 0-1)."""
    signs = _LAPLACE.to(minors.device, minors.dtype).view((6,) + (1,) * (minors.dim() - 1))
    return (minors[:6] * minors[6:].flip(0) * signs).sum(0)


def _adjugate(A: torch.Tensor) -> torch.Tensor:
    """The adjugate ``(4, 4, *batch)`` of symmetric ``A`` ``(4, 4, *batch)`` (``A adj(A) = det(A) I``)."""
    entries, minors, signs, full = (v.to(A.device) for v in _ADJUGATE)
    batch = A.shape[2:]
    terms = A.reshape((16,) + batch)[entries] * _minors(A)[minors]
    upper = (terms * signs.to(A.dtype).view((10, 3) + (1,) * len(batch))).sum(1)
    return upper[full].view((4, 4) + batch)


# ----------------------------------------------------------------------------- the EPnP stages


def _control_points(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The control-point frame of every problem, from the weighted covariance ``cov`` ``(B, 3, 3)`` of its points.

    Returns:
        The principal axes ``(B, 3, 3)`` (columns, descending) and standard deviations
        ``(B, 3)``, so that control point ``j >= 1`` is ``c0 + scale_j axes_j`` (``c0`` the
        weighted centroid); the map ``G`` ``(B, 4, 4)`` from ``[1; X - c0]`` to a point's
        barycentric coordinates ``alpha = [1 - sum a, a]``, ``a`` its whitened coordinates along
        the axes (a planar problem's third one zeroed); the planar flags and the finite flags
        ``(B,)``.
    """
    cov, finite = _finite_or_identity(cov)
    evals, evecs = _eigh3(cov.permute(1, 2, 0))  # descending
    scale = evals.T.clamp_min(0).sqrt()  # (B, 3)
    axes = evecs.permute(2, 0, 1)
    coplanar = scale[:, 2] <= PLANAR_RATIO * scale[:, 0]
    kept = torch.cat([torch.ones_like(scale[:, :2]), (~coplanar[:, None]).to(scale.dtype)], -1)
    whiten = axes.transpose(1, 2) * (kept / torch.where(scale > 0, scale, 1.0))[..., None]  # a = whiten (X - c0)
    G = torch.zeros(cov.shape[0], 4, 4, dtype=cov.dtype, device=cov.device)
    G[:, 0, 0] = 1.0
    G[:, 0, 1:] = -whiten.sum(1)
    G[:, 1:, 1:] = whiten
    return axes, scale, G, coplanar, finite


def _null_space(moments: torch.Tensor, G: torch.Tensor, coplanar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The four null vectors of the weighted EPnP system ``(3, 4, 4, B)`` and ``(B,)`` finite flags.

    Index ``[x, j, k, b]`` is coordinate ``x`` of control point ``j`` of null vector ``k``
    (smallest eigenvalue first). Point ``m`` contributes the rows ``w_c alpha_m (x) [e_c - x_c e_z]``
    (``c`` = image x, y). Ordered by coordinate, ``c = [c^x, c^y, c^z]`` (the x, y and z of the
    four control points), the normal matrix has the 4x4 blocks ``N_xx = sum a alpha alpha^T``,
    ``N_yy = sum b alpha alpha^T``, ``N_xy = 0``, ``N_xz = -G_x``, ``N_yz = -G_y`` with
    ``G_x = sum a x alpha alpha^T``, ``G_y = sum b y alpha alpha^T``, and
    ``N_zz = sum (a x^2 + b y^2) alpha alpha^T`` (``a, b = w_x^2, w_y^2``): with
    ``alpha = G [1; X - c0]``, each is ``G (sum c [1; X - c0][1; X - c0]^T) G^T`` for its weighting
    ``c``, the sums read from ``moments``. Given ``c^z`` the residual is least for
    ``c^x = E_x c^z``, ``E_x = N_xx^-1 G_x`` (and likewise ``y``), which leaves the 4x4 Schur
    complement ``S = N_zz - G_x^T E_x - G_y^T E_y`` in ``c^z``: its eigenvectors, completed with
    their ``x`` and ``y`` and scaled to unit length, are the null vectors (exactly those of the
    12x12 matrix where the null space is exact, as for noise-free points). A planar problem pins
    the fourth control point by adding the trace of the normal matrix to its three diagonal
    entries.

    Args:
        moments: ``(B, 10, 5)``: the sums over the points of ``h = [1, X - c0, (X - c0)_k (X - c0)_l]``
            weighted by ``[a, b, a x, b y, a x^2 + b y^2]`` (``x, y`` the normalised image coordinates).
        G: ``(B, 4, 4)`` (:func:`_control_points`).
        coplanar: ``(B,)`` planar flags.
    """
    outer = moments.permute(1, 2, 0).contiguous()[_OUTER.to(moments.device)]  # (4, 4, 5, B)
    G = G.permute(1, 2, 0)[:, :, None]
    blocks = _matmul(_matmul(G.contiguous(), outer), G.transpose(0, 1).contiguous())  # N_xx, N_yy, G_x, G_y, N_zz
    pin = torch.where(coplanar, blocks.diagonal(0, 0, 1)[[0, 1, 4]].sum((0, 2)), 0.0)
    blocks[3, 3, [0, 1, 4]] += pin
    E = _solve_augmented(torch.cat([blocks[:, :, :2], blocks[:, :, 2:4]], 1))  # (4, 4, 2, B): E_x, E_y
    S = blocks[:, :, 4] - _matmul(blocks[:, :, 2:4].transpose(0, 1), E).sum(2)
    S, finite = _finite_or_identity((0.5 * (S + S.transpose(0, 1))).permute(2, 0, 1))
    cz = torch.linalg.eigh(S)[1].permute(1, 2, 0).contiguous()  # (4 control points, 4 vectors, B), ascending
    coords = torch.cat([_matmul(E, cz[:, :, None]).permute(2, 0, 1, 3), cz[None]], 0)  # (3, 4, 4, B)
    return coords / coords.square().sum((0, 1), keepdim=True).sqrt(), finite


def _initial_betas(d: torch.Tensor, rho: torch.Tensor, mask: torch.Tensor, kept: torch.Tensor) -> torch.Tensor:
    """The paper's three linearised estimates of the null-space coefficients, ``(4, 3, B)``.

    The pair constraints ``||sum_k beta_k dv_k||^2 = rho`` are linear in the products
    ``beta_kl``; the estimates solve for ``[b11, b12, b13, b14]``, ``[b11, b12, b22]`` and
    ``[b11, b12, b22, b13, b23]``, all columns of one matrix of six
    (``[d_11, 2 d_12, 2 d_13, 2 d_14, d_22, 2 d_23]`` per pair), so their normal equations are
    principal blocks of one Gram matrix. They are zero-padded to five unknowns and solved
    together with a tiny ridge (``1e-12`` of each system's trace, so the padding solves to 0),
    and the coefficients are read back: ``beta_1 = sqrt(b11)`` (after flipping the sign of the
    solution when ``b11 < 0``), ``beta_2 = sign(b12) sqrt(b22)`` where ``b22`` is solved for, and
    further ``beta_k = b1k / beta_1``.

    Args:
        d: dot products ``dv_k . dv_l`` of the null-vector differences over the control-point
            pairs ``(4, 4, 6, B)``: pair ``p`` has squared length ``beta^T d[..., p] beta``.
        rho: squared world distances of the pairs ``(6, B)``.
        mask: pairs used ``(6, B)`` (planar problems skip the fourth control point).
        kept: ``(B,)`` 0 for planar problems, whose ``beta_4`` is 0 (with three control points
            there are only three pair constraints).
    """
    B = d.shape[-1]
    columns = torch.stack([d[0, 0], 2 * d[0, 1], 2 * d[0, 2], 2 * kept * d[0, 3], d[1, 1], 2 * d[1, 2], rho])
    columns = columns * mask  # (7, 6 pairs, B): the six products, then rho
    gram = torch.nn.functional.pad(_matmul(columns, columns.transpose(0, 1)), (0, 0, 0, 1, 0, 1))  # (8, 8, B)
    rows, cols = (v.to(d.device) for v in _SYSTEMS)
    M = gram[rows, cols].permute(1, 2, 0, 3)  # (5, 6, 3, B): the three padded augmented systems
    ridge = 1e-12 * M.diagonal(0, 0, 1).sum(-1).clamp_min(1e-300)
    M.diagonal(0, 0, 1)[..., :5].add_(ridge[..., None])
    x = _solve_augmented(M)[:, 0]  # (5, 3, B)
    x = x * torch.where(x[:1] < 0, -1.0, 1.0)
    beta1 = x[0].clamp_min(0).sqrt()
    root = x[2].clamp_min(0).sqrt()
    sources = torch.cat(
        [
            beta1[None],
            x[1:4] / torch.where(beta1 > 0, beta1, 1.0),
            torch.where(x[1] < 0, -root, root)[None],
            torch.zeros_like(beta1)[None],
        ]
    )  # (6, 3, B)
    return sources.gather(0, _READ_BACK.to(d.device).T[..., None].expand(4, 3, B))


def _refine_betas(
    beta: torch.Tensor, d: torch.Tensor, rho: torch.Tensor, mask: torch.Tensor, kept: torch.Tensor
) -> torch.Tensor:
    """Gauss-Newton on the pair distances ``beta^T d_p beta = rho_p``, ``(4, C, B)``; arguments as above.

    Each step solves the normal equations with a tiny damping (``1e-9`` of their trace); a planar
    problem's ``beta_4`` stays 0.
    """
    d = d[..., None, :]  # (4, 4, 6, 1, B)
    scale = 2 * mask * torch.stack([torch.ones_like(kept)] * 3 + [kept])[:, None]  # (4, 6, B)
    scale, mask, rho = scale[..., None, :], mask[:, None], rho[:, None]
    d_beta = torch.empty((4, 6) + beta.shape[1:], dtype=beta.dtype, device=beta.device)  # (4, 6, C, B)
    augmented = torch.empty((5,) + d_beta.shape[1:], dtype=beta.dtype, device=beta.device)  # [J; err] (5, 6, C, B)
    normal = torch.empty((4, 5) + beta.shape[1:], dtype=beta.dtype, device=beta.device)  # [J^T J | J^T err]
    for _ in range(_GN_STEPS):
        torch.mul(d[:, 0], beta[0], out=d_beta)  # sum_l d[k, l, p] beta_l
        for col in range(1, 4):
            d_beta.addcmul_(d[:, col], beta[col])
        err = torch.mul(d_beta[0], beta[0], out=augmented[4])
        for k in range(1, 4):
            err.addcmul_(d_beta[k], beta[k])
        err.sub_(rho).mul_(mask)
        torch.mul(d_beta, scale, out=augmented[:4])
        torch.mul(augmented[:4, 0, None], augmented[None, :, 0], out=normal)
        for p in range(1, 6):
            normal.addcmul_(augmented[:4, p, None], augmented[None, :, p])
        diagonal = normal.diagonal(0, 0, 1)
        diagonal.add_(1e-9 * diagonal.sum(-1, keepdim=True).clamp_min(1e-300))
        beta = beta - _solve_augmented(normal)[:, 0]
    return beta


def _coefficients(null: torch.Tensor, scale: torch.Tensor, kept: torch.Tensor) -> torch.Tensor:
    """The null-space coefficients ``(4, 3, B)`` of the three candidates: linearised, then refined.

    Args:
        null: the null vectors ``(3, 4, 4, B)`` (:func:`_null_space`).
        scale: principal standard deviations ``(B, 3)``: control point ``j >= 1`` is
            ``c0 + scale_j axes_j``, so the squared pair distances are ``s_j^2`` and
            ``s_i^2 + s_j^2`` (the axes are orthonormal).
        kept: ``(B,)`` 0 for planar problems.
    """
    i, j = _PAIRS.to(null.device).unbind(-1)
    dv = null[:, i] - null[:, j]  # (3, 6 pairs, 4 vectors, B)
    d = _matmul(dv.permute(2, 0, 1, 3), dv.permute(0, 2, 1, 3))  # (4, 4, 6, B): dv_k . dv_l per pair
    s2 = torch.where(scale > 0, scale, 1.0).square().T.contiguous()  # (3, B)
    rho = torch.cat([s2, s2[i[3:] - 1] + s2[j[3:] - 1]])  # (6, B)
    mask = torch.where(j[:, None] < 3, 1.0, kept)  # (6, B): planar, no pair with the fourth control point
    return _refine_betas(_initial_betas(d, rho, mask, kept), d, rho, mask, kept)


def _horn_matrix(F: torch.Tensor) -> torch.Tensor:
    """Horn's traceless symmetric matrix ``N(F)`` ``(4, 4, *batch)`` of ``F`` ``(3, 3, *batch)``, linear in ``F``.

    Tabulated once (:data:`_HORN`); Horn's ``S_ab = F[b, a]`` pairs object coordinate ``a``
    with camera coordinate ``b``.
    """
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = (row.unbind(0) for row in F.transpose(0, 1).unbind(0))
    return torch.stack(
        [
            torch.stack([xx + yy + zz, yz - zy, zx - xz, xy - yx]),
            torch.stack([yz - zy, xx - yy - zz, xy + yx, zx + xz]),
            torch.stack([zx - xz, xy + yx, yy - xx - zz, yz + zy]),
            torch.stack([xy - yx, zx + xz, yz + zy, zz - xx - yy]),
        ]
    )


def _quaternion_rotation(Q: torch.Tensor) -> torch.Tensor:
    """The rotation ``(3, 3, *batch)`` of the unit quaternion ``q = (w, x, y, z)`` from ``Q = q q^T``.

    ``Q`` ``(4, 4, *batch)``; linear in ``Q`` (its upper triangle), tabulated once (:data:`_QUATERNION`).
    """
    (ww, wx, wy, wz), (_, xx, xy, xz), (_, _, yy, yz), (_, _, _, zz) = (row.unbind(0) for row in Q.unbind(0))
    return torch.stack(
        [
            torch.stack([ww + xx - yy - zz, 2 * (xy - wz), 2 * (xz + wy)]),
            torch.stack([2 * (xy + wz), ww - xx + yy - zz, 2 * (yz - wx)]),
            torch.stack([2 * (xz - wy), 2 * (yz + wx), ww - xx - yy + zz]),
        ]
    )


_HORN = _horn_matrix(torch.eye(9, dtype=torch.float64).view(3, 3, 9)).reshape(16, 9)
"""``(16, 9)``: ``N(F)`` flattened, as a matrix acting on ``F`` flattened."""
_QUATERNION = _quaternion_rotation(torch.eye(16, dtype=torch.float64).view(4, 4, 16)).reshape(9, 16)
"""``(9, 16)``: the rotation flattened, as a matrix acting on ``q q^T`` flattened."""


def _rotation(F: torch.Tensor) -> torch.Tensor:
    """The rotation ``Q`` ``(3, 3, *batch)`` maximising ``tr(Q^T F)`` for ``F`` ``(3, 3, *batch)`` of rank 2 or 3.

    Horn's closed form (JOSA A, 1987): ``Q`` is the rotation of the unit quaternion that is the
    top eigenvector of a traceless symmetric 4x4 matrix ``N(F)``, whose largest eigenvalue is
    ``s_1 + s_2 + sign(det F) s_3`` (``s`` the singular values of ``F``). The singular values
    come from the closed-form eigenvalues of ``F^T F`` (:func:`_eigvalsh3`); a few Newton steps
    on the characteristic polynomial ``l^4 + c2 l^2 + c1 l + c0`` of ``N`` (``c2 = -tr(N^2) / 2
    = -2 ||F||^2``, ``c1 = -8 det F``, ``c0 = det N``) make that eigenvalue exact to rounding, as
    in Theobald's QCP (Acta Cryst. A, 2005); the eigenvector is the largest column of the
    adjugate of ``N - l I`` (rank one). This is the SVD solution ``U diag(1, 1, det(U V^T)) V^T``
    without a singular value decomposition. ``F`` is first scaled to a largest entry of 1 (no
    overflow). ``N(F)`` and the rotation of a quaternion are linear maps, one matrix product each.
    """
    F = F / F.abs().amax((0, 1), keepdim=True).clamp_min(torch.finfo(F.dtype).tiny)
    batch = F.shape[2:]
    N = (_HORN.to(F) @ F.reshape(9, -1)).view((4, 4) + batch)
    det_F = (F[:, 0] * torch.linalg.cross(F[:, 1], F[:, 2], dim=0)).sum(0)
    c2 = -2 * F.square().sum((0, 1))
    c1 = -8 * det_F
    c0 = _det4(_minors(N))
    sigma = _eigvalsh3(_matmul(F.transpose(0, 1), F)).clamp_min(0).sqrt()  # singular values, descending
    lam = sigma[0] + sigma[1] + torch.where(det_F < 0, -sigma[2], sigma[2])  # Horn: the largest eigenvalue
    for _ in range(_NEWTON_STEPS):
        lam2 = lam * lam
        value = (lam2 + c2) * lam2 + c1 * lam + c0
        slope = (4 * lam2 + 2 * c2) * lam + c1
        lam = torch.where(slope > 0, lam - value / slope, lam)
    N.diagonal(0, 0, 1).sub_(lam[..., None])  # N - lam I
    adjugate = _adjugate(N)  # rank 1, every column a multiple of the eigenvector
    norms = adjugate.square().sum(0)  # (4, *batch)
    largest, column = norms.max(0)
    q = adjugate.gather(1, column[None, None].expand((4, 1) + batch))[:, 0]
    outer = (q[:, None] * q[None]).reshape(16, -1) / largest.clamp_min(torch.finfo(F.dtype).tiny).reshape(-1)
    return (_QUATERNION.to(F) @ outer).view((3, 3) + batch)


def _procrustes(
    cam_controls: torch.Tensor, axes: torch.Tensor, scale: torch.Tensor, kept: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted rigid alignment of the object points to the camera points ``alpha^T cam_controls``.

    The camera points are linear in the control points and the whitened coordinates have zero
    weighted mean and identity covariance, so the weighted camera centroid is the first control
    point and the cross-covariance is ``D diag(kept scale) axes^T``, ``D`` the differences of
    the other three control points to it: the rotation is ``Q axes^T`` with ``Q`` the rotation
    closest to ``D diag(kept scale)`` (:func:`_rotation`), without a sum over the points (a
    left-handed set of axes is made right-handed by flipping the third axis and the third
    column of ``D diag(kept scale)``, which leaves the cross-covariance unchanged). Control
    points whose centroid lies behind the camera are first mirrored through the camera centre
    (the sign of the null-space solution is arbitrary).

    Args:
        cam_controls: camera-frame control points ``(3, 4, C, B)`` (coordinate, control point,
            candidate, problem).
        axes: principal axes ``(3, 3, B)`` (``[:, k]`` the ``k``-th axis).
        scale: principal standard deviations ``(3, B)``.
        kept: ``(B,)``, 0 for planar problems (their third axis is not used).

    Returns:
        ``R`` ``(3, 3, C, B)`` and the camera-frame centroid ``(3, C, B)``: ``camera point ~ R (X - c0) + centroid``.
    """
    cam_controls = cam_controls * torch.where(cam_controls[2:3, :1] < 0, -1.0, 1.0)
    centroid = cam_controls[:, 0]  # (3, C, B)
    u, v, w = axes.unbind(1)
    handed = torch.where((u * torch.linalg.cross(v, w, dim=0)).sum(0) < 0, -1.0, 1.0)  # det(axes)
    signed = torch.stack([torch.ones_like(kept), torch.ones_like(kept), kept * handed]) * scale
    axes = torch.stack([u, v, w * handed], 1)  # right-handed
    Q = _rotation((cam_controls[:, 1:] - cam_controls[:, :1]) * signed[None, :, None])
    R = (Q[:, None] * axes[None, :, :, None]).sum(2)  # R[i, j] = sum_k Q[i, k] axes[j, k]
    return R, centroid


def _moments(
    x3d: torch.Tensor, x2d: torch.Tensor, weight: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The per-point half of EPnP, in the dtype of the inputs: every sum over the points that the rest needs.

    Args:
        x3d, x2d, weight, K: as :func:`weighted_epnp` takes them.

    Returns:
        ``moments`` ``(B, 10, 6)`` in float64: the sums over the points of
        ``h = [1, X, X_k X_l (k <= l)]`` (``X`` centred on the weighted centroid) weighted by
        ``pw`` (the point weights ``w_x^2 + w_y^2``, summing to 1) and by
        ``[a, b, a x, b y, a x^2 + b y^2]`` (:func:`_null_space`; ``a, b`` the squared weights,
        scaled to a largest one of 1, ``x, y`` the normalised image coordinates); the weighted
        centroid ``c0`` ``(B, 3, 1)``; coordinates first, the homogeneous centred points
        ``[1; X]`` ``(B, 4, M)`` and the pixels ``(B, 2, M)``; ``pw`` ``(B, M)``.
    """
    B, M = x3d.shape[:2]
    h = x3d.new_empty(B, 10, M)  # [1, X - c0, (X - c0)_k (X - c0)_l]
    data = x3d.new_empty(B, 8, M)  # pixels, then the six weightings
    h[:, 0].fill_(1.0)
    points, pixels, pw, w2 = h[:, 1:4], data[:, :2], data[:, 2], data[:, 3:5]
    for values, rows in ((x3d, points), (x2d, pixels), (weight, w2)):
        rows.copy_(values.transpose(1, 2))
    w2.div_(w2.abs().amax((1, 2), keepdim=True).clamp_min(torch.finfo(x3d.dtype).tiny)).square_()  # scale-free
    torch.add(w2[:, 0], w2[:, 1], out=pw)
    pw.div_(pw.sum(-1, keepdim=True))
    K_inv = torch.linalg.inv_ex(K.double())[0].to(x3d.dtype)
    rays = torch.baddbmm(K_inv[:, :, 2:], K_inv[:, :, :2], pixels)  # (B, 3, M)
    xn = rays[:, :2].div_(rays[:, 2:])
    torch.mul(w2, xn, out=data[:, 5:7])
    torch.addcmul(data[:, 5] * xn[:, 0], data[:, 6], xn[:, 1], out=data[:, 7])
    c0 = torch.bmm(points, pw[..., None])  # (B, 3, 1): the weighted centroid
    points.sub_(c0)
    for k, start in enumerate((4, 7, 9)):
        torch.mul(points[:, k : k + 1], points[:, k:], out=h[:, start : start + 3 - k])
    moments = torch.bmm(h, data[:, 2:].transpose(1, 2))  # (B, 10, 6): weighted by pw, then the null-space weightings
    return moments.double(), c0, h[:, :4], pixels, pw


def weighted_epnp(
    x3d: torch.Tensor, x2d: torch.Tensor, weight: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted EPnP pose for every problem of a batch.

    Args:
        x3d: object points ``(B, M, 3)``.
        x2d: pixels ``(B, M, 2)``.
        weight: per-coordinate weights ``(B, M, 2)``; at least 4 points per problem must have a
            positive weight and the weighted 3D points must not be collinear.
        K: intrinsics ``(B, 3, 3)``.

    Returns:
        ``R (B, 3, 3)`` and ``t (B, 3)`` in the dtype of ``x3d``; entries of ill-posed problems
        may be non-finite (the caller checks).
    """
    moments, c0, points, pixels, pw = _moments(x3d, x2d, weight, K)
    axes, scale, G, coplanar, finite = _control_points(moments[:, _OUTER[1:, 1:].to(x3d.device), 0])
    null, finite_null = _null_space(moments[..., 1:], G, coplanar)
    kept = (~coplanar).to(null.dtype)
    cam_controls = _matmul(null.flatten(0, 1), _coefficients(null, scale, kept)).view(3, 4, 3, x3d.shape[0])
    R, centroid = _procrustes(cam_controls, axes.permute(1, 2, 0).contiguous(), scale.T.contiguous(), kept)
    centred = PlanarProblem(points, pixels, weight.transpose(1, 2), K, pw > 0)  # candidate poses [centroid | R]
    cost = weighted_cost(centred, torch.cat([centroid[:, None], R], 1).permute(3, 2, 0, 1).to(x3d.dtype))
    t = centroid - _matmul(R, c0.permute(1, 2, 0).double().contiguous()[:, :, None])[:, 0]  # (3, C, B)
    pose = torch.cat([R, t[:, None]], 1).permute(3, 2, 0, 1).to(x3d.dtype)  # (B, 3, 3, 4)
    best = torch.where(torch.isfinite(cost), cost, float("inf")).argmin(-1)
    pose = pose.gather(1, best.view(-1, 1, 1, 1).expand(-1, 1, 3, 4))[:, 0]
    pose = torch.where((finite & finite_null)[:, None, None], pose, float("nan"))
    return pose[..., :3], pose[..., 3]
