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


def test_stem_choices_change_only_the_stem():
    """stem=plain gives resnet10t torchvision's 7x7/2 stem; the stages, channels and strides are the model's."""
    torch.manual_seed(0)
    own = ImageBackbone("resnet10t", (1, 2, 3))
    plain = ImageBackbone("resnet10t", (1, 2, 3), stem="plain")
    assert isinstance(own.body.conv1, nn.Sequential)  # timm's deep_tiered stem: 3x3 convs 24, 32, 64
    assert [m.out_channels for m in own.body.conv1 if isinstance(m, nn.Conv2d)] == [24, 32, 64]
    assert isinstance(plain.body.conv1, nn.Conv2d)
    assert (plain.body.conv1.kernel_size, plain.body.conv1.stride, plain.body.conv1.out_channels) == ((7, 7), (2, 2), 64)
    assert plain.channels == own.channels == [64, 128, 256] and plain.strides == own.strides == [4, 8, 16]
    stages = lambda bb: {n: p.shape for n, p in bb.body.named_parameters() if n.startswith("layer")}  # noqa: E731
    assert stages(plain) == stages(own)
    x = torch.randn(2, 3, 64, 96)
    assert [f.shape for f in plain(x)] == [f.shape for f in own(x)]
    # resnet18's own stem is the plain one: the same parameter shapes either way
    r18 = {n: p.shape for n, p in ImageBackbone("resnet18", (4,), stem="plain").body.named_parameters()}
    assert r18 == {n: p.shape for n, p in ImageBackbone("resnet18", (4,)).body.named_parameters()}
    assert isinstance(ImageBackbone("resnet18", (1,), stem="deep").body.conv1, nn.Sequential)
    with pytest.raises(ValueError, match="efficientnet_b0.*stem=model"):
        ImageBackbone("efficientnet_b0", (2, 3, 4), stem="plain")
    with pytest.raises(ValueError, match="stem must be one of"):
        ImageBackbone("resnet18", (4,), stem="7x7")
    with pytest.raises(ValueError, match="timm cannot build backbone 'resnet_nope'"):  # a typo, not "not a ResNet"
        ImageBackbone("resnet_nope", (4,), stem="plain")
    with pytest.raises(ValueError, match="pretrained='timm'.*stem=model"):  # refused before timm downloads
        ImageBackbone("resnet10t", (1, 2, 3), pretrained_path="timm", stem="plain")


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


def test_backbone_fpn_inference_in_chunks_equals_one_batch(monkeypatch):
    """eval + no_grad: images go through backbone + FPN in chunks of <= infer_chunk_mpix megapixels (at least
    one image; the last chunk short), same outputs as all at once; with gradients, or in training, one batch."""
    torch.manual_seed(0)
    model = _resnet18_fpn().eval()
    images = torch.randn(2, 3, 3, 64, 96)
    calls = []
    real = model.backbone.forward
    monkeypatch.setattr(model.backbone, "forward", lambda x: calls.append(x.shape[0]) or real(x))
    with torch.no_grad():
        model.infer_chunk_mpix = 0.0
        whole = model(images)
        assert calls == [6]
        for mpix, expect in ((1e-6, [1] * 6), (64 * 96 * 4.5e-6, [4, 2]), (1.0, [6])):
            calls.clear()
            model.infer_chunk_mpix = mpix
            parts = model(images)
            assert calls == expect
            for a, b in zip(whole, parts):
                assert a.shape == b.shape
                torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)
    calls.clear()
    model.infer_chunk_mpix = 1e-6
    model(images)  # autograd on: one batch
    model.train()
    with torch.no_grad():
        model(images)  # training mode (batch-statistics BN): one batch
    assert calls == [6, 6]
    with pytest.raises(ValueError, match="infer_chunk_mpix"):
        BackboneFPN(model.backbone, model.fpn, infer_chunk_mpix=-1)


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
    bb = ImageBackbone("resnet26", (2, 3, 4), style="caffe", fold_bn=False).eval()  # the BNs called alone below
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
    with pytest.raises(CheckpointError, match="tensors-only loader refused it") as refused:
        load_pretrained(bb, tmp_path / "pickled.pth")
    assert "allow_pickle" not in str(refused.value) and "weights_only" not in str(refused.value)
    torch.save({"conv1.weight": torch.zeros(1), "step": 3}, tmp_path / "mixed.pth")
    with pytest.raises(CheckpointError, match="step"):
        load_pretrained(bb, tmp_path / "mixed.pth")
    with pytest.raises(ValueError, match="key_map"):
        load_pretrained(bb, tmp_path / "mixed.pth", key_map="detectron")
    torch.save({"something.else": torch.zeros(3)}, tmp_path / "unrelated.pth")
    with pytest.raises(ValueError, match="no tensor matched"):
        ImageBackbone("resnet18", (4,), pretrained_path=str(tmp_path / "unrelated.pth"))


# ----------------------------------------------------------------------------- DCNv2 (mmcv semantics)
from hybridocc.model.backbone.dcn import (  # noqa: E402
    ModulatedDeformConv2d,
    _torchvision_deform_conv2d,
    deform_conv2d_torch,
    modulated_deform_conv2d,
)


def _bilinear_zero(img: torch.Tensor, y: float, x: float) -> torch.Tensor:
    """img (C, H, W) at continuous (y, x), pixel centres at integers; mmcv's rule: nothing beyond one pixel
    outside the map, and each of the 4 corners contributes only when it lies inside."""
    _, h, w = img.shape
    out = torch.zeros(img.shape[0], dtype=img.dtype)
    if y <= -1 or y >= h or x <= -1 or x >= w:
        return out
    y0, x0 = math.floor(y), math.floor(x)
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= yy < h and 0 <= xx < w:
                out = out + wy * wx * img[:, yy, xx]
    return out


def _naive_modulated_dcn(x, conv_out, weight, stride, pad, dil):
    """Reference written from mmcv's ModulatedDeformConv2dPack.forward + its CUDA im2col, pixel by pixel:
    conv_out (B, 27, Ho, Wo) = [o1 | o2 | m]; offset = cat(o1, o2); kernel location k = i*3 + j reads its row
    offset dy from offset channel 2k and its column offset dx from 2k + 1; mask = sigmoid(m[:, k])."""
    b, _, _, _ = x.shape
    o, _, kh, kw = weight.shape
    k = kh * kw
    offset, mask = conv_out[:, : 2 * k], torch.sigmoid(conv_out[:, 2 * k:])
    ho, wo = conv_out.shape[-2:]
    out = torch.zeros(b, o, ho, wo, dtype=x.dtype)
    for bi in range(b):
        for oy in range(ho):
            for ox in range(wo):
                acc = torch.zeros(o, dtype=x.dtype)
                for i in range(kh):
                    for j in range(kw):
                        kk = i * kw + j
                        y = oy * stride - pad + i * dil + float(offset[bi, 2 * kk, oy, ox])
                        xx = ox * stride - pad + j * dil + float(offset[bi, 2 * kk + 1, oy, ox])
                        v = _bilinear_zero(x[bi], y, xx) * mask[bi, kk, oy, ox]
                        acc = acc + weight[:, :, i, j] @ v
                out[bi, :, oy, ox] = acc
    return out


def test_dcn_zero_init_is_half_the_plain_conv():
    torch.manual_seed(0)
    conv = nn.Conv2d(6, 5, 3, stride=2, padding=1, bias=False)
    dcn = ModulatedDeformConv2d.from_conv(conv)
    assert dcn.conv_offset.out_channels == 27 and dcn.conv_offset.kernel_size == (3, 3)
    assert dcn.conv_offset.stride == (2, 2) and dcn.bias is None
    assert torch.count_nonzero(dcn.conv_offset.weight) == 0 and torch.count_nonzero(dcn.conv_offset.bias) == 0
    assert sorted(dcn.state_dict()) == ["conv_offset.bias", "conv_offset.weight", "weight"]  # mmcv's names
    x = torch.randn(2, 6, 9, 11)
    with torch.no_grad():
        torch.testing.assert_close(dcn(x), 0.5 * conv(x), rtol=1e-5, atol=1e-5)
    fresh = ModulatedDeformConv2d(6, 5, 3, 1, 1)
    assert torch.count_nonzero(fresh.conv_offset.weight) == 0 and fresh.weight.abs().max() <= 1 / math.sqrt(54)


@pytest.mark.parametrize("stride, pad, dil", [(1, 1, 1), (2, 1, 1), (1, 2, 2)])
def test_dcn_matches_naive_reference_float64(stride, pad, dil):
    """Random offsets (several pixels, some far outside the map) and mask logits: the module equals the
    pixel-by-pixel reference to < 1e-8 in float64. This pins the offset channel order ((dy, dx) per kernel
    location, row-major) that FCOS3D's learned conv_offset weights assume."""
    g = torch.Generator().manual_seed(stride * 10 + dil)
    dcn = ModulatedDeformConv2d(3, 4, 3, stride, pad, dil).double()
    with torch.no_grad():
        dcn.weight.copy_(torch.randn(dcn.weight.shape, generator=g, dtype=torch.float64))
        dcn.conv_offset.weight.copy_(torch.randn(dcn.conv_offset.weight.shape, generator=g, dtype=torch.float64) * 0.6)
        dcn.conv_offset.bias.copy_(torch.randn(27, generator=g, dtype=torch.float64) * 2)
    x = torch.randn(2, 3, 6, 7, generator=g, dtype=torch.float64)
    with torch.no_grad():
        y = dcn(x)
        conv_out = dcn.conv_offset(x)
        ref = _naive_modulated_dcn(x, conv_out, dcn.weight, stride, pad, dil)
    assert conv_out[:, :18].abs().max() > 3  # offsets reach well beyond neighbouring pixels
    assert y.shape == ref.shape
    assert float((y - ref).abs().max()) < 1e-8
    # the test can fail: reading (dx, dy) instead of (dy, dx) gives another result
    swapped = conv_out.clone()
    swapped[:, 0:18:2], swapped[:, 1:18:2] = conv_out[:, 1:18:2], conv_out[:, 0:18:2]
    with torch.no_grad():
        wrong = _naive_modulated_dcn(x, swapped, dcn.weight, stride, pad, dil)
    assert float((y - wrong).abs().max()) > 1e-3


def test_dcn_torchvision_kernel_agrees_with_torch_path():
    fn = _torchvision_deform_conv2d()
    if fn is None:
        pytest.skip("torchvision's compiled deform_conv2d is not loadable here (the pure-PyTorch path is used)")
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 4, 7, 8, generator=g, dtype=torch.float64)
    w = torch.randn(5, 4, 3, 3, generator=g, dtype=torch.float64)
    off = torch.randn(2, 18, 4, 4, generator=g, dtype=torch.float64) * 2
    m = torch.rand(2, 9, 4, 4, generator=g, dtype=torch.float64)
    ours = deform_conv2d_torch(x, off, w, None, 2, 1, 1, m)
    theirs = fn(x, off, w, None, (2, 2), (1, 1), (1, 1), m)
    assert float((ours - theirs).abs().max()) < 1e-10


def test_dcn_gradients_and_autocast():
    torch.manual_seed(0)
    dcn = ModulatedDeformConv2d(4, 4, 3, 1, 1)
    nn.init.normal_(dcn.conv_offset.weight, std=0.1)
    x = torch.randn(1, 4, 6, 6, requires_grad=True)
    dcn(x).square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in dcn.parameters())
    assert x.grad is not None and x.grad.abs().sum() > 0
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        y = dcn(x.bfloat16())
    # inference: the sampling runs in float32 (torchvision's autocast rule), the convolution in bf16 as any conv
    assert y.dtype == torch.bfloat16
    torch.testing.assert_close(y.float(), dcn(x).detach(), rtol=0.05, atol=0.05)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # CPU training: all float32 (bf16 weight grads are slow)
        y_train = dcn(x.bfloat16())
    assert y_train.dtype == torch.float32 and y_train.requires_grad
    torch.testing.assert_close(y_train, dcn(x).detach(), rtol=0.05, atol=0.05)  # its offsets: a bf16 conv
    with pytest.raises(ValueError, match="deform_conv2d"):
        modulated_deform_conv2d(torch.randn(1, 4, 5, 5), torch.zeros(1, 17, 5, 5), torch.zeros(1, 9, 5, 5),
                                dcn.weight, None, 1, 1, 1)


@pytest.mark.parametrize("deform_groups, groups, stride", [(1, 1, 1), (2, 1, 2), (2, 2, 1)])
def test_dcn_torch_path_gradients_match_finite_differences(deform_groups, groups, stride):
    """gradcheck (float64) of the pure-PyTorch path w.r.t. the map, the offsets, the mask, the weight and
    the bias: the gathered bilinear taps and the strided convolution differentiate as the sampling rule. A
    4 x 5 map (not square, so a swapped H / W shows; at these offsets some taps fall outside it) and 4 output
    channels keep the finite differences few: the offsets and the mask are most of them."""
    g = torch.Generator().manual_seed(deform_groups * 10 + groups + stride)
    c, o, k, h, wd = 4, 4, 9, 4, 5
    x = torch.randn(1, c, h, wd, generator=g, dtype=torch.float64, requires_grad=True)
    ho, wo = (h - 1) // stride + 1, (wd - 1) // stride + 1
    # offsets well off the integer grid (the bilinear weights are not differentiable at whole pixels)
    off = (torch.randn(1, 2 * deform_groups * k, ho, wo, generator=g, dtype=torch.float64) * 1.5 + 0.37)
    off.requires_grad_()
    m = torch.rand(1, deform_groups * k, ho, wo, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(o, c // groups, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(o, generator=g, dtype=torch.float64, requires_grad=True)
    fn = lambda x_, off_, m_, w_, b_: deform_conv2d_torch(x_, off_, w_, b_, stride, 1, 1, m_)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (x, off, m, w, b), eps=1e-6, atol=1e-5)


def test_dcn_torch_path_channels_last_and_groups_match_reference():
    """channels_last in -> channels_last out, same values; grouped conv + 2 deform groups equal a per-group
    loop of the single-group op (each deform group samples its own channels at its own offsets)."""
    g = torch.Generator().manual_seed(5)
    x = torch.randn(2, 4, 7, 8, generator=g, dtype=torch.float64)
    off = torch.randn(2, 36, 7, 8, generator=g, dtype=torch.float64) * 2
    m = torch.rand(2, 18, 7, 8, generator=g, dtype=torch.float64)
    w = torch.randn(6, 2, 3, 3, generator=g, dtype=torch.float64)
    y = deform_conv2d_torch(x, off, w, None, 1, 1, 1, m)
    y_cl = deform_conv2d_torch(x.to(memory_format=torch.channels_last), off, w, None, 1, 1, 1, m)
    assert y.is_contiguous() and y_cl.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(y_cl, y)
    parts = [deform_conv2d_torch(x[:, 2 * i:2 * i + 2], off[:, 18 * i:18 * i + 18], w[3 * i:3 * i + 3], None,
                                 1, 1, 1, m[:, 9 * i:9 * i + 9]) for i in range(2)]
    torch.testing.assert_close(y, torch.cat(parts, dim=1))



@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_dcn_gathers_from_a_contiguous_row_table(monkeypatch, layout):
    """embedding_bag's fast (multi-threaded) kernel needs rows of contiguous channels; for an NCHW map with
    one deform group the (rows, C) reshape would be a strided view (1.4x slower at the R101's sizes)."""
    seen = []
    real = F.embedding_bag

    def spy(input, weight, *a, **k):
        seen.append(weight.is_contiguous())
        return real(input, weight, *a, **k)

    monkeypatch.setattr(F, "embedding_bag", spy)
    x = torch.randn(1, 8, 6, 7).contiguous(memory_format=layout)
    deform_conv2d_torch(x, torch.randn(1, 18, 6, 7), torch.randn(4, 8, 3, 3), None, 1, 1, 1, torch.rand(1, 9, 6, 7))
    assert seen == [True]

def test_dcn_stages_replace_conv2_and_errors():
    bb = ImageBackbone("resnet26", (2, 3, 4), style="caffe", dcn_stages=(False, False, True, True))
    assert isinstance(bb.body.layer3[0].conv2, ModulatedDeformConv2d)
    assert isinstance(bb.body.layer4[1].conv2, ModulatedDeformConv2d)
    assert isinstance(bb.body.layer2[0].conv2, nn.Conv2d)
    assert bb.dcn_convs == ["layer3.0.conv2", "layer3.1.conv2", "layer4.0.conv2", "layer4.1.conv2"]
    assert bb.body.layer3[0].conv1.stride == (2, 2) and bb.body.layer3[0].conv2.stride == (1, 1)
    pyt = ImageBackbone("resnet26", (2, 3, 4), style="pytorch", dcn_stages=(False, False, True, False))
    assert pyt.body.layer3[0].conv2.stride == (2, 2) and isinstance(pyt.body.layer3[0].conv2, ModulatedDeformConv2d)
    with pytest.raises(ValueError, match="ResNet"):
        ImageBackbone("efficientnet_b0", (2,), dcn_stages=(False, False, True, True))
    with pytest.raises(ValueError, match="layer4 is not built"):
        ImageBackbone("resnet18", (2, 3), dcn_stages=(False, False, False, True))
    with pytest.raises(ValueError, match="4 flags"):
        ImageBackbone("resnet18", (2, 3), dcn_stages=(True,))


# ------------------------------------------------------------- the nuScenes preset's backbone vs FCOS3D weights
R101_BLOCKS = (3, 4, 23, 3)


def _bn(prefix: str, c: int) -> dict[str, tuple[int, ...]]:
    shapes = {f"{prefix}.{p}": (c,) for p in ("weight", "bias", "running_mean", "running_var")}
    shapes[f"{prefix}.num_batches_tracked"] = ()
    return shapes


def fcos3d_r101_dcn_shapes() -> dict[str, tuple[int, ...]]:
    """Names and shapes of FCOS3D's r101_dcn_fcos3d_pretrain.pth, written from mmdet's ResNet-101 (caffe,
    DCNv2 in stages 3-4: ModulatedDeformConv2dPack conv2 with a 27-channel conv_offset), its FPN (inputs
    256/512/1024/2048, start_level 1, 256 wide, 5 outputs) and a detector head; independent of timm."""
    shapes: dict[str, tuple[int, ...]] = {"backbone.conv1.weight": (64, 3, 7, 7), **_bn("backbone.bn1", 64)}
    inplanes = 64
    for stage, blocks in enumerate(R101_BLOCKS, start=1):
        planes = 64 * 2 ** (stage - 1)
        for j in range(blocks):
            p = f"backbone.layer{stage}.{j}"
            cin = inplanes if j == 0 else planes * 4
            shapes[f"{p}.conv1.weight"] = (planes, cin, 1, 1)
            shapes.update(_bn(f"{p}.bn1", planes))
            shapes[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
            if stage >= 3:
                shapes[f"{p}.conv2.conv_offset.weight"] = (27, planes, 3, 3)
                shapes[f"{p}.conv2.conv_offset.bias"] = (27,)
            shapes.update(_bn(f"{p}.bn2", planes))
            shapes[f"{p}.conv3.weight"] = (planes * 4, planes, 1, 1)
            shapes.update(_bn(f"{p}.bn3", planes * 4))
            if j == 0:
                shapes[f"{p}.downsample.0.weight"] = (planes * 4, cin, 1, 1)
                shapes.update(_bn(f"{p}.downsample.1", planes * 4))
        inplanes = planes * 4
    for i, c in enumerate((512, 1024, 2048)):
        shapes[f"neck.lateral_convs.{i}.conv.weight"] = (256, c, 1, 1)
        shapes[f"neck.lateral_convs.{i}.conv.bias"] = (256,)
    for i in range(5):
        shapes[f"neck.fpn_convs.{i}.conv.weight"] = (256, 256, 3, 3)
        shapes[f"neck.fpn_convs.{i}.conv.bias"] = (256,)
    shapes.update({"bbox_head.cls_convs.0.conv.weight": (256, 256, 3, 3), "bbox_head.conv_cls.weight": (10, 256, 1, 1),
                   "bbox_head.conv_cls.bias": (10,), "bbox_head.conv_reg.weight": (7, 256, 1, 1)})
    return shapes


def _fake_state(shapes: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: (torch.tensor(7) if k.endswith("num_batches_tracked") else torch.randn(s, generator=g) * 0.01)
            for k, s in shapes.items()}


def test_nuscenes_backbone_loads_fcos3d_layout_with_nothing_missing(tmp_path, capsys):
    from hybridocc.config import load_config
    from hybridocc.model.build import build_encoder

    ckpt = _fake_state(fcos3d_r101_dcn_shapes())
    path = tmp_path / "r101_dcn_fcos3d_pretrain.pth"
    torch.save({"meta": {"epoch": 12}, "state_dict": ckpt}, path)
    cfg = load_config("nuscenes", overrides=[f"model.backbone.pretrained={path}"])
    enc = build_encoder(cfg)
    rep = enc.load_report
    assert rep is not None and rep.key_map == "mmdet"
    assert [k for k in rep.missing if k.startswith("backbone.")] == []
    assert [k for k in rep.unexpected if k.startswith("backbone.")] == []
    assert rep.mismatched == [] and rep.missing == []  # the neck fits too (FCOS3D's P3..P6 = our X4..X1)
    assert sorted(rep.unexpected) == sorted([k for k in ckpt if k.startswith("bbox_head.")]
                                            + ["neck.fpn_convs.4.conv.bias", "neck.fpn_convs.4.conv.weight"])
    body = enc.backbone.body
    for stage, blocks in ((3, 23), (4, 3)):
        for j in (0, blocks - 1):
            conv2 = body.get_submodule(f"layer{stage}.{j}.conv2")
            assert isinstance(conv2, ModulatedDeformConv2d)
            assert torch.equal(conv2.conv_offset.weight, ckpt[f"backbone.layer{stage}.{j}.conv2.conv_offset.weight"])
            assert torch.equal(conv2.conv_offset.bias, ckpt[f"backbone.layer{stage}.{j}.conv2.conv_offset.bias"])
            assert torch.equal(conv2.weight, ckpt[f"backbone.layer{stage}.{j}.conv2.weight"])
    assert torch.equal(body.layer2[1].bn2.running_var, ckpt["backbone.layer2.1.bn2.running_var"])
    assert torch.equal(enc.fpn.extra_convs[0].weight, ckpt["neck.fpn_convs.3.conv.weight"])
    # caffe style: the stride of each stage's first bottleneck sits on its 1x1 conv1
    assert body.layer1[0].conv1.stride == (1, 1) and body.layer1[0].conv2.stride == (1, 1)
    for stage in (2, 3, 4):
        first = body.get_submodule(f"layer{stage}.0")
        assert first.conv1.stride == (2, 2) and first.conv2.stride == (1, 1), stage
    assert "0 missing" in capsys.readouterr().out
    enc.eval()
    with torch.no_grad():
        out = enc(torch.randn(1, 1, 3, 64, 64))
    assert [tuple(o.shape[-2:]) for o in out] == [(1, 1), (2, 2), (4, 4), (8, 8)]


def _native_to_mmdet(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {"backbone." + k[len("backbone.body."):]: v for k, v in state.items() if k.startswith("backbone.body.")}


def test_build_refuses_missing_or_mismatched_backbone_keys(tmp_path, capsys):
    from hybridocc.config import load_config
    from hybridocc.model.build import build_encoder

    base = ["model.backbone.name=resnet26", "model.backbone.fpn_channels=16"]
    cfg = load_config("nuscenes", overrides=base)
    good = _native_to_mmdet(build_encoder(cfg).state_dict())
    assert "backbone.layer3.0.conv2.conv_offset.weight" in good
    holes = dict(good)
    del holes["backbone.layer4.1.conv2.conv_offset.weight"]
    holes["backbone.layer2.0.conv1.weight"] = torch.zeros(1, 1, 1, 1)
    torch.save(holes, tmp_path / "holes.pth")
    over = [*base, f"model.backbone.pretrained={tmp_path / 'holes.pth'}"]
    with pytest.raises(CheckpointError, match=r"1 backbone tensors missing and 1 shape-mismatched.*strict_load=false"):
        build_encoder(load_config("nuscenes", overrides=over))
    enc = build_encoder(load_config("nuscenes", overrides=[*over, "model.backbone.strict_load=false"]))
    printed = capsys.readouterr().out
    assert "missing backbone 1, fpn" in printed and "1 shape-mismatched" in printed and "holes.pth" in printed
    assert [k for k in enc.load_report.missing if k.startswith("backbone.")] == [
        "backbone.body.layer4.1.conv2.conv_offset.weight"]
    # a pytorch-style, DCN-less file into the DCN backbone: the offsets are missing -> refused
    plain = {k: v for k, v in good.items() if "conv_offset" not in k}
    torch.save(plain, tmp_path / "plain.pth")
    with pytest.raises(CheckpointError, match="dcn_stages"):
        build_encoder(load_config("nuscenes", overrides=[*base, f"model.backbone.pretrained={tmp_path / 'plain.pth'}"]))


def test_legacy_conv2_offset_keys_load(tmp_path):
    bb = ImageBackbone("resnet26", (2, 3, 4), dcn_stages=(False, False, True, False))
    state = {"backbone." + k[len("body."):]: v for k, v in bb.state_dict().items()}
    w = torch.randn(27, 256, 3, 3)
    del state["backbone.layer3.0.conv2.conv_offset.weight"]
    state["backbone.layer3.0.conv2_offset.weight"] = w  # mmcv < 1.x name (ModulatedDeformConvPack v1)
    torch.save(state, tmp_path / "old.pth")
    report = load_pretrained(bb, tmp_path / "old.pth")
    assert report.missing == [] and report.unexpected == []
    assert torch.equal(bb.body.layer3[0].conv2.conv_offset.weight, w)


def test_pretrained_timm_asks_timm_for_its_weights(monkeypatch, capsys):
    timm = import_timm()
    calls = []
    real = timm.create_model

    def fake(name, pretrained=False, **kw):
        calls.append((name, pretrained))
        return real(name, pretrained=False, **kw)  # never download in tests

    monkeypatch.setattr(timm, "create_model", fake)
    from hybridocc.config import load_config
    from hybridocc.model.build import build_encoder

    enc = build_encoder(load_config("occ3d", overrides=["model.backbone.name=resnet18",
                                                         "model.backbone.pretrained=timm",
                                                         "model.backbone.fpn_channels=16"]))
    assert calls == [("resnet18", True)] and enc.load_report is None
    assert "timm's pretrained weights for resnet18" in capsys.readouterr().out
    with pytest.raises(ValueError, match="style=pytorch"):  # the nuscenes preset is caffe-style
        build_encoder(load_config("nuscenes", overrides=["model.backbone.pretrained=timm"]))


def test_channels_last_under_bf16_matches_fp32():
    torch.manual_seed(0)
    ref = ImageBackbone("resnet18", (2, 3, 4), dcn_stages=(False, False, True, True)).eval()
    fast = ImageBackbone("resnet18", (2, 3, 4), dcn_stages=(False, False, True, True), channels_last=True).eval()
    fast.load_state_dict(ref.state_dict())
    assert fast.body.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        want = ref(x)
        same = fast(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = fast(x)
    for a, b, c in zip(want, same, low):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-4)
        assert b.is_contiguous()
        rel = float((c.float() - a).norm() / a.norm())
        assert rel < 0.05, rel


# ------------------------------------------------------------------ feature / projection registration
def test_input_padding_registers_every_fpn_level():
    """A 3D point lands on the same relative spot of every FPN level's map once the input is padded to the
    encoder's largest stride (64 with an extra level); padded to 32 only, the stride-64 map would be misregistered."""
    import numpy as np

    from hybridocc.config import load_config
    from hybridocc.data.augment import prepare_image
    from hybridocc.geometry import project_points
    from hybridocc.model.build import build_encoder, input_pad_divisor

    cfg = load_config("nuscenes", overrides=["model.backbone.name=resnet18", "model.backbone.fpn_channels=8",
                                              "data.grid_mask=false"])
    assert input_pad_divisor(cfg) == 64
    assert input_pad_divisor(load_config("nuscenes")) == 64 and input_pad_divisor(load_config("surroundocc")) == 32
    with pytest.raises(ValueError, match="data.pad_divisor=32 is not a multiple"):
        input_pad_divisor(load_config("nuscenes", overrides=["data.pad_divisor=32"]))
    enc = build_encoder(cfg).eval()
    k = np.array([[60.0, 0, 80.0], [0, 60.0, 45.0], [0, 0, 1]])
    img = np.zeros((90, 160, 3), dtype=np.uint8)
    point = torch.tensor([[[1.5, -0.7, 6.0]]], dtype=torch.float64)  # camera frame, in front

    def misregistration(divisor: int) -> float:
        prep = prepare_image(img, k, pad_divisor=divisor)
        with torch.no_grad():
            feats = enc(prep.image[None, None])
        cam2img = torch.from_numpy(prep.cam2img)[None, None]
        uv, _, visible = project_points(point, cam2img, prep.input_hw)
        assert bool(visible.all())
        u_px = float(uv[0, 0, 0, 0]) * prep.input_hw[1]
        worst = 0.0
        for f, s in zip(feats, enc.out_strides):
            w_l = f.shape[-1]
            # where grid_sample (align_corners=False) reads uv on this map vs where the point really is
            worst = max(worst, abs(float(uv[0, 0, 0, 0]) * w_l - u_px / s))
            h_l = f.shape[-2]
            worst = max(worst, abs(float(uv[0, 0, 0, 1]) * h_l - float(uv[0, 0, 0, 1]) * prep.input_hw[0] / s))
        return worst

    assert misregistration(input_pad_divisor(cfg)) < 1e-9
    assert misregistration(32) > 0.1  # 96 rows -> a 2-row stride-64 map covering 128 rows


# --- batch norm folded into the conv before it (fold.py) ---------------------------------------------------

from hybridocc.model.backbone.fold import FoldedBatchNorm2d, folded_weight_bias  # noqa: E402


def _randomise_bn_affine_and_offsets(model: nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                c = m.num_features
                m.running_mean.copy_(torch.randn(c, generator=g) * 0.3)
                m.running_var.copy_(torch.rand(c, generator=g) + 0.5)
                m.weight.copy_(torch.rand(c, generator=g) + 0.5)
                m.bias.copy_(torch.randn(c, generator=g) * 0.2)
            elif isinstance(m, ModulatedDeformConv2d):
                m.conv_offset.weight.normal_(0, 0.05, generator=g)  # off the regular grid


@pytest.mark.parametrize("name, kw, expect_folded", [
    ("resnet18", {}, 20),  # stem + 2 per basic block + 3 downsamples: every BN
    ("resnet26", {"style": "caffe", "dcn_stages": (False, False, True, True)}, 29),  # into the DCNs too
    ("resnet26d", {}, 30),  # deep stem: its Sequential's pairs; the stem's last BN follows the Sequential
])
def test_folded_bn_backbone_equals_the_unfolded_one(name, kw, expect_folded):
    """eval: same features; same state_dict names; the folded BNs pass through, the others normalise."""
    torch.manual_seed(0)
    plain = ImageBackbone(name, (1, 2, 3, 4), fold_bn=False, **kw)
    torch.manual_seed(0)
    fold = ImageBackbone(name, (1, 2, 3, 4), **kw)
    assert list(fold.state_dict()) == list(plain.state_dict())
    assert len(fold.folded_bns) == expect_folded
    assert sum(isinstance(m, FoldedBatchNorm2d) for m in fold.modules()) == expect_folded
    assert not any(isinstance(m, FoldedBatchNorm2d) for m in plain.modules())
    _randomise_bn_affine_and_offsets(plain, 1)
    fold.load_state_dict(plain.state_dict())  # loads into the folded modules as into any
    x = torch.randn(2, 3, 64, 96)
    plain.eval(), fold.eval()
    with torch.no_grad():
        for a, b in zip(plain(x), fold(x)):
            torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-4)
    bn = fold.body.layer1[0].bn1
    z = torch.randn(2, bn.num_features, 4, 4)
    assert isinstance(bn, FoldedBatchNorm2d) and torch.equal(bn(z), z)  # applied by the conv before it


def test_folded_bn_in_training_norm_eval_gives_the_same_gradients_and_batch_stats_otherwise():
    """norm_eval training: folded (running stats) with identical gradients to W and x. Plain training mode:
    nothing folded, batch statistics used and the running statistics updated as without folding."""
    kw = {"style": "caffe", "dcn_stages": (False, False, True, True)}
    for norm_eval in (True, False):
        torch.manual_seed(0)
        plain = ImageBackbone("resnet26", (2, 3, 4), norm_eval=norm_eval, fold_bn=False, **kw).double()
        _randomise_bn_affine_and_offsets(plain, 2)
        before = plain.body.bn1.running_mean.clone()
        fold = ImageBackbone("resnet26", (2, 3, 4), norm_eval=norm_eval, **kw).double()
        fold.load_state_dict(plain.state_dict())
        plain.train(), fold.train()
        grads = []
        for m in (plain, fold):
            x = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(3), dtype=torch.float64,
                            requires_grad=True)
            feats = m(x)
            sum((f * torch.linspace(-1, 1, f.numel(), dtype=f.dtype).reshape(f.shape)).sum() for f in feats).backward()
            grads.append([x.grad] + [m.body.layer3[0].conv2.weight.grad, m.body.conv1.weight.grad])
        for a, b in zip(*grads):
            torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-9)
        assert bool(fold.body.bn1.training) is not norm_eval
        if not norm_eval:
            torch.testing.assert_close(fold.body.bn1.running_mean, plain.body.bn1.running_mean)
            assert not torch.allclose(fold.body.bn1.running_mean, before)  # batch statistics were used
        else:
            assert torch.equal(fold.body.bn1.running_mean, before)


def test_folded_weight_bias_formula():
    """W' = W * gamma / sqrt(var + eps), b' = (b - mean) * gamma / sqrt(var + eps) + beta."""
    conv = ImageBackbone("resnet18", (1,)).body.conv1
    bn = conv.__dict__["_hybridocc_folded_bn"]
    _randomise_bn_affine_and_offsets(bn, 4)
    bn.eval()
    w, b = folded_weight_bias(conv)
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    torch.testing.assert_close(w, conv.weight * s[:, None, None, None])
    torch.testing.assert_close(b, bn.bias - bn.running_mean * s)
    bn.train()
    assert folded_weight_bias(conv) == (conv.weight, None)
