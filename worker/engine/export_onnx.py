"""Export the per-segment query to ONNX, written node by node so the graph is exactly the model's math and its
weights stay where the bundle keeps them: every initializer is external data pointing into the WGHT section."""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from nbvh.client.bundle import ModelHeader
from nbvh.client.bundle import format as fmt

OPSET = 18
IR_VERSION = 8
"""The ModelProto IR version that goes with opset 18. Not the onnx package's own (14 with onnx 1.23): the graph uses
nothing past IR 8, and engines that read only up to some IR version (onnxruntime-web 1.31: 13) then accept it."""
WEIGHTS_LOCATION = "nbvh:WGHT"
"""external_data location of every initializer: the bundle's WGHT section (offsets are relative to it)."""
INPUTS = ("entry", "exit")
OUTPUTS = ("visibility", "depth", "normal", "albedo")


ONNX_TYPES = {fmt.DTYPE_FP16: TensorProto.FLOAT16, fmt.DTYPE_INT8: TensorProto.INT8, fmt.DTYPE_FP32: TensorProto.FLOAT}
NUMPY_OF_ONNX = {TensorProto.FLOAT16: np.float16, TensorProto.INT8: np.int8, TensorProto.FLOAT: np.float32}


def tensor_names(model: ModelHeader) -> list[str]:
    return model.tensor_names()


def _external(name: str, rows: int, cols: int, offset: int, dtype: int) -> TensorProto:
    t = TensorProto()
    t.name = name
    t.data_type = ONNX_TYPES[dtype]
    t.dims.extend([rows, cols])
    t.data_location = TensorProto.EXTERNAL
    length = rows * cols * fmt.DTYPES[dtype].itemsize
    for key, value in (("location", WEIGHTS_LOCATION), ("offset", str(offset)), ("length", str(length))):
        entry = t.external_data.add()
        entry.key, entry.value = key, value
    return t


def build_graph(model: ModelHeader) -> onnx.ModelProto:
    """The ONNX graph for ``model``: (entry, exit) world-space chord points -> the four decoded heads."""
    grid = model.grid
    L, F, P = model.levels, model.features_per_level, model.points_per_segment
    consts: list[TensorProto] = []

    def const(name: str, value: np.ndarray) -> str:
        consts.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    res = np.array([g.resolution for g in grid], np.int64)
    const("along", np.linspace(0, 1, P, dtype=np.float32).reshape(1, P, 1))
    const("norm_min", model.norm_min.astype(np.float32))
    const("norm_extent", (model.norm_max - model.norm_min).astype(np.float32))
    const("zero", np.float32(0.0))
    const("one", np.float32(1.0))
    const("res_m1", (res - 1).astype(np.float32).reshape(1, L, 1))
    const("res_m2", (res - 2).astype(np.float32).reshape(1, L, 1))
    const("res_i", res.reshape(1, L, 1, 1))
    const("res_sq", (res * res).reshape(1, L, 1, 1))
    const("offset", np.array([g.entry_offset for g in grid], np.int64).reshape(1, L, 1))
    const("is_dense", np.array([g.dense for g in grid], bool).reshape(1, L, 1))
    corners = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], np.int64)
    const("corners", corners.reshape(1, 1, 8, 3))
    const("corner_sel", corners.astype(bool).reshape(1, 1, 8, 3))
    const("primes", np.array(fmt.HASH_PRIMES, np.int64).reshape(1, 1, 1, 3))
    const("mask", np.int64((1 << model.log2_table_size) - 1))
    if model.mlp_dtype == fmt.DTYPE_INT8:
        const("ax0", np.array([0], np.int64))
    const("ax1", np.array([1], np.int64))
    const("ax2", np.array([2], np.int64))
    const("ax_last", np.array([-1], np.int64))
    const("shape_points", np.array([-1, 1, 3], np.int64))
    const("shape_features", np.array([-1, P * L * F], np.int64))
    for i in range(3):
        const(f"idx{i}", np.array([i], np.int64))
    const("half", np.float32(0.5))
    const("normal_scale", np.float32(model.normal_scale))
    const("two", np.float32(2.0))
    const("tiny", np.float32(1e-12))
    heads = {"s_vis": (0, 1), "s_depth": (1, 2), "s_albedo": (5, 8)}
    if not model.point_normals:  # the chord network's normal head is used
        heads["s_normal"] = (2, 5)
    for name, (a, b) in heads.items():
        const(name + "_a", np.array([a], np.int64))
        const(name + "_b", np.array([b], np.int64))

    n = helper.make_node
    nodes = [
        n("Sub", ["exit", "entry"], ["seg"]),
        n("Unsqueeze", ["seg", "ax1"], ["seg3"]),
        n("Unsqueeze", ["entry", "ax1"], ["entry3"]),
        n("Mul", ["seg3", "along"], ["offs"]),
        n("Add", ["entry3", "offs"], ["points"]),  # (N, P, 3)
        n("Sub", ["points", "norm_min"], ["p_shift"]),
        n("Div", ["p_shift", "norm_extent"], ["x_raw"]),
        n("Clip", ["x_raw", "zero", "one"], ["x_clip"]),
        n("Reshape", ["x_clip", "shape_points"], ["x"]),  # (M, 1, 3)
    ]

    def grid_features(p: str, x: str) -> str:
        """Nodes of §7.2 for points ``x`` (M, 1, 3); returns the name of their features (M, L, F)."""
        nodes.extend(
            [
                n("Mul", [x, "res_m1"], [p + "pos"]),  # (M, L, 3)
                n("Floor", [p + "pos"], [p + "pos_floor"]),
                n("Min", [p + "pos_floor", "res_m2"], [p + "cell_hi"]),
                n("Max", [p + "cell_hi", "zero"], [p + "cell"]),
                n("Sub", [p + "pos", p + "cell"], [p + "frac"]),
                n("Cast", [p + "cell"], [p + "base"], to=TensorProto.INT64),
                n("Unsqueeze", [p + "base", "ax2"], [p + "base4"]),  # (M, L, 1, 3)
                n("Add", [p + "base4", "corners"], [p + "c"]),  # (M, L, 8, 3)
                n("Gather", [p + "c", "idx0"], [p + "cx"], axis=3),
                n("Gather", [p + "c", "idx1"], [p + "cy"], axis=3),
                n("Gather", [p + "c", "idx2"], [p + "cz"], axis=3),  # (M, L, 8, 1)
                n("Mul", [p + "cy", "res_i"], [p + "cy_r"]),
                n("Mul", [p + "cz", "res_sq"], [p + "cz_r"]),
                n("Add", [p + "cx", p + "cy_r"], [p + "d0"]),
                n("Add", [p + "d0", p + "cz_r"], [p + "dense_idx"]),
                n("Mul", [p + "c", "primes"], [p + "cp"]),
                n("Gather", [p + "cp", "idx0"], [p + "hx"], axis=3),
                n("Gather", [p + "cp", "idx1"], [p + "hy"], axis=3),
                n("Gather", [p + "cp", "idx2"], [p + "hz"], axis=3),
                n("BitwiseXor", [p + "hx", p + "hy"], [p + "h0"]),
                n("BitwiseXor", [p + "h0", p + "hz"], [p + "h1"]),
                n("BitwiseAnd", [p + "h1", "mask"], [p + "hash_idx"]),
                n("Squeeze", [p + "dense_idx", "ax_last"], [p + "dense3"]),
                n("Squeeze", [p + "hash_idx", "ax_last"], [p + "hash3"]),  # (M, L, 8)
                n("Where", ["is_dense", p + "dense3", p + "hash3"], [p + "local_idx"]),
                n("Add", [p + "local_idx", "offset"], [p + "index"]),
                n("Unsqueeze", [p + "frac", "ax2"], [p + "frac4"]),  # (M, L, 1, 3)
                n("Sub", ["one", p + "frac4"], [p + "frac4_inv"]),
                n("Where", ["corner_sel", p + "frac4", p + "frac4_inv"], [p + "w_axes"]),  # (M, L, 8, 3)
                n("ReduceProd", [p + "w_axes", "ax_last"], [p + "w"], keepdims=1),  # (M, L, 8, 1)
                n("Gather", ["grid_table", p + "index"], [p + "rows16"], axis=0),  # (M, L, 8, F)
                n("Cast", [p + "rows16"], [p + "rows"], to=TensorProto.FLOAT),
                n("Mul", [p + "rows", p + "w"], [p + "wrows"]),
                n("ReduceSum", [p + "wrows", "ax2"], [p + "feat"], keepdims=0),  # (M, L, F)
            ]
        )
        if model.grid_dtype != fmt.DTYPE_INT8:
            return p + "feat"
        # int8: interpolate the integers, then scale per level and feature
        nodes.append(n("Mul", [p + "feat", "grid_table_scale"], [p + "feat_q"]))
        return p + "feat_q"

    names = tensor_names(model)

    def mlp(h: str, first: int, count: int) -> str:
        """Bias-free ReLU layers ``first .. first + count - 1`` of the tensor table on ``h``; the last is linear."""
        for k in range(count):
            i = first + k
            layer = names[i]
            weight = f"{layer}_f"
            nodes.append(n("Cast", [layer], [weight], to=TensorProto.FLOAT))
            if model.mlp_dtype == fmt.DTYPE_INT8:  # this layer's rows of the scale column
                rows = model.scale_rows(i)
                const(f"rows_from_{layer}", np.array([rows.start], np.int64))
                const(f"rows_to_{layer}", np.array([rows.stop], np.int64))
                nodes.append(
                    n("Slice", ["layer_scales", f"rows_from_{layer}", f"rows_to_{layer}", "ax0"], [f"{layer}_scale"])
                )
                nodes.append(n("Mul", [weight, f"{layer}_scale"], [f"{layer}_dq"]))
                weight = f"{layer}_dq"
            nodes.append(n("Gemm", [h, weight], [f"{layer}_out"], transB=1))
            if k < count - 1:
                nodes.append(n("Relu", [f"{layer}_out"], [f"{layer}_act"]))
                h = f"{layer}_act"
            else:
                h = f"{layer}_out"
        return h

    def decode_normal(p: str, ns: str, out: str) -> None:
        """§7.4: the linearised sigmoid ``ns`` (N, 3) -> unit normal ``out``."""
        nodes.extend(
            [
                n("Sub", [ns, "half"], [p + "nc"]),
                n("Mul", [p + "nc", "normal_scale"], [p + "nl"]),
                n("Add", [p + "nl", "half"], [p + "n01_raw"]),
                n("Clip", [p + "n01_raw", "zero", "one"], [p + "n01"]),
                n("Mul", [p + "n01", "two"], [p + "n2"]),
                n("Sub", [p + "n2", "one"], [p + "nv"]),
                n("Mul", [p + "nv", p + "nv"], [p + "nsq"]),
                n("ReduceSum", [p + "nsq", "ax1"], [p + "nsum"], keepdims=1),
                n("Sqrt", [p + "nsum"], [p + "nlen"]),
                n("Max", [p + "nlen", "tiny"], [p + "nlen_safe"]),
                n("Div", [p + "nv", p + "nlen_safe"], [out]),
            ]
        )

    feat = grid_features("", "x")
    nodes.append(n("Reshape", [feat, "shape_features"], ["h0_in"]))  # (N, P*L*F)
    chord_layers = model.mlp_hidden_layers + 1
    h = mlp("h0_in", 1, chord_layers)
    nodes += [
        n("Sigmoid", [h], ["s"]),
        n("Slice", ["s", "s_vis_a", "s_vis_b", "ax1"], ["visibility"]),
        n("Slice", ["s", "s_depth_a", "s_depth_b", "ax1"], ["depth"]),
        n("Slice", ["s", "s_albedo_a", "s_albedo_b", "ax1"], ["albedo"]),
    ]
    if not model.point_normals:
        nodes.append(n("Slice", ["s", "s_normal_a", "s_normal_b", "ax1"], ["ns"]))
        decode_normal("", "ns", "normal")
    else:  # §7.5: the point-normal MLP at the predicted hit point
        const("depth_epsilon", np.float32(model.depth_epsilon))
        const("shape_point", np.array([-1, 1, 3], np.int64))
        nodes += [
            n("Mul", ["seg", "seg"], ["seg_sq"]),
            n("ReduceSum", ["seg_sq", "ax1"], ["seg_len_sq"], keepdims=1),
            n("Sqrt", ["seg_len_sq"], ["seg_len"]),  # (N, 1)
            n("Max", ["seg_len", "tiny"], ["seg_len_safe"]),
            n("Add", ["seg_len", "depth_epsilon"], ["seg_len_eps"]),
            n("Mul", ["depth", "seg_len_eps"], ["hit_dist"]),
            n("Div", ["hit_dist", "seg_len_safe"], ["hit_frac"]),
            n("Mul", ["seg", "hit_frac"], ["hit_offs"]),
            n("Add", ["entry", "hit_offs"], ["hit"]),  # (N, 3) world space
            n("Sub", ["hit", "norm_min"], ["hit_shift"]),
            n("Div", ["hit_shift", "norm_extent"], ["hit_raw"]),
            n("Clip", ["hit_raw", "zero", "one"], ["hit_clip"]),
            n("Reshape", ["hit_clip", "shape_point"], ["hit_x"]),  # (N, 1, 3)
        ]
        point_feat = grid_features("pn_", "hit_x")
        const("shape_point_features", np.array([-1, L * F], np.int64))
        nodes.append(n("Reshape", [point_feat, "shape_point_features"], ["pn_in"]))  # (N, L*F)
        z = mlp("pn_in", 1 + chord_layers, len(model.normal_layer_shapes()))
        nodes.append(n("Sigmoid", [z], ["pn_s"]))
        decode_normal("pn_", "pn_s", "normal")
    weights = [_external(name, t.rows, t.cols, t.offset, t.dtype) for name, t in zip(names, model.tensors)]
    f32 = TensorProto.FLOAT
    graph = helper.make_graph(
        nodes,
        "nbvh_segment_query",
        [helper.make_tensor_value_info(name, f32, ["N", 3]) for name in INPUTS],
        [
            helper.make_tensor_value_info("visibility", f32, ["N", 1]),
            helper.make_tensor_value_info("depth", f32, ["N", 1]),
            helper.make_tensor_value_info("normal", f32, ["N", 3]),
            helper.make_tensor_value_info("albedo", f32, ["N", 3]),
        ],
        initializer=weights + consts,
    )
    _compact_names(graph, keep=set(INPUTS) | set(OUTPUTS) | set(names))
    proto = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="nbvh", ir_version=IR_VERSION
    )
    proto.doc_string = (
        "N-BVH per-segment query. Initializers with external location 'nbvh:WGHT' live in the "
        "bundle's WGHT section at the given byte offsets."
    )
    return proto


def _short(i: int) -> str:
    digits = "0123456789abcdefghijklmnopqrstuvwxyz"
    out = ""
    while True:
        i, r = divmod(i, 36)
        out = digits[r] + out
        if i == 0:
            return "_" + out


def _compact_names(graph: onnx.GraphProto, keep: set[str]) -> None:
    """Rename every intermediate value and inline constant to a short id: the graph is part of the bundle's bytes
    (names were a third of its 9.3 kB with point normals). Inputs, outputs and the weight initializers, which the
    format names, keep their names."""
    mapping: dict[str, str] = {}

    def rename(name: str) -> str:
        if not name or name in keep:
            return name
        if name not in mapping:
            mapping[name] = _short(len(mapping))
        return mapping[name]

    for init in graph.initializer:
        init.name = rename(init.name)
    for node in graph.node:
        node.input[:] = [rename(x) for x in node.input]
        node.output[:] = [rename(x) for x in node.output]


def check_graph(proto: onnx.ModelProto, tensors: list[np.ndarray]) -> None:
    """Run the ONNX checker (with shape inference) on a copy whose external weights are inlined."""
    inlined = onnx.ModelProto()
    inlined.CopyFrom(proto)
    by_name = dict(zip([t.name for t in proto.graph.initializer if t.data_location == TensorProto.EXTERNAL], tensors))
    for init in inlined.graph.initializer:
        if init.name in by_name:
            del init.external_data[:]
            init.data_location = TensorProto.DEFAULT
            init.raw_data = np.ascontiguousarray(by_name[init.name], NUMPY_OF_ONNX[init.data_type]).tobytes()
    onnx.checker.check_model(inlined, full_check=True)
