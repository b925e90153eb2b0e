"""The dense HeLiOS core: one scan's features through the network, every map an input tensor.

``DenseCore(model)`` shares the parameters of a HeliosNet and computes its descriptor from the maps
layout v1 (``layout.py``) with dense, export-friendly operations only: each sparse conv a row
gather and one GEMM, each attention branch a per-query key table with a softmax over S slots, the
aggregator on the scan's N stride-4 voxels. Eager ``DenseCore`` equals ``model`` to float32
rounding; ``export_onnx`` writes it as ONNX (dynamic voxel counts and window widths).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from helios_lpr.deploy.layout import input_names
from helios_lpr.deploy.numpy_maps import LEVELS, MAPS_LAYOUT, TOP_DOWN
from helios_lpr.model.attention import LocalSphericalAttention, RelativePositionTables
from helios_lpr.model.backbone import ResidualBlock, SparseAttention
from helios_lpr.model.segment import Segments
from helios_lpr.model.sparse import gather_rows
from helios_lpr.model.windows import RPE_BINS


def _conv(feats: Tensor, weight: Tensor, nbr: Tensor) -> Tensor:
    """(N_in, C_in), (K, C_in, C_out), (N_out, K) rows (N_in = none) -> (N_out, C_out)."""
    padded = torch.cat([feats, feats.new_zeros(1, feats.shape[1])])  # zero row for absent ones
    cols = gather_rows(padded, nbr).reshape(nbr.shape[0], -1)  # (N_out, K C_in)
    return cols @ weight.reshape(-1, weight.shape[2])


def _bn_relu(bn: nn.Module, x: Tensor, relu: bool = True) -> Tensor:
    """BN (an Identity where ``fuse_for_inference`` folded it into the conv), then ReLU."""
    if not isinstance(bn, nn.Identity):
        x = nn.BatchNorm1d.forward(bn, x)
    return torch.relu(x) if relu else x


def _conv_of(conv: nn.Module, feats: Tensor, nbr: Tensor | None = None) -> Tensor:
    """A SparseConv's product through its table (``nbr``; None for a 1x1 conv), plus its bias
    where a BN was folded in."""
    out = feats @ conv.weight[0] if nbr is None else _conv(feats, conv.weight, nbr)
    return out if conv.bias is None else out + conv.bias


def _branch(
    q: Tensor, k: Tensor, v: Tensor, tables: RelativePositionTables, keys, mask, rows
) -> Tensor:
    """(N, h, d) scaled q, k, v; (N, S) keys and mask; (N, S, 3) flat rows -> (N, h, d)."""
    n, h, _ = q.shape
    s = keys.shape[1]
    tq, tk, tv = (tables.flat(t) for t in (tables.query, tables.key, tables.value))  # (3L, h, d)
    kk, vv = gather_rows(k, keys), gather_rows(v, keys)  # (N, S, h, d)
    # products as MatMul / Mul + ReduceSum rather than Einsum: onnxruntime's CPU Einsum cost 20 %
    # of the core's kernel time (measured)
    score = (kk * q[:, None]).sum(-1)  # (N, S, h)
    flat_rows = rows.reshape(n, 1, s * 3).expand(n, h, s * 3)
    q_table = _per_head(q, tq)  # (N, h, 3L)
    bias_q = q_table.gather(2, flat_rows).reshape(n, h, s, 3).sum(-1).transpose(1, 2)  # (N,S,h)
    k_table = gather_rows(_per_head(k, tk), keys)  # (N, S, h, 3L)
    key_rows = rows[:, :, None, :].expand(n, s, h, 3)
    bias_k = k_table.gather(3, key_rows).sum(-1)  # (N, S, h)
    score = (score + bias_q + bias_k).masked_fill(~mask[:, :, None], -torch.inf)
    p = torch.softmax(score, dim=1)  # over the S keys
    values = vv + gather_rows(tv, rows).sum(2)  # (N, S, h, d): v_j + sum_a Tv[r_a(i, j), a]
    return (p[..., None] * values).sum(1)  # (N, h, d)


def _per_head(x: Tensor, table: Tensor) -> Tensor:
    """(N, h, d) features, (L, h, d) table -> (N, h, L) products x_i . T[l] per head."""
    return torch.matmul(x.transpose(0, 1), table.permute(1, 2, 0)).transpose(0, 1)


def _attention(
    module: LocalSphericalAttention, x: Tensor, level_maps: tuple, stride: int
) -> Tensor:
    """Cubic heads, then spherical heads, then the projection: (N, C) -> (N, C).

    Where the cubic windows hold one voxel by construction (4 m windows from stride 4 on), the
    cubic heads' output is v + the zero offset's value rows and their q and k are not projected,
    as in eager inference (its cubic maps inputs go unused then)."""
    n, c = x.shape[0], module.channels  # x: (N, C), or (N, C_l) with a lateral conv folded in
    d, h = module.head_dim, module.cubic_heads
    cubic, spherical = level_maps[:3], level_maps[3:]
    if module.cubic_windows(stride).one_voxel_each:
        v = module.project_v(x).reshape(n, -1, d)  # (N, heads, d)
        spherical_heads = slice(h, h + module.spherical_heads)
        qk = module.project_qk(x, spherical_heads).reshape(n, 2, -1, d)
        zero = module.cubic_rpe.value[RPE_BINS - 1].sum(0)  # (h, d): rows 23 of the 3 axes
        out = [
            v[:, :h] + zero,
            _branch(qk[:, 0] * module.scale, qk[:, 1], v[:, h:], module.spherical_rpe, *spherical),
        ]
    else:
        qkv = F.linear(x, module.qkv.weight, module.qkv.bias).reshape(n, 3, -1, d)
        q, k, v = qkv[:, 0] * module.scale, qkv[:, 1], qkv[:, 2]
        out = [
            _branch(q[:, :h], k[:, :h], v[:, :h], module.cubic_rpe, *cubic),
            _branch(q[:, h:], k[:, h:], v[:, h:], module.spherical_rpe, *spherical),
        ]
    return F.linear(torch.cat(out, 1).reshape(n, c), module.proj.weight, module.proj.bias)


def _mixer(mixer: nn.Module | None, x: Tensor, level_maps: tuple, stride: int) -> Tensor:
    if mixer is None:
        return x
    out = _attention(mixer.attention, x, level_maps, stride)
    return x + out if mixer.residual else out


def _block(
    block: ResidualBlock, x: Tensor, subm: Tensor, level_maps: tuple, stride: int
) -> Tensor:
    out = _bn_relu(block.norm1, _conv_of(block.conv1, x, subm))
    out = _bn_relu(block.norm2, _conv_of(block.conv2, out, subm), relu=False)
    out = _mixer(block.mixer, out, level_maps, stride)
    residual = x
    if block.shortcut is not None:
        residual = _bn_relu(block.shortcut[1], _conv_of(block.shortcut[0], x), relu=False)
    return torch.relu(out + residual)


def check_exportable(model: nn.Module) -> None:
    """Raise ValueError unless ``model`` is a HeLiOS network the dense core reproduces."""
    backbone = getattr(model, "backbone", None)
    if backbone is None or getattr(backbone, "block", None) != "sphereformer":
        raise ValueError("the dense core exports HeLiOS networks (sphereformer blocks) only")
    if len(backbone.down) != LEVELS or len(backbone.up) != TOP_DOWN:
        raise ValueError(f"the dense core needs {LEVELS} levels and {TOP_DOWN} top-down levels")
    for module in model.modules():
        if isinstance(module, LocalSphericalAttention):
            if module.cubic_rpe is None or module.spherical_rpe.value is None:
                raise ValueError("the dense core needs the query, key and value RPE tables")
        if isinstance(module, ResidualBlock) and not isinstance(module.mixer, SparseAttention):
            raise ValueError("the dense core needs attention in every block")
    if backbone.stem[0].kernel_size != 5 or any(len(b) != 1 for b in backbone.blocks):
        raise ValueError("the dense core needs a k5 stem and one block per level")


class DenseCore(nn.Module):
    """forward(*maps arrays of layout v1, in ``input_names()`` order) -> (1, D) descriptor."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        check_exportable(model)
        self.model = model.eval()

    def forward(self, *inputs: Tensor) -> Tensor:
        named = dict(zip(input_names(), inputs, strict=True))
        bb = self.model.backbone
        attention_maps = [
            tuple(named[f"{kind}_{part}{level}"] for kind in ("cubic", "spherical")
                  for part in ("keys", "mask", "rows"))
            for level in range(LEVELS)
        ]  # fmt: skip
        x = _bn_relu(bb.stem[1], _conv_of(bb.stem[0], named["voxel_feats"], named["stem"]))
        levels = []
        for level, (down, block) in enumerate(zip(bb.down, bb.blocks, strict=True)):
            x = _bn_relu(down[1], _conv_of(down[0], x, named[f"down{level}"]))
            x = _block(block[0], x, named[f"subm{level}"], attention_maps[level], 2 ** (level + 1))
            levels.append(x)
        if not isinstance(bb.top, nn.Identity):  # folded into up[0] by fuse_for_inference
            x = x @ bb.top.weight[0]
        for i, (up, lateral) in enumerate(zip(bb.up, bb.laterals, strict=True)):
            source = LEVELS - 2 - i
            side = levels[source]
            x = _conv(x, up.weight, named[f"up{i}"])
            if len(lateral) == 2:  # the 1x1 conv, then attention (fused: the conv is in its qkv)
                side = _conv_of(lateral[0], side)
            x = x + _mixer(lateral[-1], side, attention_maps[source], 2 ** (source + 1))
        return self._aggregate(x)

    def _aggregate(self, feats: Tensor) -> Tensor:
        """One scan's (N, C) stride-4 features -> (1, D), through the model's aggregator."""
        n = feats.shape[0]
        rows = torch.arange(n, device=feats.device)
        counts = torch.full((1,), n, dtype=torch.int64, device=feats.device)
        mask = torch.ones(1, n, dtype=torch.bool, device=feats.device)
        segments = Segments(counts, rows, rows, mask, n, [])
        batch = torch.zeros(n, dtype=torch.int64, device=feats.device)
        return self.model.aggregator(feats, batch, 1, segments=segments)


def export_onnx(
    model: nn.Module, example: dict, path: str | Path, metadata: dict[str, str]
) -> Path:
    """Write ``DenseCore(model)`` as ONNX, traced on ``example`` (layout v1 arrays of one scan),
    with dynamic voxel counts and window widths; ``metadata`` joins the model's properties."""
    import onnx

    core = DenseCore(model).eval()  # the wrapper too: torch.onnx warns of a training-mode export
    names = input_names()
    tensors = tuple(torch.from_numpy(example[name]) for name in names)
    # the output level has more voxels than clusters (the authors' SALAD pads smaller scans)
    low = {4: getattr(model.aggregator, "clusters", 1) + 1}
    dims = {f"n{s}": torch.export.Dim(f"n{s}", min=low.get(s, 2)) for s in (1, 2, 4, 8, 16)}
    stride_of = {"voxel_feats": 1, "stem": 1, "up0": 8, "up1": 4}
    stride_of.update({f"down{lv}": 2 ** (lv + 1) for lv in range(LEVELS)})
    stride_of.update({f"subm{lv}": 2 ** (lv + 1) for lv in range(LEVELS)})
    shapes = []
    for name in names:
        if name in stride_of:
            shapes.append({0: dims[f"n{stride_of[name]}"]})
            continue
        level, kind = int(name[-1]), name.split("_")[0]
        width = torch.export.Dim(f"s_{kind}{level}", min=1)
        shapes.append({0: dims[f"n{2 ** (level + 1)}"], 1: width})
    with torch.no_grad():
        program = torch.onnx.export(
            core, tensors, input_names=names, output_names=["descriptor"],
            dynamic_shapes=(tuple(shapes),), dynamo=True, verbose=False,
        )  # fmt: skip
    proto = program.model_proto
    for key, value in {**metadata, "maps_layout": MAPS_LAYOUT}.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    path = Path(path)
    onnx.save(proto, str(path))
    return path
