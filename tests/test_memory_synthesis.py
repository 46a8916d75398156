"""Geometric memory synthesis (Eq. 6)."""

import pytest
import torch

from echo_vla import geometry as G
from echo_vla.memory import synthesis_rho, synthesize


def _pts(seed, n=3, dim=65):
    g = torch.Generator().manual_seed(seed)
    return G.expmap0(torch.randn(n, dim - 1, generator=g) * 0.2)


def test_endpoints():
    q, zi, zj = _pts(0)
    torch.testing.assert_close(synthesize(q, zi, zj, 1.0, 0.0), zi, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(synthesize(q, zi, zj, 0.0, 1.0), zj, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("si,sj", [(0.7, 0.3), (0.2, 0.6), (0.5, 0.5)])
def test_point_lies_on_the_geodesic_at_rho(si, sj):
    q, zi, zj = _pts(1)
    z = synthesize(q, zi, zj, si, sj)
    rho = sj / (si + sj)
    d_ij = float(G.dist(zi, zj))
    assert float(G.dist(zi, z)) == pytest.approx(rho * d_ij, rel=1e-3, abs=1e-4)
    assert float(G.dist(z, zj)) == pytest.approx((1 - rho) * d_ij, rel=1e-3, abs=1e-4)
    assert float(G.inner(z, z)) == pytest.approx(-1.0, abs=1e-4)  # on the manifold


def test_similarities_default_to_the_query_and_batch():
    q, zi, zj = _pts(2, n=3)
    z = synthesize(q, zi, zj)
    si, sj = G.similarity(q, zi), G.similarity(q, zj)
    torch.testing.assert_close(z, synthesize(q, zi, zj, si, sj))
    qb, zib, zjb = _pts(3, n=4), _pts(4, n=4), _pts(5, n=4)
    out = synthesize(qb, zib, zjb, torch.rand(4), torch.rand(4))
    assert out.shape == (4, 65)


def test_rho_validation():
    assert float(synthesis_rho(0.0, 0.0)) == 0.5
    with pytest.raises(ValueError):
        synthesis_rho(-0.1, 0.5)
