//! A small builder of ONNX graphs over `onnx-protobuf`'s messages: named values with
//! their static channel and spatial sizes, weights as initializers, one method per
//! operator the networks use.

use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::nn::pool::MaxPool2d;
use onnx_protobuf::attribute_proto::AttributeType;
use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::tensor_shape_proto::Dimension;
use onnx_protobuf::type_proto::{Tensor as TensorType, Value as TypeValue};
use onnx_protobuf::{AttributeProto, GraphProto, NodeProto, TensorProto, TensorShapeProto, TypeProto, ValueInfoProto};

/// The name of the symbolic batch dimension of every input and output.
pub const BATCH_DIM: &str = "batch";

/// A value of the graph: its name and its shape after the batch axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Value {
    /// The value's name in the graph.
    pub name: String,
    /// Its sizes after the batch axis (channels, height, width for images).
    pub dims: Vec<usize>,
}

impl Value {
    /// Channels of an image value `[batch, C, H, W]`.
    pub fn channels(&self) -> usize {
        self.dims[0]
    }

    /// `[H, W]` of an image value.
    pub fn size(&self) -> [usize; 2] {
        [self.dims[1], self.dims[2]]
    }
}

/// A graph under construction.
#[derive(Default)]
pub struct GraphBuilder {
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    next_id: usize,
}

impl GraphBuilder {
    /// A graph input of float32 `[batch, dims...]`.
    pub fn input(&mut self, name: &str, dims: &[usize]) -> Value {
        self.inputs.push(value_info(name, dims));
        Value { name: name.to_string(), dims: dims.to_vec() }
    }

    /// Marks `value` as a graph output under `name` (an Identity node renames it).
    pub fn output(&mut self, value: &Value, name: &str) {
        let node = node("Identity", &[&value.name], name, vec![]);
        self.nodes.push(node);
        self.outputs.push(value_info(name, &value.dims));
    }

    /// The finished graph.
    pub fn finish(self, name: &str, doc: &str) -> GraphProto {
        let mut graph = GraphProto::new();
        graph.name = name.to_string();
        graph.doc_string = doc.to_string();
        graph.node = self.nodes;
        graph.initializer = self.initializers;
        graph.input = self.inputs;
        graph.output = self.outputs;
        graph
    }

    fn fresh(&mut self, hint: &str) -> String {
        self.next_id += 1;
        format!("{hint}_{}", self.next_id)
    }

    /// A float32 initializer of shape `dims`.
    pub fn constant_f32(&mut self, hint: &str, dims: &[usize], data: &[f32]) -> String {
        debug_assert_eq!(dims.iter().product::<usize>(), data.len());
        let name = self.fresh(hint);
        let mut t = TensorProto::new();
        t.name = name.clone();
        t.data_type = DataType::FLOAT as i32;
        t.dims = dims.iter().map(|&d| d as i64).collect();
        t.raw_data = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(t);
        name
    }

    /// An int64 initializer of shape `[data.len()]`.
    pub fn constant_i64(&mut self, hint: &str, data: &[i64]) -> String {
        let name = self.fresh(hint);
        let mut t = TensorProto::new();
        t.name = name.clone();
        t.data_type = DataType::INT64 as i32;
        t.dims = vec![data.len() as i64];
        t.raw_data = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(t);
        name
    }

    /// Adds a node with one output named after `hint`; returns that output's name.
    fn push(&mut self, op: &str, inputs: &[&str], hint: &str, attributes: Vec<AttributeProto>) -> String {
        let out = self.fresh(hint);
        self.nodes.push(node(op, inputs, &out, attributes));
        out
    }

    /// `Conv` with `conv`'s weight, bias, stride, padding, dilation and groups.
    ///
    /// `Same` padding (EfficientNet-Lite0's stride-2 convolutions) is written as the
    /// explicit pads it gives for `x`'s size (TensorFlow's: the remainder after).
    pub fn conv(&mut self, hint: &str, conv: &Conv2d, x: &Value) -> Value {
        let weight_dims = conv.weight.dims();
        let weight: Vec<f32> = conv.weight.val().into_data().convert::<f32>().try_into_vec::<f32>().expect("float weights");
        let w = self.constant_f32(&format!("{hint}.weight"), &weight_dims, &weight);
        let mut inputs = vec![x.name.clone(), w];
        if let Some(bias) = &conv.bias {
            let b: Vec<f32> = bias.val().into_data().convert::<f32>().try_into_vec::<f32>().expect("float bias");
            inputs.push(self.constant_f32(&format!("{hint}.bias"), &[b.len()], &b));
        }
        let padding = match conv.padding {
            PaddingConfig2d::Same => same_padding(conv.kernel_size, conv.stride, x.size()),
            ref p => explicit_padding(p),
        };
        let window = Window { kernel: conv.kernel_size, stride: conv.stride, padding, dilation: conv.dilation };
        let mut attributes = window.attributes();
        attributes.push(int("group", conv.groups as i64));
        let refs: Vec<&str> = inputs.iter().map(String::as_str).collect();
        let name = self.push("Conv", &refs, hint, attributes);
        let [h, w] = window.output_size(x.size(), false);
        Value { name, dims: vec![weight_dims[0], h, w] }
    }

    /// `MaxPool` with `pool`'s kernel, stride and padding (padding never wins the max).
    pub fn max_pool(&mut self, hint: &str, pool: &MaxPool2d, x: &Value) -> Value {
        let window =
            Window { kernel: pool.kernel_size, stride: pool.stride, padding: explicit_padding(&pool.padding), dilation: pool.dilation };
        let mut attributes = window.attributes();
        attributes.push(int("ceil_mode", pool.ceil_mode as i64));
        let name = self.push("MaxPool", &[&x.name], hint, attributes);
        let [h, w] = window.output_size(x.size(), pool.ceil_mode);
        Value { name, dims: vec![x.channels(), h, w] }
    }

    /// `Clip(x, 0, 6)`: ReLU6.
    pub fn relu6(&mut self, x: &Value) -> Value {
        let (lo, hi) = (self.constant_f32("relu6_min", &[], &[0.0]), self.constant_f32("relu6_max", &[], &[6.0]));
        let name = self.push("Clip", &[&x.name, &lo, &hi], "relu6", vec![]);
        Value { name, dims: x.dims.clone() }
    }

    /// An element-wise operator of one input (`Relu`, `Sigmoid`, `Reciprocal`).
    pub fn unary(&mut self, op: &str, x: &Value) -> Value {
        let name = self.push(op, &[&x.name], &op.to_lowercase(), vec![]);
        Value { name, dims: x.dims.clone() }
    }

    /// An element-wise operator of two inputs of the same shape (`Add`).
    pub fn binary(&mut self, op: &str, a: &Value, b: &Value) -> Value {
        assert_eq!(a.dims, b.dims, "{op} of different shapes");
        let name = self.push(op, &[&a.name, &b.name], &op.to_lowercase(), vec![]);
        Value { name, dims: a.dims.clone() }
    }

    /// `op(x, constant)` with a float constant of shape `dims` broadcast over `x`
    /// (`Mul`, `Add`, `Sub`, `Div`).
    pub fn with_constant(&mut self, op: &str, x: &Value, dims: &[usize], constant: &[f32]) -> Value {
        let c = self.constant_f32(&format!("{}_constant", op.to_lowercase()), dims, constant);
        let name = self.push(op, &[&x.name, &c], &op.to_lowercase(), vec![]);
        Value { name, dims: x.dims.clone() }
    }

    /// `Concat` of image values on the channel axis.
    pub fn concat_channels(&mut self, parts: &[&Value]) -> Value {
        let names: Vec<&str> = parts.iter().map(|v| v.name.as_str()).collect();
        let name = self.push("Concat", &names, "concat", vec![int("axis", 1)]);
        for p in parts {
            assert_eq!(p.size(), parts[0].size(), "Concat of different sizes");
        }
        let mut dims = parts[0].dims.clone();
        dims[0] = parts.iter().map(|v| v.channels()).sum();
        Value { name, dims }
    }

    /// Nearest-neighbour resize to `size`, source index `floor(dst * in / out)` on each
    /// axis (burn's and PyTorch's `nearest`): nothing where the sizes agree, a `Slice`
    /// where that map is a prefix of the identity (one row or column dropped), a
    /// `Resize` by 2 (`asymmetric`, `floor`) and a `Slice` where it is a prefix of
    /// `dst / 2`, and a `Gather` of the map's indices on each axis otherwise.
    pub fn resize_nearest(&mut self, x: &Value, size: [usize; 2]) -> Value {
        let from = x.size();
        if from == size {
            return x.clone();
        }
        let maps = [nearest_index_map(from[0], size[0]), nearest_index_map(from[1], size[1])];
        let prefix_of = |map: &[usize], f: fn(usize) -> usize| map.iter().enumerate().all(|(o, &i)| i == f(o));
        if maps.iter().all(|m| prefix_of(m, |o| o)) {
            return self.crop(x, size);
        }
        if maps.iter().all(|m| prefix_of(m, |o| o / 2)) {
            let scales = self.constant_f32("scales", &[4], &[1.0, 1.0, 2.0, 2.0]);
            let attributes =
                vec![string("mode", "nearest"), string("coordinate_transformation_mode", "asymmetric"), string("nearest_mode", "floor")];
            let name = self.push("Resize", &[&x.name, "", &scales], "upsample", attributes);
            let up = Value { name, dims: vec![x.channels(), 2 * from[0], 2 * from[1]] };
            return self.crop(&up, size);
        }
        let mut y = x.clone();
        for (axis, map) in maps.iter().enumerate() {
            if y.size()[axis] == map.len() && prefix_of(map, |o| o) {
                continue;
            }
            let indices: Vec<i64> = map.iter().map(|&i| i as i64).collect();
            let idx = self.constant_i64("indices", &indices);
            let name = self.push("Gather", &[&y.name, &idx], "gather", vec![int("axis", axis as i64 + 2)]);
            let mut dims = y.dims.clone();
            dims[axis + 1] = map.len();
            y = Value { name, dims };
        }
        y
    }

    /// The top-left `size` of an image value (`Slice`; nothing where it is that size).
    fn crop(&mut self, x: &Value, size: [usize; 2]) -> Value {
        if x.size() == size {
            return x.clone();
        }
        let starts = self.constant_i64("starts", &[0, 0]);
        let ends = self.constant_i64("ends", &[size[0] as i64, size[1] as i64]);
        let axes = self.constant_i64("axes", &[2, 3]);
        let name = self.push("Slice", &[&x.name, &starts, &ends, &axes], "crop", vec![]);
        Value { name, dims: vec![x.channels(), size[0], size[1]] }
    }

    /// `Gather` along axis `1 + axis` (an axis after the batch one) of `indices`.
    pub fn gather(&mut self, x: &Value, axis: usize, indices: &[usize]) -> Value {
        let idx: Vec<i64> = indices.iter().map(|&i| i as i64).collect();
        let idx = self.constant_i64("indices", &idx);
        let name = self.push("Gather", &[&x.name, &idx], "gather", vec![int("axis", axis as i64 + 1)]);
        let mut dims = x.dims.clone();
        dims[axis] = indices.len();
        Value { name, dims }
    }

    /// `Reshape` to `[batch, dims...]` (the batch size copied from the input).
    pub fn reshape(&mut self, x: &Value, dims: &[usize]) -> Value {
        assert_eq!(x.dims.iter().product::<usize>(), dims.iter().product::<usize>(), "Reshape changes the element count");
        let shape: Vec<i64> = std::iter::once(0).chain(dims.iter().map(|&d| d as i64)).collect();
        let shape = self.constant_i64("shape", &shape);
        let name = self.push("Reshape", &[&x.name, &shape], "reshape", vec![]);
        Value { name, dims: dims.to_vec() }
    }

    /// The spatial mean of an image value, `[batch, C]` (`ReduceMean` over H and W,
    /// opset 17's `axes` attribute).
    pub fn spatial_mean(&mut self, x: &Value) -> Value {
        let name = self.push("ReduceMean", &[&x.name], "mean", vec![ints("axes", &[2, 3]), int("keepdims", 0)]);
        Value { name, dims: vec![x.channels()] }
    }
}

/// burn's nearest-neighbour source indices, `floor(dst * in / out)` clamped to the input
/// (burn-flex's `interpolate`, the same map as PyTorch's `nearest`).
pub fn nearest_index_map(in_size: usize, out_size: usize) -> Vec<usize> {
    let ratio = in_size as f64 / out_size as f64;
    (0..out_size).map(|o| ((o as f64 * ratio).floor() as usize).min(in_size - 1)).collect()
}

/// The sliding window of a convolution or pooling: sizes `[height, width]`, padding
/// `[top, left, bottom, right]` (ONNX's `pads` order, and burn's `Explicit`).
struct Window {
    kernel: [usize; 2],
    stride: [usize; 2],
    padding: [usize; 4],
    dilation: [usize; 2],
}

impl Window {
    /// `kernel_shape`, `strides`, `pads`, `dilations`.
    fn attributes(&self) -> Vec<AttributeProto> {
        vec![
            ints("kernel_shape", &self.kernel),
            ints("strides", &self.stride),
            ints("pads", &self.padding),
            ints("dilations", &self.dilation),
        ]
    }

    /// The output `[height, width]` for an input of `size` (`ceil` for pooling's
    /// `ceil_mode`).
    fn output_size(&self, size: [usize; 2], ceil: bool) -> [usize; 2] {
        let [top, left, bottom, right] = self.padding;
        let pads = [top + bottom, left + right];
        [0, 1].map(|a| {
            let span = size[a] + pads[a] - self.dilation[a] * (self.kernel[a] - 1) - 1;
            if ceil { span.div_ceil(self.stride[a]) + 1 } else { span / self.stride[a] + 1 }
        })
    }
}

fn explicit_padding(padding: &PaddingConfig2d) -> [usize; 4] {
    match padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) => [*top, *left, *bottom, *right],
        PaddingConfig2d::Valid => [0; 4],
        PaddingConfig2d::Same => panic!("ONNX export: `Same` pooling is not used by the networks"),
    }
}

/// TensorFlow's "same" pads `[top, left, bottom, right]` for an input of `size`: the
/// output is `ceil(size / stride)`, the padding it needs split with the remainder after
/// (burn's `PaddingConfig2d::Same`).
fn same_padding(kernel: [usize; 2], stride: [usize; 2], size: [usize; 2]) -> [usize; 4] {
    let [(top, bottom), (left, right)] = [0, 1].map(|a| {
        let total = ((size[a].div_ceil(stride[a]) - 1) * stride[a] + kernel[a]).saturating_sub(size[a]);
        (total / 2, total - total / 2)
    });
    [top, left, bottom, right]
}

fn node(op: &str, inputs: &[&str], output: &str, attributes: Vec<AttributeProto>) -> NodeProto {
    let mut n = NodeProto::new();
    n.op_type = op.to_string();
    n.name = format!("{output}_node");
    n.input = inputs.iter().map(|s| s.to_string()).collect();
    n.output = vec![output.to_string()];
    n.attribute = attributes;
    n
}

fn value_info(name: &str, dims: &[usize]) -> ValueInfoProto {
    let mut shape = TensorShapeProto::new();
    let mut batch = Dimension::new();
    batch.set_dim_param(BATCH_DIM.to_string());
    shape.dim.push(batch);
    for &d in dims {
        let mut dim = Dimension::new();
        dim.set_dim_value(d as i64);
        shape.dim.push(dim);
    }
    let mut tensor = TensorType::new();
    tensor.elem_type = DataType::FLOAT as i32;
    tensor.shape = protobuf::MessageField::some(shape);
    let mut ty = TypeProto::new();
    ty.value = Some(TypeValue::TensorType(tensor));
    let mut info = ValueInfoProto::new();
    info.name = name.to_string();
    info.type_ = protobuf::MessageField::some(ty);
    info
}

fn attribute(name: &str, kind: AttributeType) -> AttributeProto {
    let mut a = AttributeProto::new();
    a.name = name.to_string();
    a.type_ = protobuf::EnumOrUnknown::new(kind);
    a
}

fn int(name: &str, v: i64) -> AttributeProto {
    let mut a = attribute(name, AttributeType::INT);
    a.i = v;
    a
}

fn ints(name: &str, v: &[usize]) -> AttributeProto {
    let mut a = attribute(name, AttributeType::INTS);
    a.ints = v.iter().map(|&x| x as i64).collect();
    a
}

fn string(name: &str, v: &str) -> AttributeProto {
    let mut a = attribute(name, AttributeType::STRING);
    a.s = v.as_bytes().to_vec();
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_maps_of_the_decoder_sizes() {
        // 5 -> 9 (x4 to x3 at 144 rows via a doubling and a crop) is a prefix of dst/2.
        assert_eq!(nearest_index_map(5, 9), vec![0, 0, 1, 1, 2, 2, 3, 3, 4]);
        // 10 -> 9 drops the last row.
        assert_eq!(nearest_index_map(10, 9), (0..9).collect::<Vec<_>>());
        assert_eq!(nearest_index_map(4, 8), vec![0, 0, 1, 1, 2, 2, 3, 3]);
        // A general ratio: neither pattern.
        assert_eq!(nearest_index_map(3, 7), vec![0, 0, 0, 1, 1, 2, 2]);
    }

    #[test]
    fn resize_picks_slice_resize_or_gather() {
        let mut g = GraphBuilder::default();
        let x = g.input("x", &[2, 5, 8]);
        let crop = g.resize_nearest(&Value { name: "y".into(), dims: vec![2, 10, 16] }, [9, 16]);
        assert_eq!(crop.dims, vec![2, 9, 16]);
        let up = g.resize_nearest(&x, [9, 16]);
        assert_eq!(up.dims, vec![2, 9, 16]);
        let odd = g.resize_nearest(&x, [7, 8]);
        assert_eq!(odd.dims, vec![2, 7, 8]);
        let ops: Vec<&str> = g.nodes.iter().map(|n| n.op_type.as_str()).collect();
        assert_eq!(ops, vec!["Slice", "Resize", "Slice", "Gather"]);
        assert!(g.resize_nearest(&x, [5, 8]) == x);
    }
}
