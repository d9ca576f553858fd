"""Arithmetic cost of the ONNX graphs and the machine's measured matmul peak, for the latency
benchmark's "how far from the limit" row.

Counted: multiply-adds (MACs) of Conv, ConvTranspose, MatMul, Gemm, Einsum and their integer /
quantised forms; GridSample as GRID_SAMPLE_FLOPS flops per output element (bilinear: four taps
and their weights). Elementwise ops, normalisations and reductions are not counted (a few % of
these graphs). FLOPs = 2 x MACs + the GridSample flops. Shapes come from onnx shape inference at
batch 1; where it leaves a shape open (dynamic Reshape targets), from onnxruntime's symbolic shape
inference.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

GRID_SAMPLE_FLOPS = 8
# op -> (index of the data input, index of the weight / second input)
_CONV_OPS = {"Conv": (0, 1), "ConvInteger": (0, 1), "QLinearConv": (0, 3)}
_MATMUL_OPS = {"MatMul": (0, 1), "MatMulInteger": (0, 1), "QLinearMatMul": (0, 3)}


@dataclass(frozen=True)
class GraphCost:
    """macs: multiply-adds at batch 1; other_flops: the GridSample flops; by_op: op type -> flops."""

    macs: int
    other_flops: int
    by_op: dict

    @property
    def flops(self) -> int:
        return 2 * self.macs + self.other_flops


def _dims(value_info) -> list[int | None]:
    return [d.dim_value if d.HasField("dim_value") else None for d in value_info.type.tensor_type.shape.dim]


def _batch_one(model):
    """A copy of model whose graph inputs have batch (first) dimension 1 where it is symbolic."""
    import onnx

    m = onnx.ModelProto()
    m.CopyFrom(model)
    inits = {t.name for t in m.graph.initializer}
    for inp in m.graph.input:
        if inp.name in inits:
            continue
        dims = inp.type.tensor_type.shape.dim
        if len(dims) and not dims[0].HasField("dim_value"):
            dims[0].Clear()
            dims[0].dim_value = 1
    return m


def _inferred_shapes(model) -> dict[str, list[int | None]]:
    from onnx import shape_inference

    m = shape_inference.infer_shapes(model, data_prop=True)
    g = m.graph
    shapes = {t.name: list(t.dims) for t in g.initializer}
    for v in list(g.input) + list(g.value_info) + list(g.output):
        shapes.setdefault(v.name, _dims(v))
    return shapes


def _symbolic_shapes(model) -> dict[str, list[int | None]]:
    """Shapes from onnxruntime's symbolic shape inference (it follows Shape -> Gather -> Concat
    -> Reshape chains that onnx's own inference leaves open)."""
    from onnxruntime.tools.symbolic_shape_infer import SymbolicShapeInference

    m = SymbolicShapeInference.infer_shapes(model, auto_merge=True)
    return {v.name: _dims(v) for v in list(m.graph.value_info) + list(m.graph.output)}


def _einsum_macs(equation: str, shapes: list[list[int]]) -> int:
    """Product of the sizes of every index letter, once per extra operand ('...' expanded)."""
    lhs = equation.replace(" ", "").split("->")[0].split(",")
    sizes: dict[str, int] = {}
    for term, shape in zip(lhs, shapes):
        if "..." in term:
            k = len(shape) - (len(term) - 3)
            term = term.replace("...", "".join(chr(0x391 + i) for i in range(k)))  # stand-in letters
        for letter, n in zip(term, shape):
            sizes[letter] = max(sizes.get(letter, 1), int(n))
    return int(np.prod(list(sizes.values()), dtype=np.int64)) * max(len(lhs) - 1, 1)


def _node_cost(node, shape) -> tuple[int, int]:
    """-> (MACs, other flops) of one node; shape(name) -> list of ints."""
    op = node.op_type
    if op in _CONV_OPS:
        _, w = _CONV_OPS[op]
        return int(np.prod(shape(node.output[0]), dtype=np.int64) * np.prod(shape(node.input[w])[1:], dtype=np.int64)), 0
    if op == "ConvTranspose":
        return int(np.prod(shape(node.input[0]), dtype=np.int64) * np.prod(shape(node.input[1])[1:], dtype=np.int64)), 0
    if op in _MATMUL_OPS:
        a, _ = _MATMUL_OPS[op]
        return int(np.prod(shape(node.output[0]), dtype=np.int64) * shape(node.input[a])[-1]), 0
    if op == "Gemm":
        trans_a = next((at.i for at in node.attribute if at.name == "transA"), 0)
        a = shape(node.input[0])
        return int(np.prod(shape(node.output[0]), dtype=np.int64) * (a[0] if trans_a else a[1])), 0
    if op == "Einsum":
        eq = next(at.s.decode() for at in node.attribute if at.name == "equation")
        return _einsum_macs(eq, [shape(x) for x in node.input]), 0
    if op == "GridSample":
        return 0, GRID_SAMPLE_FLOPS * int(np.prod(shape(node.output[0]), dtype=np.int64))
    return 0, 0


COUNTED_OPS = tuple(_CONV_OPS) + ("ConvTranspose",) + tuple(_MATMUL_OPS) + ("Gemm", "Einsum", "GridSample")


def graph_cost(model) -> GraphCost:
    """model: an onnx.ModelProto or a path to a .onnx file -> its GraphCost at batch 1."""
    import onnx

    if isinstance(model, (str, Path)):
        model = onnx.load(str(model))
    model = _batch_one(model)
    shapes = _inferred_shapes(model)
    nodes = [n for n in model.graph.node if n.op_type in COUNTED_OPS]
    names = {x for n in nodes for x in list(n.input) + list(n.output) if x}
    if any(shapes.get(x) is None or None in shapes[x] for x in names):
        shapes = {**shapes, **_symbolic_shapes(model)}
    unknown = sorted(x for x in names if shapes.get(x) is None or None in shapes[x])
    if unknown:
        raise ValueError(f"graph_cost: shapes of {unknown[:5]} cannot be inferred; export the graph with static shapes")
    macs = other = 0
    by_op: dict[str, int] = {}
    for n in nodes:
        m, o = _node_cost(n, lambda x: [int(d) for d in shapes[x]])
        macs, other = macs + m, other + o
        by_op[n.op_type] = by_op.get(n.op_type, 0) + 2 * m + o
    return GraphCost(macs, other, by_op)


def numpy_matmul_peak_gflops(n: int = 2048, repeats: int = 5) -> float:
    """Best-of-repeats GFLOP/s of a float32 (n, n) @ (n, n) numpy matmul (2 n^3 flops), all of
    BLAS's threads."""
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((n, n), dtype=np.float32), rng.standard_normal((n, n), dtype=np.float32)
    a @ b  # warm-up: BLAS thread start, page faults
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e9
