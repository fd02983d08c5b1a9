"""import-weights: released state_dicts in the public key layouts, made here without the engine."""

from __future__ import annotations

import json
import pickle

import pytest
import torch

from lifelongpr.cli import main
from lifelongpr.errors import CheckpointError
from lifelongpr.models.public_weights import import_public_weights, map_public_state, read_public_state
from lifelongpr.models.registry import create_model


def _minkloc_public_state(seed=0):
    """MinkLoc3D v1 (MinkFPN_GeM, planes 32-64-64) as MinkowskiEngine's modules name and shape it."""
    g = torch.Generator().manual_seed(seed)
    state = {}

    def conv(name, k, cin, cout):
        state[f"{name}.kernel"] = torch.randn(k ** 3, cin, cout, generator=g) * 0.1

    def bn(name, c):
        state[f"{name}.bn.weight"] = 1 + 0.1 * torch.randn(c, generator=g)
        state[f"{name}.bn.bias"] = 0.1 * torch.randn(c, generator=g)
        state[f"{name}.bn.running_mean"] = 0.1 * torch.randn(c, generator=g)
        state[f"{name}.bn.running_var"] = 1 + torch.rand(c, generator=g)
        state[f"{name}.bn.num_batches_tracked"] = torch.tensor(7)

    conv("backbone.conv0", 5, 1, 32)
    bn("backbone.bn0", 32)
    inplanes = 32
    for i, planes in enumerate((32, 64, 64)):
        conv(f"backbone.convs.{i}", 2, inplanes, inplanes)
        bn(f"backbone.bn.{i}", inplanes)
        block = f"backbone.blocks.{i}.0"
        conv(f"{block}.conv1", 3, inplanes, planes)
        bn(f"{block}.norm1", planes)
        conv(f"{block}.conv2", 3, planes, planes)
        bn(f"{block}.norm2", planes)
        if inplanes != planes:
            conv(f"{block}.downsample.0", 1, inplanes, planes)
            bn(f"{block}.downsample.1", planes)
        inplanes = planes
    conv("backbone.conv1x1.0", 1, 64, 256)
    conv("backbone.tconvs.0", 2, 256, 256)
    conv("backbone.conv1x1.1", 1, 64, 256)
    state["pooling.p"] = torch.tensor([3.2])
    return state


def test_minkowski_layout_maps_kernels_in_the_engines_offset_order():
    public = _minkloc_public_state()
    model = create_model("minkloc3d")
    mapped = map_public_state(public, "minkloc3d", model)
    assert set(mapped) == set(model.state_dict())
    # the engine enumerates offsets x fastest: kernel 5, offset (dx, dy, dz) = (+2, 0, -1)
    dx, dy, dz = 2, 0, -1
    engine_row = (dx + 2) + 5 * (dy + 2) + 25 * (dz + 2)
    from lifelongpr.models.sparse import kernel_offsets

    ours = kernel_offsets(5).tolist().index([dx, dy, dz])
    assert torch.equal(mapped["backbone.conv0.weight"][ours], public["backbone.conv0.kernel"][engine_row])
    assert engine_row != ours  # the orders really differ
    assert torch.equal(mapped["backbone.bn.1.running_var"], public["backbone.bn.1.bn.running_var"])
    assert torch.equal(mapped["backbone.blocks.1.0.downsample.1.weight"],
                       public["backbone.blocks.1.0.downsample.1.bn.weight"])
    assert float(mapped["pooling.p"]) == pytest.approx(3.2)


def test_engine_kernel_layout_against_dense_conv3d():
    """A kernel written in the engine's convention (offset index x + k y + k^2 z) gives, after the
    import, the convolution that dense conv3d computes with those taps."""
    import torch.nn.functional as F
    from test_sparse import at_sites, random_set, to_dense

    from lifelongpr.models import sparse as sp
    from lifelongpr.models.public_weights import _engine_kernel_to_ours

    cset = random_set()
    g = torch.Generator().manual_seed(1)
    f = torch.randn(len(cset), 2, dtype=torch.float64, generator=g)
    dense = torch.randn(4, 2, 3, 3, 3, dtype=torch.float64, generator=g)  # (out, in, x, y, z)
    engine = torch.stack([dense[:, :, a, b, c].T for c in range(3) for b in range(3) for a in range(3)])
    y = sp.get_backend("torch").conv(sp.SparseTensor(f, cset), _engine_kernel_to_ours(engine), 3)
    expected = at_sites(F.conv3d(to_dense(f, cset, 8), dense, padding=1), cset)
    torch.testing.assert_close(y.feats, expected, atol=1e-9, rtol=1e-9)


def test_import_round_trip_cli_and_create_model(tmp_path, capsys):
    public = {f"module.{k}": v for k, v in _minkloc_public_state().items()}  # saved from DataParallel
    released = tmp_path / "minkloc3d_baseline.pth"
    torch.save(public, released)
    out = tmp_path / "model.pt"
    assert main(["import-weights", "--format", "minkloc3d", str(released), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["backbone"] == "minkloc3d" and out.is_file()

    from lifelongpr.engine.runner import load_trained_model

    model, state = load_trained_model(out)
    assert state["imported"]["format"] == "minkloc3d"
    clouds = torch.rand(2, 4096, 3, generator=torch.Generator().manual_seed(2)) * 2 - 1
    direct = create_model("minkloc3d", weights=released).eval()
    with torch.no_grad():
        torch.testing.assert_close(model(clouds), direct(clouds))
        again = create_model("minkloc3d", weights=out).eval()  # our own model.pt
        torch.testing.assert_close(again(clouds), direct(clouds))
    # refusals: an existing --out, a wrapper of the wrong layout, a TensorFlow checkpoint
    assert main(["import-weights", "--format", "minkloc3d", str(released), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    wrong = tmp_path / "netvlad_head.pth"
    broken = _minkloc_public_state()
    broken.pop("pooling.p")
    broken["pooling.net_vlad.cluster_weights"] = torch.zeros(256, 64)
    torch.save({"epoch": 3, "model_state_dict": broken}, wrong)
    assert main(["import-weights", "--format", "incloud", str(wrong), "--out", str(tmp_path / "x.pt")]) == 2
    err = capsys.readouterr().err
    assert "netvlad_head.pth: not the incloud layout" in err and "pooling.net_vlad" in err
    assert not (tmp_path / "x.pt").exists()
    with pytest.raises(CheckpointError, match="TensorFlow checkpoint"):
        read_public_state(tmp_path / "model.ckpt.index")


def test_pointnetvlad_port_layout(tmp_path):
    ours = create_model("pointnetvlad", seed=3).state_dict()
    public = {}
    for key, value in ours.items():
        if value.dim() == 2 and key.startswith("point_net.") and ".fc" not in key:
            cout, cin = value.shape
            k = 3 if cin == 3 else 1  # Conv2d(1, 64, (1, 3)) on xyz, (1, 1) elsewhere
            value = value.reshape(cout, cin // k, 1, k)
        public[key] = value.clone()
    path = tmp_path / "pointnetvlad.pth"
    torch.save({"epoch": 1, "iter": 10, "state_dict": {f"module.{k}": v for k, v in public.items()}}, path)
    model = import_public_weights(path, "pointnetvlad")
    for key, value in model.state_dict().items():
        assert torch.equal(value, ours[key]), key
    assert public["point_net.conv1.weight"].shape == (64, 1, 1, 3)


def test_unsafe_or_foreign_files_are_refused(tmp_path):
    evil = tmp_path / "evil.pth"
    evil.write_bytes(pickle.dumps(print))  # a pickle of code, not tensors
    with pytest.raises(CheckpointError, match="evil.pth: not a PyTorch weight file"):
        read_public_state(evil)
    with pytest.raises(CheckpointError, match="weight file not found"):
        read_public_state(tmp_path / "none.pth")
