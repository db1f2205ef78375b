"""A YOLO-style single-stage grid detector, small enough for a CPU (Nasir et al. 2023).

The network maps a letterboxed ``N x N`` RGB image to an ``S x S x (5B + C)`` tensor,
``S = N / 32`` (13 x 13 at 416 px, Nasir's grid): for each of the ``B`` anchors of a cell
``tx, ty, tw, th, objectness``, and ``C`` class scores per cell (YOLOv1/v2 layout; Nasir:
B = 3, C = 1, a 13 x 13 x 16 tensor). Backbone: stride-2 3x3 convolutions with
bottleneck residual blocks (BN + LeakyReLU), YOLOv5's SPPF pooling, a YOLOv2 passthrough of the stride-16 map
(space-to-depth) into the stride-32 head. With ``arch["backbone"] = "efficientnet-lite0"``
the stride-2 stages are EfficientNet-Lite0's (:mod:`.efficientnet`, ImageNet-pretrained) and
the same SPPF, passthrough (or stride-16 neck) and head follow, ``neck_width`` channels wide.

Decoding (YOLOv5's bounded form): centre ``((2 sigmoid(t_xy) - 0.5) + cell) * stride``,
size ``(2 sigmoid(t_wh))^2 * anchor``, score ``sigmoid(obj) * sigmoid(class)``.

Everything that defines a model lives in a JSON-able ``arch`` dict; checkpoints are a
state dict plus that header (:mod:`.checkpoint`), never pickled code.
"""

from __future__ import annotations

import torch
from torch import nn

STRIDE = 32
#: Output strides the network can have.
STRIDES = (16, 32)


#: Backbones: the project's own stride-2 stages, or ImageNet-pretrained EfficientNet-Lite0.
BACKBONES = ("fieldeval", "efficientnet-lite0")


def default_arch(n_classes: int, anchors_px: list[list[float]], input_size_px: int = 320,
                 widths: tuple[int, ...] = (16, 32, 64, 128, 256), blocks: tuple[int, ...] = (0, 1, 1, 1, 1),
                 sppf: bool = True, stride: int = STRIDE, backbone: str = "fieldeval", neck_width: int = 160) -> dict:
    """Architecture header: ``widths``/``blocks`` per stride-2 stage, anchors in input
    pixels, ``sppf``: a pyramid-pooling block on the stride-32 map; ``stride`` of the output
    grid: 32 (Nasir's 13 x 13 at 416 px) or 16 (a grid twice as fine, for small leaves).
    ``backbone`` :data:`BACKBONES`; for ``efficientnet-lite0`` ``widths`` and ``blocks`` do
    not apply and the neck is ``neck_width`` channels."""
    if stride not in STRIDES:
        raise ValueError(f"arch: output stride must be one of {STRIDES}, got {stride}")
    if backbone not in BACKBONES:
        raise ValueError(f"arch: backbone must be one of {BACKBONES}, got {backbone!r}")
    arch = {"kind": "fieldeval-grid-yolo", "n_classes": int(n_classes), "widths": list(widths),
            "blocks": list(blocks), "anchors_px": [[float(w), float(h)] for w, h in anchors_px],
            "stride": int(stride), "passthrough": True, "sppf": bool(sppf), "input_size_px": int(input_size_px)}
    if backbone != "fieldeval":        # headers of the project's own backbone stay as they were
        arch.update(backbone=backbone, neck_width=int(neck_width))
    return arch


def _cbl(ci: int, co: int, k: int = 3, s: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(ci, co, k, s, k // 2, bias=False), nn.BatchNorm2d(co),
                         nn.LeakyReLU(0.1, inplace=True))


class Bottleneck(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.a = _cbl(c, c // 2, 1)
        self.b = _cbl(c // 2, c, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.b(self.a(x))


class SPPF(nn.Module):
    """Spatial pyramid pooling, fast (YOLOv5): max-pools of growing reach, concatenated,
    so every cell sees most of the image (large plants fill the view)."""

    def __init__(self, c: int, k: int = 5):
        super().__init__()
        self.a = _cbl(c, c // 2, 1)
        self.b = _cbl(c * 2, c, 1)
        self.pool = nn.MaxPool2d(k, 1, k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.a(x)
        y1 = self.pool(x)
        y2 = self.pool(y1)
        return self.b(torch.cat([x, y1, y2, self.pool(y2)], 1))


class OwnBackbone(nn.Module):
    """The project's stride-2 stages (``widths``/``blocks``): ``(stride-16, stride-32)`` maps."""

    def __init__(self, widths: list[int], blocks: list[int]):
        super().__init__()
        if len(widths) != 5 or len(blocks) != 5:
            raise ValueError("arch: widths and blocks need 5 stages (stride 2 each: stride 32)")
        stages, ci = [], 3
        for c, nb in zip(widths, blocks):
            stages.append(nn.Sequential(_cbl(ci, c, 3, 2), *[Bottleneck(c) for _ in range(nb)]))
            ci = c
        self.stages = nn.ModuleList(stages)
        self.channels = (widths[3], widths[4])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for i, s in enumerate(self.stages):
            x = s(x)
            if i == 3:
                p16 = x
        return p16, x


def make_backbone(arch: dict) -> nn.Module:
    """The backbone ``arch`` names (untrained: ImageNet weights are loaded by training)."""
    if arch.get("backbone", "fieldeval") == "efficientnet-lite0":
        from .efficientnet import LiteBackbone

        return LiteBackbone()
    return OwnBackbone(arch["widths"], arch["blocks"])


class GridDetector(nn.Module):
    """Raw output ``(batch, 5B + C, S, S)``; :func:`decode` turns it into boxes."""

    def __init__(self, arch: dict):
        super().__init__()
        self.arch = arch
        self.n_anchors = len(arch["anchors_px"])
        self.n_classes = int(arch["n_classes"])
        self.backbone = make_backbone(arch)
        c16, c32 = self.backbone.channels
        neck = int(arch.get("neck_width", 0))
        self.sppf = SPPF(c32) if arch.get("sppf", False) else nn.Identity()
        self.fine = int(arch.get("stride", STRIDE)) == 16
        if self.fine:                                        # stride 16: the stride-32 map upsampled onto the stride-16 one
            self.lateral = _cbl(c32, c16, 1)
            self.neck = _cbl(2 * c16, neck or c16, 3)
            self.head = nn.Conv2d(neck or c16, 5 * self.n_anchors + self.n_classes, 1)
        else:
            self.reduce16 = _cbl(c16, c16 // 4, 1)          # passthrough: 1/4 channels, then 2x2 -> channels
            self.neck = _cbl(c32 + c16, neck or c32, 3)
            self.head = nn.Conv2d(neck or c32, 5 * self.n_anchors + self.n_classes, 1)
        self.register_buffer("anchors", torch.tensor(arch["anchors_px"], dtype=torch.float32), persistent=False)
        self._init_head()

    def _init_head(self) -> None:
        # prior: few objects per image (RetinaNet/YOLOv5 bias init), obj and class near 0.01
        with torch.no_grad():
            b = self.head.bias.view(-1)
            b.zero_()
            na = self.n_anchors
            b[4:5 * na:5] = -4.6
            b[5 * na:] = -1.0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p16, x = self.backbone(x)
        if self.fine:
            top = nn.functional.interpolate(self.lateral(self.sppf(x)), scale_factor=2.0, mode="nearest")
            return self.head(self.neck(torch.cat([top, p16], 1)))
        p = nn.functional.pixel_unshuffle(self.reduce16(p16), 2)
        return self.head(self.neck(torch.cat([self.sppf(x), p], 1)))


def split_output(raw: torch.Tensor, n_anchors: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(box (b, B, S, S, 5), cls (b, C, S, S))`` raw logits of the grid tensor."""
    b, _, s1, s2 = raw.shape
    box = raw[:, :5 * n_anchors].reshape(b, n_anchors, 5, s1, s2).permute(0, 1, 3, 4, 2)
    return box, raw[:, 5 * n_anchors:]


def decode_boxes(box_logits: torch.Tensor, anchors: torch.Tensor, stride: int) -> torch.Tensor:
    """Centre-size boxes ``(b, B, S, S, 4)`` in input pixels from raw ``tx, ty, tw, th``."""
    _, _, s1, s2, _ = box_logits.shape
    gy, gx = torch.meshgrid(torch.arange(s1, dtype=box_logits.dtype), torch.arange(s2, dtype=box_logits.dtype),
                            indexing="ij")
    sig = box_logits[..., :4].sigmoid()
    cx = (sig[..., 0] * 2 - 0.5 + gx) * stride
    cy = (sig[..., 1] * 2 - 0.5 + gy) * stride
    wh = (sig[..., 2:4] * 2) ** 2 * anchors.view(1, -1, 1, 1, 2)
    return torch.stack([cx, cy, wh[..., 0], wh[..., 1]], -1)


@torch.no_grad()
def decode(raw: torch.Tensor, anchors: torch.Tensor, stride: int, n_classes: int) -> torch.Tensor:
    """Flat predictions ``(b, B*S*S, 5 + C)``: ``cx, cy, w, h`` (input px), objectness,
    per-class score ``obj * class`` (the YOLOv5 export layout, class scores pre-multiplied)."""
    na = anchors.shape[0]
    box, cls = split_output(raw, na)
    xywh = decode_boxes(box, anchors, stride)
    obj = box[..., 4].sigmoid()
    c = cls.sigmoid().unsqueeze(1).permute(0, 1, 3, 4, 2)          # (b, 1, S, S, C)
    scores = obj.unsqueeze(-1) * c
    out = torch.cat([xywh, obj.unsqueeze(-1), scores], -1)
    return out.reshape(raw.shape[0], -1, 5 + n_classes)


def fuse_conv_bn(model: nn.Module) -> nn.Module:
    """Fold every BatchNorm into the convolution before it (inference only; same outputs)."""
    for m in model.modules():
        if (isinstance(m, nn.Sequential) and len(m) >= 2 and isinstance(m[0], nn.Conv2d)
                and isinstance(m[1], nn.BatchNorm2d)):
            conv, bn = m[0], m[1]
            w = conv.weight
            std = (bn.running_var + bn.eps).sqrt()
            fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                              groups=conv.groups, bias=True)
            fused.weight.data = w * (bn.weight / std).view(-1, 1, 1, 1)
            b0 = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
            fused.bias.data = (b0 - bn.running_mean) * bn.weight / std + bn.bias
            m[0] = fused
            m[1] = nn.Identity()
    return model
