"""Property tests for the Lorentz geometry core (Sec. 3.1, App. B.2)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from echo_vla import geometry as G

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
CURVATURES = st.sampled_from([0.5, 1.0, 2.0])


@st.composite
def space_vectors(draw, n: int = 6, max_norm: float = 1e3, min_norm: float = 0.0):
    """Space parts of Lorentz points with norms from ~0 (near the origin) to ``max_norm``."""
    seed = draw(st.integers(0, 2**31 - 1))
    gen = torch.Generator().manual_seed(seed)
    direction = torch.randn(n, generator=gen, dtype=torch.float64)
    direction = direction / direction.norm()
    log_norm = draw(st.floats(math.log10(max(min_norm, 1e-6)), math.log10(max_norm)))
    if draw(st.booleans()) and min_norm == 0.0:
        return torch.zeros(n, dtype=torch.float64)
    return direction * 10.0**log_norm


def point(xs: torch.Tensor, c: float) -> torch.Tensor:
    return torch.cat([G.time_from_space(xs, c=c), xs], dim=-1)


def manifold_residual(x: torch.Tensor, c: float) -> torch.Tensor:
    """|<x,x>_L + 1/c| relative to x_0^2: how far a point is off the hyperboloid."""
    ip = -x[..., 0] ** 2 + (x[..., 1:] ** 2).sum(-1)
    return (ip + 1.0 / c).abs() / (x[..., 0] ** 2)


# ---------------------------------------------------------------------------------------------- manifold
@SETTINGS
@given(xs=space_vectors(), v=space_vectors(max_norm=8.0), c=CURVATURES)
def test_outputs_lie_on_the_manifold(xs, v, c):
    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 1e-5)):
        x = point(xs, c).to(dtype)
        y = G.expmap0(v.to(dtype), c=c)
        outs = [G.project(x * 1.001, c=c), y, G.expmap(x, G.logmap(x, y, c=c), c=c), G.geodesic(x, y, 0.3, c=c)]
        outs.append(G.lorentz_centroid(torch.stack([x, y]), c=c))
        for out in outs:
            assert torch.isfinite(out).all()
            assert float(manifold_residual(out, c)) < tol
            assert float(out[0]) > 0


@SETTINGS
@given(v=space_vectors(max_norm=6.0), c=CURVATURES)
def test_logmap0_inverts_expmap0(v, c):
    assert torch.allclose(G.logmap0(G.expmap0(v, c=c), c=c), v, atol=1e-9, rtol=1e-9)
    v32 = v.float()
    assert torch.allclose(G.logmap0(G.expmap0(v32, c=c), c=c), v32, atol=1e-4, rtol=1e-3)


@SETTINGS
@given(xs=space_vectors(max_norm=30.0), ys=space_vectors(max_norm=30.0), c=CURVATURES)
def test_expmap_inverts_logmap(xs, ys, c):
    x, y = point(xs, c), point(ys, c)
    back = G.expmap(x, G.logmap(x, y, c=c), c=c)
    scale = 1.0 + y.abs().max()
    assert float((back - y).abs().max() / scale) < 1e-7


@SETTINGS
@given(
    xs=space_vectors(), ys=space_vectors(), zs=space_vectors(), c=CURVATURES
)
def test_distance_is_a_metric(xs, ys, zs, c):
    x, y, z = point(xs, c), point(ys, c), point(zs, c)
    dxy, dyx = G.dist(x, y, c=c), G.dist(y, x, c=c)
    assert torch.allclose(dxy, dyx, rtol=1e-9, atol=1e-9)
    assert float(G.dist(x, x, c=c)) == 0.0
    assert float(dxy) >= 0
    assert float(dxy) <= float(G.dist(x, z, c=c) + G.dist(z, y, c=c)) + 1e-7
    pw = G.pairwise_dist(torch.stack([x, y, z]), torch.stack([x, y, z]), c=c)
    assert torch.allclose(pw, pw.T, atol=1e-6)
    assert torch.allclose(pw[0, 1], dxy, rtol=1e-5, atol=1e-4)


@SETTINGS
@given(xs=space_vectors(max_norm=50.0), ys=space_vectors(max_norm=50.0), c=CURVATURES)
def test_distance_matches_acosh_definition_in_float64(xs, ys, c):
    x, y = point(xs, c), point(ys, c)
    ref = torch.acosh(torch.clamp_min(-c * G.inner(x, y), 1.0)) / math.sqrt(c)
    assert abs(float(G.dist(x, y, c=c) - ref)) < 1e-6 * (1 + float(ref))


def test_near_points_keep_float32_precision_far_from_origin():
    """Two points 1e-3 apart at |x_space| = 1e3: the naive acosh form returns garbage in float32."""
    xs = torch.zeros(4, dtype=torch.float64)
    xs[0] = 1e3
    ys = xs.clone()
    ys[1] = 1e-3  # a tangential space offset of 1e-3 has hyperbolic length ~1e-3
    x, y = point(xs, 1.0), point(ys, 1.0)
    ref = float(G.dist(x, y))
    d32 = float(G.dist(x.float(), y.float()))
    assert ref == pytest.approx(1e-3, rel=1e-3)
    assert d32 == pytest.approx(ref, rel=1e-2)


@SETTINGS
@given(xs=space_vectors(max_norm=20.0), ys=space_vectors(max_norm=20.0), rho=st.floats(0.0, 1.0), c=CURVATURES)
def test_geodesic_endpoints_and_constant_speed(xs, ys, rho, c):
    x, y = point(xs, c), point(ys, c)
    d = float(G.dist(x, y, c=c))
    tol = 1e-6 * (1 + d)
    assert float(G.dist(G.geodesic(x, y, 0.0, c=c), x, c=c)) < tol
    assert float(G.dist(G.geodesic(x, y, 1.0, c=c), y, c=c)) < tol
    m = G.geodesic(x, y, rho, c=c)
    assert float(G.dist(x, m, c=c)) == pytest.approx(rho * d, abs=tol)
    assert float(G.dist(m, y, c=c)) == pytest.approx((1 - rho) * d, abs=tol)


def test_geodesic_keeps_float32_precision_far_from_the_origin():
    """At tangent radius 8 the exp/log composition in float32 lands tens of units off the geodesic; the
    closed form stays on it (distances to both ends split as rho : 1 - rho)."""
    gen = torch.Generator().manual_seed(0)
    v = torch.randn(64, 16, generator=gen, dtype=torch.float64)
    x = G.expmap0(8.0 * v / v.norm(dim=-1, keepdim=True))
    y = G.expmap0(8.0 * torch.roll(v, 1, 0) / v.norm(dim=-1, keepdim=True))
    rho = torch.rand(64, generator=gen, dtype=torch.float64)
    d = G.dist(x, y)
    ref = G.geodesic(x, y, rho)
    assert float((G.dist(x, ref) - rho * d).abs().max()) < 1e-6
    assert float((G.dist(ref, y) - (1 - rho) * d).abs().max()) < 1e-6
    got = G.geodesic(x.float(), y.float(), rho.float()).double()
    assert float(G.dist(got, ref).max()) < 1e-2
    via_maps = G.expmap(x.float(), rho.float()[:, None] * G.logmap(x.float(), y.float())).double()
    assert float(G.dist(via_maps, ref).max()) > 1.0  # why the closed form exists


@SETTINGS
@given(xs=space_vectors(max_norm=20.0), ys=space_vectors(max_norm=20.0), c=CURVATURES)
def test_transport_is_an_isometry_onto_the_target_tangent_space(xs, ys, c):
    x, y = point(xs, c), point(ys, c)
    gen = torch.Generator().manual_seed(0)
    v = G.project_tangent(x, torch.randn(x.shape, generator=gen, dtype=torch.float64), c=c)
    t = G.transport(x, y, v, c=c)
    scale = 1.0 + float(G.inner(v, v)) + float(x[0] * y[0])
    assert abs(float(G.inner(y, t))) / scale < 1e-8
    assert abs(float(G.inner(t, t) - G.inner(v, v))) / scale < 1e-8
    # transporting Log_x(y) to y gives -Log_y(x)
    u = G.logmap(x, y, c=c)
    assert float((G.transport(x, y, u, c=c) + G.logmap(y, x, c=c)).abs().max()) / scale < 1e-6


# ---------------------------------------------------------------------------------------------- cones
@SETTINGS
@given(
    xs=space_vectors(min_norm=1e-2, max_norm=100.0), ys=space_vectors(max_norm=100.0), c=CURVATURES
)
def test_closed_form_angle_equals_logmap_angle(xs, ys, c):
    x, y = point(xs, c), point(ys, c)
    if float(G.dist(x, y, c=c)) < 1e-3:
        return
    closed = float(G.exterior_angle(x, y, c=c))
    via_log = float(G.exterior_angle_logmap(x, y, c=c))
    assert 0.0 <= closed <= math.pi
    assert closed == pytest.approx(via_log, abs=1e-5)


def test_exterior_angle_extremes_and_half_aperture():
    x = G.expmap0(torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    outward = G.expmap0(torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64))
    inward = G.expmap0(torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64))
    assert float(G.exterior_angle(x, outward)) == pytest.approx(0.0, abs=1e-5)
    assert float(G.exterior_angle(x, inward)) == pytest.approx(math.pi, abs=1e-5)
    # omega = asin(2K / |x_s|); clamped to ~pi/2 near the apex; wider K gives a wider cone
    assert float(G.half_aperture(x, K=0.1)) == pytest.approx(math.asin(0.2 / math.sinh(1.0)), rel=1e-9)
    near_apex = G.expmap0(torch.tensor([1e-3, 0.0, 0.0], dtype=torch.float64))
    assert float(G.half_aperture(near_apex)) == pytest.approx(math.pi / 2, abs=1e-5)
    assert float(G.half_aperture(x, K=0.2)) > float(G.half_aperture(x, K=0.1))


def test_exterior_angle_stays_finite_for_points_50_apart_in_float32():
    apex = G.expmap0(torch.tensor([[30.0, 0.0, 0.0]]))
    far = G.expmap0(torch.tensor([[0.0, -30.0, 0.0]]))
    phi = G.exterior_angle(apex, far)
    assert torch.isfinite(phi).all() and 0.0 <= float(phi) <= math.pi
    ref = G.exterior_angle(apex.double(), far.double())
    assert float(phi) == pytest.approx(float(ref), abs=2e-3)  # acos is kept 1e-6 inside [-1, 1]


def test_entailment_loss_is_zero_inside_and_positive_outside():
    parent = G.expmap0(torch.tensor([[1.0, 0.0]], dtype=torch.float64))
    inside = G.expmap0(torch.tensor([[2.0, 0.01]], dtype=torch.float64))
    outside = G.expmap0(torch.tensor([[0.0, 2.0]], dtype=torch.float64))
    assert float(G.entailment_loss(parent, inside)) == 0.0
    expected = float(G.exterior_angle(parent, outside) - G.half_aperture(parent))
    assert float(G.entailment_loss(parent, outside)) == pytest.approx(expected)
    assert expected > 0.5


# ---------------------------------------------------------------------------------------------- centroid
def sq_lorentz(x: torch.Tensor, mu: torch.Tensor, c: float) -> torch.Tensor:
    return G.sq_chord(x, mu.expand_as(x), c=c)


@SETTINGS
@given(seed=st.integers(0, 10_000), n=st.integers(2, 12), c=CURVATURES, spread=st.floats(0.1, 3.0))
def test_centroid_minimises_weighted_squared_lorentz_distance(seed, n, c, spread):
    gen = torch.Generator().manual_seed(seed)
    x = G.expmap0(torch.randn(n, 5, generator=gen, dtype=torch.float64) * spread, c=c)
    w = torch.rand(n, generator=gen, dtype=torch.float64) + 0.05
    mu = G.lorentz_centroid(x, w, c=c)
    cost = float((w * sq_lorentz(x, mu, c)).sum())
    for i in range(n):
        assert cost <= float((w * sq_lorentz(x, x[i], c)).sum()) + 1e-9
    for _ in range(10):
        eps = torch.randn(5, generator=gen, dtype=torch.float64) * 0.05
        pert = G.expmap(mu, G.project_tangent(mu, torch.cat([torch.zeros(1, dtype=torch.float64), eps]), c=c), c=c)
        assert cost <= float((w * sq_lorentz(x, pert, c)).sum()) + 1e-9


def test_centroid_of_identical_far_points_is_that_point_in_float32():
    x = G.expmap0(torch.full((1, 8), 2.0)).expand(5, 9)
    mu = G.lorentz_centroid(x)
    assert torch.allclose(mu, x[0], rtol=1e-5)


def test_kmeans_separates_clusters_and_is_seeded():
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(40, 4, generator=gen) * 0.1 + torch.tensor([2.0, 0, 0, 0])
    b = torch.randn(60, 4, generator=gen) * 0.1 + torch.tensor([0, 2.0, 0, 0])
    x = G.expmap0(torch.cat([a, b]))
    labels, cents = G.lorentz_kmeans(x, 2, seed=3)
    assert labels.shape == (100,) and cents.shape == (2, 5)
    assert len(set(labels[:40].tolist())) == 1 and len(set(labels[40:].tolist())) == 1
    assert labels[0] != labels[-1]
    labels2, cents2 = G.lorentz_kmeans(x, 2, seed=3)
    assert torch.equal(labels, labels2) and torch.allclose(cents, cents2)
    assert float(manifold_residual(cents, 1.0).max()) < 1e-5


def test_kmeans_never_leaves_a_cluster_empty():
    x = G.expmap0(torch.cat([torch.zeros(8, 3), torch.ones(2, 3)]))  # many duplicates
    labels, _ = G.lorentz_kmeans(x, 4, seed=0)
    assert set(labels.tolist()) == {0, 1, 2, 3}


# ---------------------------------------------------------------------------------------------- geoopt
geoopt = pytest.importorskip("geoopt")


@pytest.mark.parametrize("c", [0.5, 1.0, 2.0])
def test_matches_geoopt_in_float64(c):
    gen = torch.Generator().manual_seed(1)
    man = geoopt.Lorentz(k=torch.tensor(1.0 / c, dtype=torch.float64))  # geoopt's k: <x, x>_L = -k
    x = G.expmap0(torch.randn(32, 7, generator=gen, dtype=torch.float64), c=c)
    y = G.expmap0(torch.randn(32, 7, generator=gen, dtype=torch.float64), c=c)
    v = G.project_tangent(x, 0.3 * torch.randn(32, 8, generator=gen, dtype=torch.float64), c=c)

    def close(a, b):
        assert float(((a - b).abs() / (1 + b.abs())).max()) < 1e-5

    close(G.dist(x, y, c=c), man.dist(x, y))
    close(G.expmap(x, v, c=c), man.expmap(x, v))
    close(G.logmap(x, y, c=c), man.logmap(x, y))
    close(G.transport(x, y, v, c=c), man.transp(x, y, v))
    close(G.expmap0(G.logmap0(x, c=c), c=c), man.expmap0(man.logmap0(x)))
    close(torch.cat([torch.zeros(32, 1, dtype=torch.float64), G.logmap0(x, c=c)], -1), man.logmap0(x))


# ---------------------------------------------------------------------------------------------- gradients
EDGE_SPACE = [torch.zeros(6), torch.full((6,), 1e-7), torch.full((6,), 1e3 / math.sqrt(6)), torch.randn(6)]


@pytest.mark.parametrize("i", range(len(EDGE_SPACE)))
@pytest.mark.parametrize("j", range(len(EDGE_SPACE)))
def test_gradients_are_finite_in_float32_at_edge_cases(i, j):
    for fn in (
        lambda x, y, xs: G.dist(x, y),
        lambda x, y, xs: G.logmap0(x).sum(),
        lambda x, y, xs: G.exterior_angle(x, y),
        lambda x, y, xs: G.half_aperture(x),
        lambda x, y, xs: G.entailment_loss(x[None], y[None]),
        lambda x, y, xs: G.pairwise_dist(x[None], y[None]).sum(),
        lambda x, y, xs: G.expmap0(xs).sum(),
    ):
        xs = EDGE_SPACE[i].clone().requires_grad_(True)
        ys = EDGE_SPACE[j].clone().requires_grad_(True)  # i == j: identical points
        x, y = point(xs, 1.0), point(ys, 1.0)
        gx, gy = torch.autograd.grad(fn(x, y, xs), (xs, ys), allow_unused=True)
        for g in (gx, gy):
            assert g is None or torch.isfinite(g).all()


def test_bf16_autocast_runs_geometry_in_float32():
    v = torch.randn(4, 16)
    ref = G.expmap0(v)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = G.expmap0(v.bfloat16())
        d = G.pairwise_dist(ref, ref)
    assert out.dtype == torch.float32 and d.dtype == torch.float32
    assert torch.allclose(out, G.expmap0(v.bfloat16().float()), rtol=1e-6)
    # bf16 matmuls would leave self-distances of ~1 here; float32 leaves ~1e-2 (cancellation floor)
    assert float(d.diagonal().abs().max()) < 0.05


# ---------------------------------------------------------------------------------------------- errors
def test_invalid_input_raises_value_error_naming_the_problem():
    x = G.expmap0(torch.randn(3, 4))
    with pytest.raises(ValueError, match="same last dimension"):
        G.dist(x, G.expmap0(torch.randn(3, 5)))
    with pytest.raises(ValueError, match="NaN or Inf"):
        G.dist(x, torch.full_like(x, float("nan")))
    with pytest.raises(ValueError, match="NaN or Inf"):
        G.logmap0(torch.tensor([[float("inf"), 1.0]]))
    with pytest.raises(ValueError, match="curvature"):
        G.expmap0(torch.randn(3), c=0.0)
    with pytest.raises(ValueError, match="curvature"):
        G.dist(x, x, c=-1.0)
    with pytest.raises(ValueError, match="last dimension of at least 2"):
        G.logmap0(torch.randn(3, 1))
    with pytest.raises(ValueError, match="k must be"):
        G.lorentz_kmeans(x, 5)
    with pytest.raises(ValueError, match="non-negative"):
        G.lorentz_centroid(x, torch.tensor([1.0, -1.0, 1.0]))
