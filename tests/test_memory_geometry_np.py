"""The numpy fast paths in echo_vla.memory.lorentz_np agree with echo_vla.geometry."""

import numpy as np
import pytest
import torch

from echo_vla import geometry as G
from echo_vla.geometry import kernels
from echo_vla.memory import lorentz_np as L


def _points(n, dim=17, scale=1.5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return G.expmap0(scale * torch.randn(n, dim - 1, generator=g) / (dim - 1) ** 0.5 * 2)


@pytest.mark.parametrize("c", [1.0, 0.5])
def test_distance_and_inner_agree(c):
    x = _points(64, seed=1)
    x = G.project(x, c=c)
    q = x[3] * 0.0 + G.project(_points(1, seed=2), c=c)[0]
    ref = G.dist(x, q.expand_as(x), c=c).double().numpy()
    np.testing.assert_allclose(L.dist_rows(x.numpy(), q.numpy(), c), ref, rtol=1e-5, atol=1e-5)
    ip = L.minkowski_rows(x.numpy(), q.numpy())
    np.testing.assert_allclose(ip, G.inner(x, q.expand_as(x)).numpy(), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(kernels.np_dist_from_inner(ip, c), ref, rtol=1e-3, atol=2e-3)


def test_time_flip_turns_lorentz_knn_into_mips():
    x = _points(500, seed=3)
    q = _points(1, seed=4)[0]
    by_ip = np.argsort(-(x.numpy() @ L.flip_time(q.numpy())))[:10]
    by_dist = np.argsort(G.dist(x, q.expand_as(x)).numpy())[:10]
    assert by_ip.tolist() == by_dist.tolist()


def test_cone_quantities_agree():
    apex = _points(40, seed=5)
    x = _points(40, seed=6, scale=3.0)
    snorm = np.linalg.norm(apex.numpy()[:, 1:].astype(np.float64), axis=1)
    np.testing.assert_allclose(L.half_aperture_np(snorm, 0.1), G.half_aperture(apex, K=0.1).numpy(), atol=1e-5)
    ip = (apex.numpy().astype(np.float64) * L.flip_time(x.numpy()).astype(np.float64)).sum(1)
    phi = L.exterior_angle_from_inner(ip, apex.numpy()[:, 0].astype(np.float64), snorm,
                                      x.numpy()[:, 0].astype(np.float64))
    np.testing.assert_allclose(phi, G.exterior_angle(apex, x).numpy(), atol=1e-4)


def test_centroid_agrees():
    x = _points(30, seed=7)
    w = torch.rand(30, generator=torch.Generator().manual_seed(0)) + 0.1
    s = (w.double()[:, None] * x.double()).sum(0).numpy()
    np.testing.assert_allclose(L.centroid_from_sum(s), G.lorentz_centroid(x, w).numpy(), rtol=1e-5, atol=1e-5)


def test_two_means_finds_the_same_partition_as_geometry_kmeans():
    a = G.expmap0(torch.tensor([2.0] + [0.0] * 15) + 0.05 * torch.randn(40, 16, generator=torch.Generator().manual_seed(1)))
    b = G.expmap0(torch.tensor([0.0, 2.0] + [0.0] * 14) + 0.05 * torch.randn(25, 16, generator=torch.Generator().manual_seed(2)))
    x = torch.cat([a, b])
    truth = np.array([0] * 40 + [1] * 25)
    lab_np, cent_np = L.two_means_np(x.numpy(), seed=3)
    lab_t, cent_t = G.lorentz_kmeans(x, 2, seed=3)
    for lab in (lab_np, lab_t.numpy()):
        assert (lab == truth).all() or (lab == 1 - truth).all()
    order = [0, 1] if lab_np[0] == lab_t.numpy()[0] else [1, 0]
    np.testing.assert_allclose(cent_np[order], cent_t.numpy(), rtol=1e-4, atol=1e-4)


def test_two_means_settled_labels_are_the_assignment_to_the_returned_centroids():
    from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

    z, _ = synthetic_memories(600, SyntheticConfig(dim=33), seed=4)
    seen = set()
    for seed in range(20):
        for iters in (1, 3, 30):
            lab, cents, settled = L.two_means_np(z, iters=iters, seed=seed, return_settled=True)
            lab2, cents2 = L.two_means_np(z, iters=iters, seed=seed)
            assert np.array_equal(lab, lab2) and np.array_equal(cents, cents2)
            if settled:
                assert np.array_equal(lab.astype(bool), L.nearer_second(z, cents))
            seen.add(settled)
    assert seen == {True, False}


def test_nearer_second_is_the_nearer_centroid():
    """One product with the centroids' difference decides as the two geodesic distances do (exact float64
    distances; rows whose two distances are within 1e-4 of each other are the near-ties either side may
    take), and an exact tie goes to the first centroid."""
    from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

    z, _ = synthetic_memories(3000, SyntheticConfig(dim=65), seed=5)
    rng = np.random.default_rng(0)
    for _ in range(10):
        cents = z[rng.choice(len(z), 2, replace=False)].astype(np.float64)
        got = L.nearer_second(z, cents)
        z64 = z.astype(np.float64)
        d = [np.arccosh(np.maximum(-(z64[:, 1:] @ c[1:] - z64[:, 0] * c[0]), 1.0)) for c in cents]
        clear = np.abs(d[1] - d[0]) > 1e-4
        assert clear.mean() > 0.99 and 0 < got.sum() < len(z)
        assert np.array_equal(got[clear], (d[1] < d[0])[clear])
    same = np.stack([z[0], z[0]])
    assert not L.nearer_second(z, same).any()
    with pytest.raises(ValueError, match="iters"):
        L.two_means_np(z, iters=0)
