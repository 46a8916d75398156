"""The float32 range the README states ("How far from the origin float32 holds"), measured against float64.

``r = sqrt(c)|v|`` is a point's tangent norm at the origin. If a test here fails after a change to the
geometry, the README's numbers are what changed: update them together.
"""

from __future__ import annotations

import pytest
import torch

from echo_vla import geometry as G

N, DIM = 16, 512
SAFE_R = 4.5  # the README's float32 radius for dist, geodesic and exterior_angle


def _directions(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    e = torch.randn(N, DIM, generator=gen, dtype=torch.float64)
    f = torch.randn(N, DIM, generator=gen, dtype=torch.float64)
    return e / e.norm(dim=-1, keepdim=True), f / f.norm(dim=-1, keepdim=True)


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True)


def _rel_dist_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """Worst relative error of float32 ``dist`` between ``expmap0(a)`` and ``expmap0(b)``."""
    ref = G.dist(G.expmap0(a), G.expmap0(b))
    got = G.dist(G.expmap0(a.float()), G.expmap0(b.float())).double()
    return float(((got - ref).abs() / ref).max())


@pytest.mark.parametrize("r", [0.5, 1.0, 5.0, 10.0, 20.0, 39.9])
def test_expmap0_logmap0_round_trip_holds_up_to_the_cap(r):
    e, _ = _directions(0)
    v = (r * e).float()
    back = G.logmap0(G.expmap0(v)).double()
    assert float(((back - r * e).norm(dim=-1) / r).max()) < 1e-6


def test_expmap0_caps_the_tangent_norm_at_40_in_float32():
    e, _ = _directions(1)
    x = G.expmap0((60.0 * e).float())
    assert torch.isfinite(x).all()
    assert float(G.logmap0(x).norm(dim=-1).min()) == pytest.approx(40.0, rel=1e-5)


@pytest.mark.parametrize("r", [1.0, 5.0, 20.0, 39.9])
def test_points_stay_on_the_hyperboloid_relative_to_x0_squared(r):
    e, _ = _directions(2)
    x = G.expmap0((r * e).float()).double()
    defect = (-x[:, 0] ** 2 + (x[:, 1:] ** 2).sum(-1) + 1.0).abs()
    assert float((defect / x[:, 0] ** 2).max()) < 1e-6


@pytest.mark.parametrize("R", [1.0, 3.0, SAFE_R])
def test_dist_is_within_1e_3_for_every_pair_inside_the_safe_radius(R):
    e, f = _directions(3)
    for r_in in (R - 1e-3, R - 0.1, R - 1.0, R / 2, 0.0):
        for d in (e, _unit(e + 0.01 * f), f):  # same ray, nearly the same, unrelated
            assert _rel_dist_err(R * e, r_in * d) < 1e-3, (R, r_in)


@pytest.mark.parametrize("r", [10.0, 20.0, 39.9])
def test_dist_at_equal_radius_holds_up_to_the_cap(r):
    e, f = _directions(4)
    assert _rel_dist_err(r * e, r * f) < 1e-6
    assert _rel_dist_err(r * e, r * _unit(e + 0.01 * f)) < 1e-6


def test_dist_on_one_ray_fails_beyond_the_safe_radius():
    """Why the README stops at 4.5: the squared chord ``|x_s - y_s|^2 - (x_0 - y_0)^2`` cancels for a parent
    and child on one ray; ~1e-7 x_0^2 relative (6e-2 at r = 7, wrong at 8)."""
    e, _ = _directions(5)
    assert _rel_dist_err(7.0 * e, 6.9 * e) > 1e-2
    assert _rel_dist_err(8.0 * e, 7.9 * e) > 0.1


@pytest.mark.parametrize("R", [2.0, SAFE_R])
def test_geodesic_keeps_constant_speed_inside_the_safe_radius(R):
    e, f = _directions(6)
    for r_in in (R, R / 2, 0.5):
        x64, y64 = G.expmap0(R * e), G.expmap0(r_in * f)
        x, y = x64.float(), y64.float()
        g = G.geodesic(x, y, 0.25)
        assert float(G.dist(g.double(), G.geodesic(x64, y64, 0.25)).max()) < 1e-5
        assert float((G.dist(x, g) / G.dist(x, y) - 0.25).abs().max()) < 1e-4


def test_exterior_angle_inside_the_safe_radius():
    e, f = _directions(7)
    for r_in in (SAFE_R - 0.1, SAFE_R - 1.0):
        apex = r_in * e
        off = SAFE_R * _unit(e + 0.05 * f)
        ref = G.exterior_angle(G.expmap0(apex), G.expmap0(off))
        got = G.exterior_angle(G.expmap0(apex.float()), G.expmap0(off.float())).double()
        assert float((got - ref).abs().max()) < 1e-4
        # a child exactly on the apex's ray: phi = 0, read through an ill-conditioned acos
        on = G.exterior_angle(G.expmap0(apex.float()), G.expmap0((SAFE_R * e).float()))
        assert float(on.max()) < 5e-2
