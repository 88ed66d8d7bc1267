"""PointNet++ building blocks, the encoder's invariants, and checkpoints."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from dexknot.core.errors import CheckpointError
from dexknot.correspondence.pointnet2 import (PointNet2Config, PointNet2Encoder, ball_query, farthest_point_sample,
    knn, load_encoder, load_encoder_weights, normalize_clouds, read_checkpoint, save_encoder, square_distance,
    three_nn_interpolate)

TINY = PointNet2Config(feature_dim=16, sa_npoints=(64, 16), sa_radii=(0.2, 0.4), sa_nsamples=(16, 16),
                       sa_mlps=((16, 16), (32, 32)), fp_mlps=((32,), (32,)), head_hidden=32)


def tiny_encoder(config: PointNet2Config = TINY, seed: int = 0) -> PointNet2Encoder:
    torch.manual_seed(seed)
    return PointNet2Encoder(config).eval()


@pytest.mark.parametrize("backend", ["torch", "library"])
def test_fps_is_farthest_first_and_spreads(backend):
    xyz = torch.rand(3, 300, 3, generator=torch.Generator().manual_seed(0))
    idx = farthest_point_sample(xyz, 40, backend=backend)
    assert idx.shape == (3, 40) and idx.dtype == torch.int64
    for b in range(3):
        assert len(set(idx[b].tolist())) == 40
        start = (xyz[b] - xyz[b].mean(0)).norm(dim=1).argmax()
        assert idx[b, 0] == start
        # Each new sample is the farthest from the ones before: its distance to them is
        # the maximum over the cloud, and these distances never increase.
        gaps = []
        for s in range(1, 40):
            to_chosen = torch.cdist(xyz[b], xyz[b, idx[b, :s]]).min(dim=1).values
            assert torch.isclose(to_chosen[idx[b, s]], to_chosen.max())
            gaps.append(float(to_chosen.max()))
        assert all(a >= c - 1e-6 for a, c in zip(gaps, gaps[1:]))


def test_fps_backends_agree_and_bad_count_fails():
    xyz = torch.rand(2, 500, 3, generator=torch.Generator().manual_seed(1))
    assert torch.equal(farthest_point_sample(xyz, 100, "torch"), farthest_point_sample(xyz, 100, "library"))
    with pytest.raises(ValueError, match="n_samples"):
        farthest_point_sample(xyz, 501)


def test_knn_backends_agree():
    gen = torch.Generator().manual_seed(11)
    points, queries = torch.rand(2, 300, 3, generator=gen), torch.rand(2, 40, 3, generator=gen)
    dist_t, idx_t = knn(points, queries, 5, backend="torch")
    dist_l, idx_l = knn(points, queries, 5, backend="library")
    assert torch.equal(idx_t, idx_l)
    torch.testing.assert_close(dist_t, torch.cdist(queries, points).topk(5, largest=False).values ** 2)
    with pytest.raises(ValueError, match="backend"):
        knn(points, queries, 5, backend="faiss")


def test_encoder_backends_give_the_same_features():
    xyz = torch.rand(2, 300, 3, generator=torch.Generator().manual_seed(12))
    enc = tiny_encoder()
    with torch.no_grad():
        library = enc(xyz)
        enc.backend = "torch"
        torch.testing.assert_close(enc(xyz), library)


@pytest.mark.parametrize("backend", ["torch", "library"])
def test_ball_query_takes_nearest_within_radius(backend):
    gen = torch.Generator().manual_seed(2)
    xyz = torch.rand(2, 200, 3, generator=gen)
    centres = xyz[:, :10]
    radius, k = 0.25, 8
    idx = ball_query(xyz, centres, radius, k, backend)
    assert idx.shape == (2, 10, k)
    dist = torch.cdist(centres, xyz)
    for b in range(2):
        for s in range(10):
            inside = torch.nonzero(dist[b, s] <= radius).flatten()
            nearest = inside[dist[b, s, inside].argsort()][:k]
            expected = torch.cat([nearest, nearest[:1].repeat(k - len(nearest))])
            assert torch.equal(idx[b, s], expected)


def test_ball_query_pads_sparse_balls_with_the_nearest_point():
    xyz = torch.tensor([[[0.0, 0, 0], [0.05, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]])
    idx = ball_query(xyz, xyz[:, :1], radius=0.1, n_neighbors=6)
    assert idx.tolist() == [[[0, 1, 0, 0, 0, 0]]]


def test_three_nn_interpolation_reproduces_coarse_points_and_constants():
    gen = torch.Generator().manual_seed(3)
    fine = torch.rand(2, 100, 3, generator=gen)
    coarse = fine[:, :20]
    feats = torch.randn(2, 20, 5, generator=gen)
    out = three_nn_interpolate(fine, coarse, feats)
    assert out.shape == (2, 100, 5)
    torch.testing.assert_close(out[:, :20], feats, atol=1e-4, rtol=1e-4)
    const = three_nn_interpolate(fine, coarse, torch.ones(2, 20, 5))
    torch.testing.assert_close(const, torch.ones(2, 100, 5))
    single = three_nn_interpolate(fine, coarse[:, :1], feats[:, :1])
    torch.testing.assert_close(single, feats[:, :1].expand(-1, 100, -1))


def test_square_distance_matches_cdist():
    gen = torch.Generator().manual_seed(4)
    a, b = torch.rand(2, 7, 3, generator=gen), torch.rand(2, 9, 3, generator=gen)
    torch.testing.assert_close(square_distance(a, b), torch.cdist(a, b) ** 2, atol=1e-5, rtol=1e-5)


def test_normalize_clouds_centres_and_scales():
    xyz = torch.rand(2, 50, 3) * torch.tensor([3.0, 1.0, 0.5]) + 7.0
    out, centre, scale = normalize_clouds(xyz, target_radius=0.5)
    torch.testing.assert_close(out.mean(dim=1), torch.zeros(2, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(out.norm(dim=-1).amax(dim=1), torch.full((2,), 0.5))
    torch.testing.assert_close((xyz - centre[:, None]) * scale[:, None, None], out)


def test_encoder_shapes_unit_norm_and_gradients():
    enc = tiny_encoder().train()
    xyz = torch.rand(2, 256, 3)
    feats = enc(xyz)
    assert feats.shape == (2, 256, 16)
    torch.testing.assert_close(feats.norm(dim=-1), torch.ones(2, 256))
    feats[:, :5].sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in enc.parameters())


def test_encoder_is_permutation_equivariant():
    enc = tiny_encoder()
    xyz = torch.rand(1, 300, 3, generator=torch.Generator().manual_seed(5))
    perm = torch.randperm(300, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        out, out_perm = enc(xyz), enc(xyz[:, perm])
    torch.testing.assert_close(out_perm, out[:, perm], atol=1e-5, rtol=1e-4)


def test_encoder_is_invariant_to_translation_and_scale_and_batch_independent():
    enc = tiny_encoder()
    gen = torch.Generator().manual_seed(7)
    xyz = torch.rand(2, 200, 3, generator=gen)
    with torch.no_grad():
        out = enc(xyz)
        moved = enc(xyz * 0.37 + torch.tensor([1.0, -2.0, 0.5]))
        alone = enc(xyz[1:])
    torch.testing.assert_close(moved, out, atol=1e-4, rtol=1e-3)
    torch.testing.assert_close(alone, out[1:], atol=1e-5, rtol=1e-4)


def test_encoder_colour_input():
    enc = tiny_encoder(dataclasses.replace(TINY, use_color=True))
    xyz, rgb = torch.rand(1, 128, 3), torch.rand(1, 128, 3)
    with torch.no_grad():
        a, b = enc(xyz, rgb), enc(xyz, 1.0 - rgb)
    assert a.shape == (1, 128, 16) and not torch.allclose(a, b)
    with pytest.raises(ValueError, match="use_color"):
        enc(xyz)
    with pytest.raises(ValueError, match="use_color"):
        tiny_encoder()(xyz, rgb)


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError, match="sa_radii"):
        PointNet2Config(sa_npoints=(64, 16), sa_radii=(0.2,), sa_nsamples=(8, 8), sa_mlps=((8,), (8,)),
                        fp_mlps=((8,), (8,)))
    with pytest.raises(ValueError, match="norm"):
        dataclasses.replace(TINY, norm="group")
    assert PointNet2Config.from_dict(json.loads(json.dumps(TINY.to_dict()))) == TINY
    with pytest.raises(ValueError, match="unknown PointNet2Config fields"):
        PointNet2Config.from_dict({**TINY.to_dict(), "dropout": 0.1}, source="params.yaml")


def test_default_config_is_the_paper_size():
    enc = tiny_encoder(PointNet2Config())
    with torch.no_grad():
        feats = enc(torch.rand(1, 1024, 3))
    assert feats.shape == (1, 1024, 512)


def test_checkpoint_round_trip(tmp_path):
    enc = tiny_encoder(seed=3)
    path = save_encoder(tmp_path / "encoder.safetensors", enc, metadata={"epochs": 2})
    config, tensors, metadata = read_checkpoint(path)
    assert config == TINY and metadata == {"epochs": 2} and set(tensors) == set(enc.state_dict())
    # Equal content gives equal bytes (DVC compares outputs by hash).
    again = save_encoder(tmp_path / "again.safetensors", enc, metadata={"epochs": 2})
    assert again.read_bytes() == path.read_bytes()
    loaded = load_encoder(path, expected_config=TINY)
    xyz = torch.rand(1, 200, 3)
    with torch.no_grad():
        torch.testing.assert_close(loaded(xyz), enc(xyz))
    other = tiny_encoder(seed=9)
    load_encoder_weights(other, path)
    with torch.no_grad():
        torch.testing.assert_close(other(xyz), enc(xyz))


def test_checkpoint_of_another_architecture_names_the_mismatch(tmp_path):
    path = save_encoder(tmp_path / "encoder.safetensors", tiny_encoder())
    with pytest.raises(CheckpointError, match=r"feature_dim: checkpoint has 16, expected 32"):
        load_encoder(path, expected_config=dataclasses.replace(TINY, feature_dim=32))
    three_levels = dataclasses.replace(TINY, sa_npoints=(64, 16, 4), sa_radii=(0.2, 0.4, 0.8), sa_nsamples=(8, 8, 8),
                                       sa_mlps=((16,), (32,), (32,)), fp_mlps=((32,), (32,), (32,)))
    with pytest.raises(CheckpointError, match=r"architecture mismatch: sa_npoints.*sa_nsamples"):
        load_encoder_weights(PointNet2Encoder(three_levels), path)


def test_checkpoint_with_wrong_tensors_or_garbage_fails_naming_them(tmp_path):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    path = save_encoder(tmp_path / "encoder.safetensors", tiny_encoder())
    with safe_open(path, "pt") as handle:
        header = handle.metadata()
    tensors = load_file(path)
    name = "head.1.weight"
    tensors[name] = torch.zeros(3, 3)
    bad = tmp_path / "bad.safetensors"
    save_file(tensors, bad, metadata=header)
    with pytest.raises(CheckpointError, match=r"bad.safetensors: weights do not fit.*head\.1\.weight"):
        load_encoder(bad)
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="garbage.safetensors"):
        load_encoder(garbage)
    plain = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(1)}, plain)
    with pytest.raises(CheckpointError, match="'format'"):
        load_encoder(plain)
