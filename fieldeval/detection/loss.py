"""Training loss of the grid detector (YOLOv5's assignment and loss terms, one scale).

Assignment: a ground-truth box goes to every anchor whose width and height ratios to it
are within ``anchor_t`` (4), in the cell holding its centre and in the two neighbouring
cells nearest to the centre (YOLOv5: more positives, offsets in (-0.5, 1.5)).
Loss = ``w_box * (1 - CIoU)`` over positives + ``w_obj * BCE(objectness, IoU target)``
over all anchors (``obj_iou_ratio`` r < 1: target ``(1 - r) + r IoU``, scores that separate plant
from background more sharply) + ``w_cls * BCE(class)`` over cells holding a box, times the batch size.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .model import split_output


def ciou(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Complete IoU (Zheng et al. 2020) of centre-size boxes ``(..., 4)``."""
    a0, a1 = a[..., :2] - a[..., 2:] / 2, a[..., :2] + a[..., 2:] / 2
    b0, b1 = b[..., :2] - b[..., 2:] / 2, b[..., :2] + b[..., 2:] / 2
    inter = (torch.min(a1, b1) - torch.max(a0, b0)).clamp(0).prod(-1)
    union = a[..., 2] * a[..., 3] + b[..., 2] * b[..., 3] - inter + eps
    iou = inter / union
    c = torch.max(a1, b1) - torch.min(a0, b0)
    c2 = (c ** 2).sum(-1) + eps
    rho2 = ((a[..., :2] - b[..., :2]) ** 2).sum(-1)
    v = (4 / math.pi ** 2) * (torch.atan(b[..., 2] / (b[..., 3] + eps))
                              - torch.atan(a[..., 2] / (a[..., 3] + eps))) ** 2
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (rho2 / c2 + v * alpha)


def build_targets(targets: torch.Tensor, anchors_px: torch.Tensor, stride: int, grid: int, anchor_t: float = 4.0):
    """Positive assignments for ``targets (n, 6) = image, class, cx, cy, w, h`` (input px).

    Returns ``image, anchor, gy, gx`` index tensors, the target boxes in grid units relative
    to their cell ``(m, 4)`` and their classes."""
    if targets.shape[0] == 0:
        z = torch.zeros(0, dtype=torch.long)
        return z, z, z, z, torch.zeros(0, 4), z
    t = targets.clone()
    t[:, 2:] = t[:, 2:] / stride
    anchors = anchors_px / stride
    ratio = t[None, :, 4:6] / anchors[:, None]                    # (na, n, 2)
    ok = torch.max(ratio, 1 / ratio).max(-1).values < anchor_t    # (na, n)
    a_idx, t_idx = ok.nonzero(as_tuple=True)
    t = t[t_idx]
    gxy = t[:, 2:4]
    frac = gxy % 1.0
    cells = [torch.zeros_like(gxy)]
    g = 0.5
    # the neighbour on the side of the centre: left/up when frac < 0.5, right/down otherwise
    shift_x = torch.where(frac[:, 0] < g, -1.0, 1.0)
    shift_y = torch.where(frac[:, 1] < g, -1.0, 1.0)
    cells.append(torch.stack([shift_x, torch.zeros_like(shift_x)], 1))
    cells.append(torch.stack([torch.zeros_like(shift_y), shift_y], 1))
    rows = []
    for off in cells:
        cell = (gxy.floor() + off)
        inside = (cell >= 0).all(1) & (cell < grid).all(1)
        rows.append((t_idx[inside], a_idx[inside], cell[inside].long()))
    ti = torch.cat([r[0] for r in rows])
    ai = torch.cat([r[1] for r in rows])
    cell = torch.cat([r[2] for r in rows])
    tt = targets[ti].clone()
    tt[:, 2:] = tt[:, 2:] / stride
    tbox = torch.cat([tt[:, 2:4] - cell.float(), tt[:, 4:6]], 1)
    return tt[:, 0].long(), ai, cell[:, 1], cell[:, 0], tbox, tt[:, 1].long()


class GridLoss(nn.Module):
    def __init__(self, anchors_px: list, stride: int, n_classes: int, *, w_box: float = 0.05, w_obj: float = 1.0,
                 w_cls: float = 0.5, anchor_t: float = 4.0, obj_iou_ratio: float = 1.0):
        super().__init__()
        self.obj_iou_ratio = float(obj_iou_ratio)
        self.register_buffer("anchors", torch.tensor(anchors_px, dtype=torch.float32))
        self.stride, self.n_classes = stride, n_classes
        self.w_box, self.w_obj, self.w_cls, self.anchor_t = w_box, w_obj, w_cls, anchor_t
        self.bce = nn.BCEWithLogitsLoss()

    def forward(self, raw: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, dict]:
        bs, _, grid, _ = raw.shape
        na = self.anchors.shape[0]
        box, cls = split_output(raw, na)                             # (b, na, S, S, 5), (b, C, S, S)
        b, a, gy, gx, tbox, tcls = build_targets(targets, self.anchors, self.stride, grid, self.anchor_t)
        tobj = torch.zeros(bs * na * grid * grid)
        if len(b):
            p = box[b, a, gy, gx]
            sig = p[:, :4].sigmoid()
            pxy = sig[:, :2] * 2 - 0.5
            pwh = (sig[:, 2:4] * 2) ** 2 * (self.anchors[a] / self.stride)
            iou = ciou(torch.cat([pxy, pwh], 1), tbox)
            lbox = (1.0 - iou).mean()
            pos = ((b * na + a) * grid + gy) * grid + gx
            r = self.obj_iou_ratio                          # YOLOv5's gr: target (1 - r) + r * IoU
            target = (1.0 - r) + r * iou.detach().clamp(0)
            tobj = tobj.scatter_reduce(0, pos, target.to(tobj.dtype), reduce="amax", include_self=True)
            cell = (b * grid + gy) * grid + gx
            ucell, inv = torch.unique(cell, return_inverse=True)
            tc = torch.zeros(len(ucell) * self.n_classes)
            tc = tc.scatter_reduce(0, inv * self.n_classes + tcls, torch.ones(len(inv)), reduce="amax")
            pc = cls.permute(0, 2, 3, 1).reshape(-1, self.n_classes)[ucell]
            lcls = self.bce(pc, tc.view(-1, self.n_classes))
        else:
            lbox = raw.sum() * 0.0
            lcls = raw.sum() * 0.0
        lobj = self.bce(box[..., 4].reshape(-1), tobj)
        total = (self.w_box * lbox + self.w_obj * lobj + self.w_cls * lcls) * bs
        return total, {"box": float(lbox.detach()), "obj": float(lobj.detach()), "cls": float(lcls.detach())}
