use std::collections::HashSet;

use protobuf::Message;

use super::*;
use crate::model::{EncoderKind, ModelConfig};
use crate::test_util::cpu;

fn exported(encoder: EncoderKind, snippet_len: usize, [h, w]: [usize; 2]) -> OnnxModels {
    let mut config = ModelConfig::new(encoder);
    config.snippet_len = snippet_len;
    config.height = h;
    config.width = w;
    let model = config.init(&cpu());
    onnx_models(&model, &CheckpointMeta::new(config, "unsup", 42))
}

/// Every node reads only graph inputs, initializers and earlier nodes' outputs (the
/// topological order ONNX requires), writes fresh names, and the outputs are produced.
fn assert_well_formed(model: &ModelProto) {
    let g = &model.graph;
    let mut defined: HashSet<&str> = g.input.iter().map(|v| v.name.as_str()).chain(g.initializer.iter().map(|t| t.name.as_str())).collect();
    defined.insert("");
    for node in &g.node {
        for input in &node.input {
            assert!(defined.contains(input.as_str()), "{} reads {input} before it is defined", node.name);
        }
        for output in &node.output {
            assert!(defined.insert(output.as_str()), "{output} defined twice");
        }
    }
    for output in &g.output {
        assert!(defined.contains(output.name.as_str()), "output {} is never produced", output.name);
    }
    let names: HashSet<&str> = g.initializer.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(names.len(), g.initializer.len(), "initializer names repeat");
}

#[test]
fn graphs_are_well_formed_and_round_trip() {
    for (encoder, n, size) in [(EncoderKind::Tiny, 3, [48, 64]), (EncoderKind::Resnet18, 5, [40, 56])] {
        let models = exported(encoder, n, size);
        for m in [&models.depth, &models.pose] {
            assert_well_formed(m);
            let bytes = m.write_to_bytes().unwrap();
            assert_eq!(&ModelProto::parse_from_bytes(&bytes).unwrap(), m);
            let keys: Vec<&str> = m.metadata_props.iter().map(|p| p.key.as_str()).collect();
            for key in ["input_layout", "input_range", "input_height", "depth_units", "pose_convention", "training_mode"] {
                assert!(keys.contains(&key), "{key} missing");
            }
            assert_eq!(m.model_version, 42);
        }
    }
}

#[test]
fn graphs_use_only_the_expected_operators() {
    let models = exported(EncoderKind::Resnet18, 5, [40, 56]);
    let allowed = [
        "Conv",
        "Relu",
        "Add",
        "MaxPool",
        "Concat",
        "Resize",
        "Slice",
        "Gather",
        "Sigmoid",
        "Mul",
        "Reciprocal",
        "Identity",
        "Reshape",
        "ReduceMean",
    ];
    let ops: HashSet<&str> = [&models.depth, &models.pose].iter().flat_map(|m| m.graph.node.iter().map(|n| n.op_type.as_str())).collect();
    for op in &ops {
        assert!(allowed.contains(op), "unexpected operator {op}");
    }
    // ResNet-18's encoder has 20 convolutions (17 + 3 shortcuts), the decoder 14, PoseNet 8.
    let convs = |m: &ModelProto| m.graph.node.iter().filter(|n| n.op_type == "Conv").count();
    assert_eq!((convs(&models.depth), convs(&models.pose)), (20 + 14, 8));
}

#[test]
fn pose_graph_puts_the_reference_first() {
    let models = exported(EncoderKind::Tiny, 5, [32, 32]);
    let g = &models.pose.graph;
    let gather = g.node.iter().find(|n| n.op_type == "Gather").unwrap();
    let indices = g.initializer.iter().find(|t| t.name == gather.input[1]).unwrap();
    let order: Vec<i64> = indices.raw_data.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect();
    assert_eq!(order, vec![2, 0, 1, 3, 4]);
}

#[test]
fn pose_net_without_batch_norm_exports_the_same_graph_shape() {
    let config = ModelConfig { snippet_len: 3, height: 48, width: 64, pose_batch_norm: false, ..ModelConfig::new(EncoderKind::Tiny) };
    let models = onnx_models(&config.init(&cpu()), &CheckpointMeta::new(config, "unsup", 1));
    assert_well_formed(&models.pose);
    assert_eq!(models.pose.graph.node.iter().filter(|n| n.op_type == "Conv").count(), 8);
}
