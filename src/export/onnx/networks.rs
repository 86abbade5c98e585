//! The folded networks written as ONNX graphs, layer for layer as their `forward`s run
//! them (`DepthNet::forward_traced`, `ResNetEncoder::forward`, `PoseNet::forward`).

use burn::nn::conv::Conv2d;
use onnx_protobuf::GraphProto;

use super::builder::{GraphBuilder, Value};
use super::{DEPTH_INPUT, POSE_INPUT};
use crate::model::ConvBnRelu;
use crate::model::Encoder;
use crate::model::{Block, ResNetEncoder};
use crate::model::{DepthNet, ModelConfig, PoseNet};
use crate::model::{IMAGENET_MEAN, IMAGENET_STD};
use crate::model::{LITE0_TAPS, LiteEncoder};

/// `conv`, then a ReLU.
fn conv_relu(g: &mut GraphBuilder, hint: &str, conv: &Conv2d, x: &Value) -> Value {
    let y = g.conv(hint, conv, x);
    g.unary("Relu", &y)
}

/// A folded conv + BN + ReLU unit.
///
/// # Panics
/// If the unit still has its batch norm (the caller folds first).
fn unit(g: &mut GraphBuilder, hint: &str, u: &ConvBnRelu, x: &Value) -> Value {
    assert!(u.bn.is_none(), "ONNX export of {hint}: fold the batch norms first");
    conv_relu(g, hint, &u.conv, x)
}

/// A folded residual block: `relu(conv_last(...) + shortcut)`.
fn block(g: &mut GraphBuilder, hint: &str, b: &Block, x: &Value) -> Value {
    let (convs, downsample): (Vec<&Conv2d>, _) = match b {
        Block::Basic(b) => (vec![&b.conv1, &b.conv2], &b.downsample),
        Block::Bottleneck(b) => (vec![&b.conv1, &b.conv2, &b.conv3], &b.downsample),
    };
    let mut y = x.clone();
    for (i, conv) in convs[..convs.len() - 1].iter().enumerate() {
        y = conv_relu(g, &format!("{hint}.conv{}", i + 1), conv, &y);
    }
    let y = g.conv(&format!("{hint}.conv{}", convs.len()), convs[convs.len() - 1], &y);
    let shortcut = match downsample {
        Some(d) => g.conv(&format!("{hint}.downsample"), &d.conv, x),
        None => x.clone(),
    };
    let sum = g.binary("Add", &y, &shortcut);
    g.unary("Relu", &sum)
}

/// The encoder's features x0..x4.
fn encoder(g: &mut GraphBuilder, e: &Encoder, x: &Value) -> [Value; 5] {
    match e {
        Encoder::ResNet(e) => resnet(g, e, x),
        Encoder::Lite(e) => lite(g, e, x),
    }
}

/// A folded EfficientNet-Lite0's features (`LiteEncoder::forward`).
///
/// # Panics
/// If a batch norm is left (the caller folds first).
fn lite(g: &mut GraphBuilder, e: &LiteEncoder, x: &Value) -> [Value; 5] {
    assert!(e.bn0.is_none(), "ONNX export: fold the batch norms first");
    let y = g.conv("encoder.conv_stem", &e.conv_stem, x);
    let mut y = g.relu6(&y);
    let mut features = Vec::new();
    for (i, b) in e.blocks.iter().enumerate() {
        let hint = format!("encoder.blocks.{i}");
        let mut z = y.clone();
        if let Some(conv) = &b.expand_conv {
            z = g.conv(&format!("{hint}.expand_conv"), conv, &z);
            z = g.relu6(&z);
        }
        z = g.conv(&format!("{hint}.depthwise_conv"), &b.depthwise_conv, &z);
        z = g.relu6(&z);
        z = g.conv(&format!("{hint}.project_conv"), &b.project_conv, &z);
        y = if b.skip { g.binary("Add", &z, &y) } else { z };
        if LITE0_TAPS.contains(&i) {
            features.push(y.clone());
        }
    }
    features.try_into().expect("five features")
}

/// A folded ResNet's features (`ResNetEncoder::forward`).
fn resnet(g: &mut GraphBuilder, e: &ResNetEncoder, x: &Value) -> [Value; 5] {
    let x0 = conv_relu(g, "encoder.conv1", &e.conv1, x);
    let mut y = g.max_pool("encoder.maxpool", &e.maxpool, &x0);
    let mut features = vec![x0];
    for (s, stage) in [&e.layer1, &e.layer2, &e.layer3, &e.layer4].into_iter().enumerate() {
        for (i, b) in stage.iter().enumerate() {
            y = block(g, &format!("encoder.layer{}.{i}", s + 1), b, &y);
        }
        features.push(y.clone());
    }
    features.try_into().expect("five features")
}

/// DepthNet's graph: `image` -> `disparity` (scale 0) and `depth`.
pub fn depth_graph(net: &DepthNet, config: &ModelConfig) -> GraphProto {
    let (h, w) = (config.height, config.width);
    let mut g = GraphBuilder::default();
    let image = g.input(DEPTH_INPUT, &[3, h, w]);
    let x = if net.imagenet_input {
        // ((x + 1) * 0.5 - mean) / std, in the order DepthNet::forward computes it.
        let y = g.with_constant("Add", &image, &[1], &[1.0]);
        let y = g.with_constant("Mul", &y, &[1], &[0.5]);
        let y = g.with_constant("Sub", &y, &[1, 3, 1, 1], &IMAGENET_MEAN.map(|v| v as f32));
        g.with_constant("Div", &y, &[1, 3, 1, 1], &IMAGENET_STD.map(|v| v as f32))
    } else {
        image
    };
    let [x0, x1, x2, x3, x4] = encoder(&mut g, &net.encoder, &x);
    let (a, b) = (net.disp_scale as f32, net.min_disp as f32);
    let up = |g: &mut GraphBuilder, hint: &str, u: &ConvBnRelu, x: &Value, to: [usize; 2]| {
        let doubled = [2 * x.size()[0], 2 * x.size()[1]];
        let x = g.resize_nearest(x, doubled);
        let y = unit(g, hint, u, &x);
        g.resize_nearest(&y, to)
    };
    let head = |g: &mut GraphBuilder, hint: &str, conv: &Conv2d, x: &Value| {
        let y = g.conv(hint, conv, x);
        let y = g.unary("Sigmoid", &y);
        let y = g.with_constant("Mul", &y, &[1], &[a]);
        g.with_constant("Add", &y, &[1], &[b])
    };
    let u5 = up(&mut g, "upconv5", &net.upconv5, &x4, x3.size());
    let c5 = g.concat_channels(&[&u5, &x3]);
    let i5 = unit(&mut g, "iconv5", &net.iconv5, &c5);
    let u4 = up(&mut g, "upconv4", &net.upconv4, &i5, x2.size());
    let c4 = g.concat_channels(&[&u4, &x2]);
    let i4 = unit(&mut g, "iconv4", &net.iconv4, &c4);
    let d4 = head(&mut g, "disp4", &net.disp4, &i4);
    let u3 = up(&mut g, "upconv3", &net.upconv3, &i4, x1.size());
    let d4_up = g.resize_nearest(&d4, x1.size());
    let c3 = g.concat_channels(&[&u3, &x1, &d4_up]);
    let i3 = unit(&mut g, "iconv3", &net.iconv3, &c3);
    let d3 = head(&mut g, "disp3", &net.disp3, &i3);
    let u2 = up(&mut g, "upconv2", &net.upconv2, &i3, x0.size());
    let d3_up = g.resize_nearest(&d3, x0.size());
    let c2 = g.concat_channels(&[&u2, &x0, &d3_up]);
    let i2 = unit(&mut g, "iconv2", &net.iconv2, &c2);
    let d2 = head(&mut g, "disp2", &net.disp2, &i2);
    let u1 = up(&mut g, "upconv1", &net.upconv1, &i2, [h, w]);
    let d2_up = g.resize_nearest(&d2, [h, w]);
    let c1 = g.concat_channels(&[&u1, &d2_up]);
    let i1 = unit(&mut g, "iconv1", &net.iconv1, &c1);
    let d1 = head(&mut g, "disp1", &net.disp1, &i1);
    let d1 = g.resize_nearest(&d1, [h, w]);
    let depth = g.unary("Reciprocal", &d1);
    g.output(&d1, "disparity");
    g.output(&depth, "depth");
    g.finish("depth_net", "DepthNet (GeoNet layout), batch norms folded")
}

/// PoseNet's graph: `frames` (time order) -> `pose`. The graph moves the reference
/// (frame N / 2) first and stacks the frames on channels, as `infer::predict_poses` does.
pub fn pose_graph(net: &PoseNet, config: &ModelConfig) -> GraphProto {
    let (h, w, n) = (config.height, config.width, config.snippet_len);
    let mut g = GraphBuilder::default();
    let frames = g.input(POSE_INPUT, &[n, 3, h, w]);
    let reference = n / 2;
    let order: Vec<usize> = std::iter::once(reference).chain((0..n).filter(|&i| i != reference)).collect();
    let ordered = g.gather(&frames, 0, &order);
    let mut x = g.reshape(&ordered, &[3 * n, h, w]);
    if let Some(lite) = &net.lite {
        let [.., top] = self::lite(&mut g, &lite.encoder, &x);
        x = top;
        for (name, conv) in [("lite.squeeze", &lite.squeeze), ("lite.pose0", &lite.pose0), ("lite.pose1", &lite.pose1)] {
            x = conv_relu(&mut g, name, conv, &x);
        }
    }
    for (i, u) in net.convs.iter().enumerate() {
        x = unit(&mut g, &format!("convs.{i}"), u, &x);
    }
    let x = g.conv("pred", &net.pred, &x);
    let x = g.spatial_mean(&x);
    let x = g.reshape(&x, &[n - 1, 6]);
    let pose = g.with_constant("Mul", &x, &[1], &[net.output_scale as f32]);
    g.output(&pose, "pose");
    g.finish("pose_net", "PoseNet (GeoNet layout), batch norms folded")
}
