"""Image backbone, FPN, backbone+FPN composite and local checkpoint loading (tiny shapes, CPU)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from hybridocc.compat import import_timm
from hybridocc.model.backbone import (
    FPN,
    BackboneFPN,
    CheckpointError,
    ImageBackbone,
    load_pretrained,
)


def _resnet18_fpn(num_outs: int = 4, **kwargs) -> BackboneFPN:
    bb = ImageBackbone("resnet18", (2, 3, 4), **kwargs)
    return BackboneFPN(bb, FPN(bb.channels, bb.strides, out_channels=32, num_outs=num_outs))


def _randomise_bn_stats(module: nn.Module) -> None:
    """Fresh BN buffers are 0/1 everywhere; make them distinct so equality checks mean something."""
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)


# ----------------------------------------------------------------------------- feature_info
@pytest.mark.parametrize(
    "name, out_indices, channels, strides",
    [
        ("resnet18", (1, 2, 3, 4), [64, 128, 256, 512], [4, 8, 16, 32]),
        ("resnet50", (2, 3, 4), [512, 1024, 2048], [8, 16, 32]),
        ("resnet101", (2, 3, 4), [512, 1024, 2048], [8, 16, 32]),
        # EfficientNet-B7 stage widths 32, 48, 80, 160, 224, 384, 640; feature indices 2, 3, 4 = blocks 2, 4, 6
        ("efficientnet_b7", (2, 3, 4), [80, 224, 640], [8, 16, 32]),
    ],
)
def test_channels_and_strides(name, out_indices, channels, strides):
    bb = ImageBackbone(name, out_indices)
    assert bb.channels == channels
    assert bb.strides == strides
    if name in ("resnet18", "efficientnet_b7"):
        bb.eval()
        with torch.no_grad():
            feats = bb(torch.randn(1, 3, 64, 96))
        assert [tuple(f.shape) for f in feats] == [(1, c, 64 // s, 96 // s) for c, s in zip(channels, strides)]


def test_unknown_model_and_bad_input():
    with pytest.raises(ValueError, match="not_a_model"):
        ImageBackbone("not_a_model", (2, 3, 4))
    bb = ImageBackbone("resnet18", (4,))
    with pytest.raises(ValueError, match=r"\(B\*N, 3, H, W\)"):
        bb(torch.randn(2, 1, 3, 32, 32))


# ----------------------------------------------------------------------------- FPN
def test_backbone_fpn_shapes_coarse_to_fine():
    torch.manual_seed(0)
    model = _resnet18_fpn(num_outs=4).eval()
    with torch.no_grad():
        outs = model(torch.randn(2, 3, 3, 96, 160))
    # 96x160 -> s8 12x20, s16 6x10, s32 3x5, extra s64 ceil(3/2) x ceil(5/2) = 2x3
    assert [tuple(o.shape) for o in outs] == [
        (2, 3, 32, 2, 3),
        (2, 3, 32, 3, 5),
        (2, 3, 32, 6, 10),
        (2, 3, 32, 12, 20),
    ]
    assert model.out_strides == [64, 32, 16, 8]
    assert model.out_channels == 32


def test_backbone_fpn_keeps_cameras_apart():
    torch.manual_seed(0)
    model = _resnet18_fpn().eval()
    images = torch.randn(2, 2, 3, 64, 96)
    with torch.no_grad():
        outs = model(images)
        single = model(images[1:2, 0:1])
    for o, s in zip(outs, single):
        torch.testing.assert_close(o[1, 0], s[0, 0], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="B, N, 3, H, W"):
        model(images[0])


def test_backbone_fpn_rejects_mismatched_fpn():
    bb = ImageBackbone("resnet18", (2, 3, 4))
    with pytest.raises(ValueError, match="channels"):
        BackboneFPN(bb, FPN([64, 128, 256], [4, 8, 16]))


def _nearest_resize_reference(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Nearest neighbour with PyTorch's legacy rule: source index = floor(dst * in / out)."""
    h_in, w_in = x.shape[-2:]
    rows = [min(math.floor(i * h_in / size[0]), h_in - 1) for i in range(size[0])]
    cols = [min(math.floor(j * w_in / size[1]), w_in - 1) for j in range(size[1])]
    return x[:, :, rows][:, :, :, cols]


def _fpn_reference(fpn: FPN, feats: list[torch.Tensor]) -> list[torch.Tensor]:
    """Slow FPN written out level by level; returns COARSEST FIRST."""
    n = len(feats)
    lat = [F.conv2d(f, fpn.lateral_convs[i].weight, fpn.lateral_convs[i].bias) for i, f in enumerate(feats)]
    merged = [None] * n
    merged[n - 1] = lat[n - 1]
    for i in range(n - 2, -1, -1):
        merged[i] = lat[i] + _nearest_resize_reference(merged[i + 1], tuple(lat[i].shape[-2:]))
    outs = [F.conv2d(m, fpn.output_convs[i].weight, fpn.output_convs[i].bias, padding=1) for i, m in enumerate(merged)]
    for k, conv in enumerate(fpn.extra_convs):
        src = outs[-1] if k == 0 else torch.relu(outs[-1])  # mmdet: no ReLU before the first extra conv
        outs.append(F.conv2d(src, conv.weight, conv.bias, stride=2, padding=1))
    return outs[::-1]


def test_fpn_matches_reference_on_odd_sizes():
    torch.manual_seed(0)
    fpn = FPN([4, 6, 8], [8, 16, 32], out_channels=5, num_outs=5)
    feats = [torch.randn(2, 4, 13, 7), torch.randn(2, 6, 7, 4), torch.randn(2, 8, 4, 2)]
    outs = fpn(feats)
    ref = _fpn_reference(fpn, feats)
    assert [tuple(o.shape[-2:]) for o in outs] == [(1, 1), (2, 1), (4, 2), (7, 4), (13, 7)]
    assert fpn.out_strides == [128, 64, 32, 16, 8]
    for o, r in zip(outs, ref):
        torch.testing.assert_close(o, r, rtol=1e-5, atol=1e-5)


def test_fpn_every_parameter_gets_a_gradient():
    torch.manual_seed(0)
    fpn = FPN([4, 6, 8], [8, 16, 32], out_channels=5, num_outs=5)
    feats = [torch.randn(1, 4, 16, 24), torch.randn(1, 6, 8, 12), torch.randn(1, 8, 4, 6)]
    sum(o.square().mean() for o in fpn(feats)).backward()
    for name, p in fpn.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_fpn_init_and_validation():
    torch.manual_seed(0)
    fpn = FPN([64, 128], [8, 16], out_channels=32, num_outs=2)
    for conv in list(fpn.lateral_convs) + list(fpn.output_convs):
        fan_in = conv.weight[0].numel()
        fan_out = conv.weight.shape[0] * conv.weight[0, 0].numel()
        bound = math.sqrt(6.0 / (fan_in + fan_out))  # Xavier-uniform
        assert conv.weight.abs().max() <= bound and conv.weight.abs().max() > 0.8 * bound
        assert torch.count_nonzero(conv.bias) == 0
    with pytest.raises(ValueError, match="num_outs"):
        FPN([64, 128], [8, 16], num_outs=1)
    with pytest.raises(ValueError, match="increase"):
        FPN([64, 128], [16, 8])
    with pytest.raises(ValueError, match="input 1"):
        fpn([torch.randn(1, 64, 8, 8), torch.randn(1, 64, 4, 4)])


# ----------------------------------------------------------------------------- freezing
def test_frozen_stages_do_not_change_while_others_do():
    torch.manual_seed(0)
    bb = ImageBackbone("resnet18", (1, 2, 3, 4), frozen_stages=1)
    assert bb.frozen_module_names == ["conv1", "bn1", "layer1"]
    frozen = {n: p for n, p in bb.body.named_parameters() if n.split(".")[0] in ("conv1", "bn1", "layer1")}
    live = {n: p for n, p in bb.body.named_parameters() if n not in frozen}
    assert frozen and all(not p.requires_grad for p in frozen.values())
    assert all(p.requires_grad for p in live.values())
    bn_stem_before = bb.body.bn1.running_mean.clone()
    before = {n: p.detach().clone() for n, p in bb.body.named_parameters()}
    opt = torch.optim.SGD(bb.parameters(), lr=0.1)
    bb.train()
    assert not bb.body.layer1.training and not bb.body.bn1.training and bb.body.layer2.training
    sum(f.mean() for f in bb(torch.randn(2, 3, 64, 64))).backward()
    opt.step()
    for n in frozen:
        assert torch.equal(bb.body.get_parameter(n), before[n]), n
    changed = [n for n in live if not torch.equal(bb.body.get_parameter(n), before[n])]
    # timm zero-inits each block's last BN weight, so only those and the shortcut path move on step one
    assert {"layer2.0.downsample.0.weight", "layer3.1.bn2.weight", "layer4.1.bn2.weight"} <= set(changed)
    assert torch.equal(bb.body.bn1.running_mean, bn_stem_before)  # frozen BN stays in eval mode


def test_frozen_stage_mapping_efficientnet_and_errors():
    bb = ImageBackbone("efficientnet_b0", (2, 3, 4), frozen_stages=2)
    assert bb.frozen_module_names == ["conv_stem", "bn1", "blocks.0", "blocks.1"]
    assert all(not p.requires_grad for p in bb.body.blocks[1].parameters())
    assert all(p.requires_grad for p in bb.body.blocks[2].parameters())
    assert ImageBackbone("resnet18", (4,), frozen_stages=0).frozen_module_names == ["conv1", "bn1"]
    with pytest.raises(ValueError, match="not supported"):
        ImageBackbone("convnext_atto", (1, 2, 3), frozen_stages=0)
    ImageBackbone("convnext_atto", (1, 2, 3), frozen_stages=-1)  # nothing to map: fine
    with pytest.raises(ValueError, match="exceeds"):
        ImageBackbone("resnet18", (1, 2), frozen_stages=3)  # features_only dropped layer3/layer4


def test_norm_eval_keeps_bn_statistics():
    torch.manual_seed(0)
    x = torch.randn(2, 3, 64, 64) * 3 + 1
    bb = ImageBackbone("resnet18", (2, 3, 4), norm_eval=True).train()
    bns = [m for m in bb.modules() if isinstance(m, nn.BatchNorm2d)]
    stats = [(m.running_mean.clone(), m.running_var.clone()) for m in bns]
    for _ in range(2):
        bb(x)
    assert all(not m.training for m in bns) and bb.training
    assert all(not p.requires_grad for m in bns for p in m.parameters())
    assert bb.body.layer2[0].conv1.weight.requires_grad
    for m, (mean, var) in zip(bns, stats):
        assert torch.equal(m.running_mean, mean) and torch.equal(m.running_var, var)
    control = ImageBackbone("resnet18", (2, 3, 4), norm_eval=False).train()
    control(x)
    assert not torch.equal(control.body.bn1.running_mean, torch.zeros(64))


def test_caffe_style_moves_stride_to_first_conv():
    torch.manual_seed(0)
    bb = ImageBackbone("resnet26", (2, 3, 4), style="caffe").eval()
    block = bb.body.layer2[0]
    assert block.conv1.stride == (2, 2) and block.conv2.stride == (1, 1)
    assert bb.body.layer1[0].conv1.stride == (1, 1)
    x = torch.randn(1, 256, 9, 11)  # odd size: both styles give ceil(9/2) x ceil(11/2)
    with torch.no_grad():
        y = block(x)
        h = F.relu(block.bn1(F.conv2d(x, block.conv1.weight, stride=2)))
        h = F.relu(block.bn2(F.conv2d(h, block.conv2.weight, padding=1)))
        h = block.bn3(F.conv2d(h, block.conv3.weight))
        ref = F.relu(h + block.downsample(x))
    torch.testing.assert_close(y, ref)
    assert tuple(y.shape) == (1, 512, 5, 6)
    with pytest.raises(ValueError, match="ResNet"):
        ImageBackbone("efficientnet_b0", (2,), style="caffe")


# ----------------------------------------------------------------------------- checkpoints
def _to_mmdet_name(key: str) -> str:
    """Our BackboneFPN names -> mmdet detector names, written out by hand (3 FPN inputs)."""
    if key.startswith("backbone.body."):
        return "img_backbone." + key[len("backbone.body."):]
    kind, idx, param = key[len("fpn."):].split(".")
    if kind == "lateral_convs":
        return f"img_neck.lateral_convs.{idx}.conv.{param}"
    offset = 0 if kind == "output_convs" else 3
    return f"img_neck.fpn_convs.{int(idx) + offset}.conv.{param}"


def test_load_mmdet_checkpoint(tmp_path):
    torch.manual_seed(0)
    src = _resnet18_fpn(num_outs=4)
    _randomise_bn_stats(src)
    src_sd = src.state_dict()
    ckpt = {_to_mmdet_name(k): v.clone() for k, v in src_sd.items()}
    assert "img_backbone.layer3.0.conv2.weight" in ckpt and "img_neck.fpn_convs.3.conv.weight" in ckpt
    dcn = ["img_backbone.layer3.0.conv2.conv_offset.weight", "img_backbone.layer3.0.conv2.conv_offset.bias"]
    ckpt[dcn[0]] = torch.randn(27, 256, 3, 3)
    ckpt[dcn[1]] = torch.randn(27)
    ckpt["img_neck.lateral_convs.0.conv.weight"] = torch.randn(512, 128, 1, 1)  # e.g. SurroundOcc's 512-ch neck
    path = tmp_path / "fake_fcos3d.pth"
    torch.save({"meta": {"epoch": 12, "CLASSES": ("car",)}, "state_dict": ckpt}, path)

    torch.manual_seed(1)
    dst = _resnet18_fpn(num_outs=4)
    fresh_lateral = dst.fpn.lateral_convs[0].weight.detach().clone()
    report = load_pretrained(dst, path)
    assert report.key_map == "mmdet"
    assert sorted(report.unexpected) == sorted(dcn)
    assert [(m.key, m.target, m.checkpoint_shape, m.model_shape) for m in report.mismatched] == [
        ("img_neck.lateral_convs.0.conv.weight", "fpn.lateral_convs.0.weight", (512, 128, 1, 1), (32, 128, 1, 1))
    ]
    assert report.missing == []
    assert report.mapped == len(src_sd) - 1
    dst_sd = dst.state_dict()
    for k, v in src_sd.items():
        if k != "fpn.lateral_convs.0.weight":
            assert torch.equal(dst_sd[k], v), k
    assert torch.equal(dst.fpn.lateral_convs[0].weight, fresh_lateral)  # mismatch: not loaded
    assert "2 unexpected" in report.summary() and "1 shape-mismatched" in report.summary()


def test_load_mmdet_backbone_prefix_into_backbone_only(tmp_path):
    torch.manual_seed(0)
    src = ImageBackbone("resnet18", (2, 3, 4))
    _randomise_bn_stats(src)
    ckpt = {"backbone." + k[len("body."):]: v for k, v in src.state_dict().items()}
    ckpt["neck.lateral_convs.0.conv.weight"] = torch.randn(256, 128, 1, 1)
    ckpt["bbox_head.cls.weight"] = torch.randn(10, 256)
    path = tmp_path / "detector.pth"
    torch.save({"model": ckpt}, path)
    dst = ImageBackbone("resnet18", (2, 3, 4), pretrained_path=str(path))
    assert dst.load_report is not None and dst.load_report.key_map == "mmdet"
    assert sorted(dst.load_report.unexpected) == ["bbox_head.cls.weight", "neck.lateral_convs.0.conv.weight"]
    assert dst.load_report.missing == []
    for k, v in src.state_dict().items():
        assert torch.equal(dst.state_dict()[k], v), k


def test_load_timm_checkpoint_and_native_safetensors(tmp_path):
    from safetensors.torch import save_file

    timm = import_timm()
    torch.manual_seed(0)
    full = timm.create_model("resnet18", pretrained=False)  # with its classifier, as timm saves it
    _randomise_bn_stats(full)
    torch.save(full.state_dict(), tmp_path / "resnet18.pth")
    bb = ImageBackbone("resnet18", (2, 3, 4))
    report = load_pretrained(bb, tmp_path / "resnet18.pth")
    assert report.key_map == "timm"
    assert sorted(report.unexpected) == ["fc.bias", "fc.weight"]
    assert report.missing == [] and report.mismatched == []
    assert torch.equal(bb.body.layer3[1].bn2.running_var, full.layer3[1].bn2.running_var)
    assert torch.equal(bb.body.conv1.weight, full.conv1.weight)

    model = _resnet18_fpn()
    _randomise_bn_stats(model)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp_path / "ours.safetensors"))
    fresh = _resnet18_fpn()
    report = load_pretrained(fresh, tmp_path / "ours.safetensors")
    assert report.key_map == "native" and report.unexpected == [] and report.missing == []
    assert report.mapped == len(model.state_dict())
    for k, v in model.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v), k


class _NotATensor:
    pass


def test_checkpoint_errors(tmp_path):
    bb = ImageBackbone("resnet18", (4,))
    missing = tmp_path / "nowhere" / "r101.pth"
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_pretrained(bb, missing)
    torch.save({"state_dict": {"conv1.weight": torch.zeros(1)}, "meta": _NotATensor()}, tmp_path / "pickled.pth")
    with pytest.raises(CheckpointError, match="weights_only"):
        load_pretrained(bb, tmp_path / "pickled.pth")
    torch.save({"conv1.weight": torch.zeros(1), "step": 3}, tmp_path / "mixed.pth")
    with pytest.raises(CheckpointError, match="step"):
        load_pretrained(bb, tmp_path / "mixed.pth")
    with pytest.raises(ValueError, match="key_map"):
        load_pretrained(bb, tmp_path / "mixed.pth", key_map="detectron")
    torch.save({"something.else": torch.zeros(3)}, tmp_path / "unrelated.pth")
    with pytest.raises(ValueError, match="no tensor matched"):
        ImageBackbone("resnet18", (4,), pretrained_path=str(tmp_path / "unrelated.pth"))
