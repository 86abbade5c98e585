//! Tests of the networks, checkpoints and weight import.

use burn::module::Module;
use burn::tensor::{Distribution, Tensor, TensorData};

use super::*;
use crate::test_util::{assert_close_slices, cpu, max_abs_diff, parameter_values, to_vec};

fn random_images(batch: usize, h: usize, w: usize) -> Tensor<4> {
    Tensor::<4>::random([batch, 3, h, w], Distribution::Uniform(-1.0, 1.0), &cpu())
}

#[test]
fn depth_net_shapes_at_several_sizes() {
    let dev = cpu();
    let net = DepthNetConfig::new(EncoderKind::Tiny).init(&dev).valid();
    for (h, w) in [(144, 256), (128, 416), (192, 640), (150, 250)] {
        let disps = net.forward(random_images(2, h, w));
        assert_eq!(disps.len(), NUM_SCALES);
        for (k, d) in disps.iter().enumerate() {
            assert_eq!(d.dims(), [2, 1, h >> k, w >> k], "scale {k} at {h}x{w}");
            for v in to_vec(d.clone()) {
                assert!(v > 0.01 && v < 5.01, "disparity {v} outside (0.01, 5.01)");
            }
        }
    }
}

#[test]
fn resnet50_depth_net_runs_at_the_paper_size() {
    let dev = cpu();
    let net = DepthNetConfig::new(EncoderKind::Resnet50).init(&dev).valid();
    let disps = net.forward(random_images(1, 144, 256));
    assert_eq!(disps[0].dims(), [1, 1, 144, 256]);
    assert_eq!(disps[3].dims(), [1, 1, 18, 32]);
}

/// Decoder parameters computed by hand from the layer list: a 3x3 conv without bias
/// plus batch norm has `9 c_in c_out + 2 c_out`; a disparity head `9 c_in + 1`.
fn decoder_params(f: [usize; 5], w: [usize; 5]) -> usize {
    let unit = |cin: usize, cout: usize| 9 * cin * cout + 2 * cout;
    let head = |cin: usize| 9 * cin + 1;
    unit(f[4], w[0])
        + unit(w[0] + f[3], w[0])
        + unit(w[0], w[1])
        + unit(w[1] + f[2], w[1])
        + head(w[1])
        + unit(w[1], w[2])
        + unit(w[2] + f[1] + 1, w[2])
        + head(w[2])
        + unit(w[2], w[3])
        + unit(w[3] + f[0] + 1, w[3])
        + head(w[3])
        + unit(w[3], w[4])
        + unit(w[4] + 1, w[4])
        + head(w[4])
}

#[test]
fn parameter_counts() {
    let dev = cpu();
    let cfg = DepthNetConfig::new(EncoderKind::Resnet50);
    let net = cfg.init(&dev);
    let f = EncoderKind::Resnet50.resnet_spec().unwrap().feature_channels();
    assert_eq!(f, [64, 256, 512, 1024, 2048]);
    assert_eq!(count_parameters(&net), 23_508_032 + decoder_params(f, cfg.decoder_widths));
    // PoseNet: seven conv + BN units and the 1x1 prediction with bias.
    for n in [3usize, 5] {
        let pose = PoseNetConfig { snippet_len: n, batch_norm: true, encoder: Default::default() }.init(&dev);
        let mut cin = 3 * n;
        let mut expect = 0;
        for (c, k) in POSE_CHANNELS.iter().zip(POSE_KERNELS) {
            expect += k * k * cin * c + 2 * c;
            cin = *c;
        }
        expect += cin * 6 * (n - 1) + 6 * (n - 1);
        assert_eq!(count_parameters(&pose), expect, "N = {n}");
    }
}

#[test]
fn pose_net_shapes_for_both_snippet_lengths() {
    let dev = cpu();
    for n in [3usize, 5] {
        let pose = PoseNetConfig { snippet_len: n, batch_norm: true, encoder: Default::default() }.init(&dev).valid();
        let frames: Vec<_> = (0..n).map(|_| random_images(2, 144, 256)).collect();
        let out = pose.forward(frames[n / 2].clone(), &[&frames[..n / 2], &frames[n / 2 + 1..]].concat());
        assert_eq!(out.dims(), [2, n - 1, 6]);
        // The 0.01 output scale keeps untrained poses small.
        assert!(to_vec(out).iter().all(|v| v.abs() < 0.5));
    }
}

#[test]
fn folded_networks_equal_unfolded_in_inference() {
    let ad = cpu().autodiff();
    let config = small_config();
    let model = config.init(&ad);
    // Move the batch-norm running statistics away from their initial values.
    for _ in 0..2 {
        let x = Tensor::<4>::random([2, 3, 64, 96], Distribution::Normal(0.3, 1.5), &ad);
        let _ = model.depth.forward(x.clone());
        let _ = model.pose.forward_stacked(Tensor::cat(vec![x.clone(), x.clone(), x], 1));
    }
    let eval = model.valid();
    let folded = eval.fold();
    let x = random_images(1, 64, 96);
    for (a, b) in eval.depth.forward(x.clone()).into_iter().zip(folded.depth.forward(x.clone())) {
        assert_close_slices(&to_vec(b), &to_vec(a), 1e-4);
    }
    let s = Tensor::cat(vec![x.clone(), x.clone().flip([3]), x], 1);
    assert_close_slices(&to_vec(folded.pose.forward_stacked(s.clone())), &to_vec(eval.pose.forward_stacked(s)), 1e-4);
}

/// bf16 inference (convolution weights and products in bf16, f32 accumulation) against
/// the f32 network, ResNet-50 and the tiny encoder: disparities and poses within bf16's
/// rounding (three significant digits per operand, errors partly cancelling over long
/// sums), and, where AMX runs the bf16 kernel, not identical.
#[test]
fn bf16_inference_stays_close_to_f32() {
    for (encoder, [h, w]) in [(EncoderKind::Tiny, [64, 96]), (EncoderKind::Resnet50, [64, 96])] {
        let config = ModelConfig { snippet_len: 3, height: h, width: w, ..ModelConfig::new(encoder) };
        let f32_net = config.init(&cpu()).for_inference(crate::model::Precision::F32);
        let bf16_net = f32_net.to_bf16();
        let x = random_images(2, h, w);
        let s = Tensor::cat(vec![x.clone(), x.clone().flip([3]), x.clone().flip([2])], 1);
        let mut pairs: Vec<(Vec<f64>, Vec<f64>)> = f32_net
            .depth
            .forward(x.clone())
            .into_iter()
            .zip(bf16_net.depth.forward(x.clone()))
            .map(|(a, b)| (to_vec(a), to_vec(b)))
            .collect();
        pairs.push((to_vec(f32_net.pose.forward_stacked(s.clone())), to_vec(bf16_net.pose.forward_stacked(s))));
        for (i, (exact, half)) in pairs.iter().enumerate() {
            let scale = exact.iter().fold(0f64, |m, v| m.max(v.abs()));
            let d = max_abs_diff(exact, half);
            eprintln!("{encoder:?} output {i}: max |bf16 - f32| {d:.3e} of scale {scale:.3e}");
            assert!(d <= 5e-3 * scale, "{encoder:?} output {i}: bf16 differs by {d} (scale {scale})");
            if crate::model::bf16_available() {
                assert!(d > 0.0, "{encoder:?} output {i}: bf16 result identical to f32");
            }
        }
    }
}

fn small_config() -> ModelConfig {
    crate::model::tiny_test_model(64, 96)
}

#[test]
fn sizes_the_loss_pyramid_cannot_halve_exactly_are_refused() {
    let mut c = small_config();
    for (h, w) in [(48, 64), (144, 256), (128, 416), (32, 40)] {
        (c.height, c.width) = (h, w);
        assert!(c.validate().is_ok(), "{h}x{w}");
    }
    (c.height, c.width) = (48, 250);
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("width") && e.contains("multiple of 8") && e.contains("found 250") && e.contains("248 or 256"), "{e}");
    (c.height, c.width) = (34, 64);
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("height") && e.contains("found 34") && e.contains("32 or 40"), "{e}");
    (c.height, c.width) = (24, 64);
    assert!(c.validate().unwrap_err().to_string().contains("at least 32"));
    // A mistyped size is refused, not allocated.
    (c.height, c.width) = (48000, 64000);
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("height") && e.contains("at most 4096") && e.contains("found 48000"), "{e}");
}

#[test]
fn identical_weights_give_identical_checkpoint_files() {
    let dev = cpu();
    let config = small_config();
    let model = config.init(&dev);
    let dir = tempfile::tempdir().unwrap();
    let meta = CheckpointMeta::new(config.clone(), "unsup", 7);
    let files: Vec<Vec<u8>> = (0..4)
        .map(|k| {
            let p = dir.path().join(format!("m{k}.safetensors"));
            save_checkpoint(&p, &model, &meta).unwrap();
            std::fs::read(&p).unwrap()
        })
        .collect();
    assert!(files.windows(2).all(|w| w[0] == w[1]), "the same weights saved four times gave different bytes");
    // And the file still loads, to the same outputs.
    let (back, m) = load_checkpoint(&dir.path().join("m0.safetensors"), &dev, Some(&config)).unwrap();
    assert_eq!(m, meta);
    let x = random_images(1, 64, 96);
    assert_eq!(to_vec(model.valid().depth.forward(x.clone())[0].clone()), to_vec(back.valid().depth.forward(x)[0].clone()));
}

#[test]
fn checkpoint_round_trip_gives_identical_outputs() {
    let dev = cpu();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let model = small_config().init(&dev);
    save_checkpoint(&path, &model, &CheckpointMeta::new(small_config(), "init", 7)).unwrap();
    let (back, meta) = load_checkpoint(&path, &dev, Some(&small_config())).unwrap();
    assert_eq!(meta.step, 7);
    assert_eq!(meta.model, small_config());
    assert_eq!(read_checkpoint_meta(&path).unwrap(), meta);
    let x = random_images(1, 64, 96);
    let a = to_vec(model.valid().depth.forward(x.clone()).swap_remove(0));
    let b = to_vec(back.valid().depth.forward(x.clone()).swap_remove(0));
    assert_eq!(a, b);
    let s = Tensor::cat(vec![x.clone(), x.clone(), x], 1);
    assert_eq!(to_vec(model.valid().pose.forward_stacked(s.clone())), to_vec(back.valid().pose.forward_stacked(s)));
}

#[test]
fn corrupt_truncated_and_foreign_checkpoints_are_refused() {
    let dev = cpu();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    save_checkpoint(&path, &small_config().init(&dev), &CheckpointMeta::new(small_config(), "init", 0)).unwrap();
    let bytes = std::fs::read(&path).unwrap();

    let truncated = dir.path().join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let e = load_checkpoint(&truncated, &dev, None).unwrap_err().to_string();
    assert!(e.contains("truncated.safetensors") && e.contains("corrupt or truncated"), "{e}");

    let garbage = dir.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"definitely not a checkpoint").unwrap();
    let e = load_checkpoint(&garbage, &dev, None).unwrap_err().to_string();
    assert!(e.contains("garbage.safetensors"), "{e}");

    let mut other = small_config();
    other.snippet_len = 5;
    other.depth.encoder = EncoderKind::Resnet18;
    let e = load_checkpoint(&path, &dev, Some(&other)).unwrap_err().to_string();
    assert!(e.contains("another architecture") && e.contains("snippet_len") && e.contains("depth.encoder"), "{e}");

    let e = load_checkpoint(&dir.path().join("absent.safetensors"), &dev, None).unwrap_err().to_string();
    assert!(e.contains("absent.safetensors"), "{e}");
}

/// Reads the named float32 tensors of a safetensors file.
fn read_reference(path: &std::path::Path) -> std::collections::HashMap<String, (Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(name, view)| {
            let data = view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            (name, (view.shape().to_vec(), data))
        })
        .collect()
}

fn check_import(name: &str, spec: ResNetSpec, extension: &str) {
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let dev = cpu();
    let mut encoder = spec.init(&dev);
    let report = import_torchvision_encoder(&mut encoder, &fixtures.join(format!("resnet_{name}_state.{extension}"))).unwrap();
    assert!(report.missing.is_empty(), "{name}: missing {:?}", report.missing);
    assert!(report.unused.iter().any(|u| u.starts_with("fc.")), "{name}: fc should be unused: {report}");
    assert!(!report.loaded.is_empty());
    let reference = read_reference(&fixtures.join(format!("resnet_{name}_reference.safetensors")));
    let (shape, input) = &reference["input"];
    let x = Tensor::<4>::from_data(TensorData::new(input.clone(), [shape[0], shape[1], shape[2], shape[3]]), &dev);
    let features = encoder.valid().forward(x);
    for (i, f) in features.into_iter().enumerate() {
        let (shape, expect) = &reference[&format!("x{i}")];
        assert_eq!(f.dims().to_vec(), *shape, "{name}: x{i} shape");
        let got = to_vec(f);
        let scale = expect.iter().fold(0f32, |m, v| m.max(v.abs())) as f64;
        for (j, (a, b)) in got.iter().zip(expect).enumerate() {
            assert!((a - *b as f64).abs() <= 1e-4 * scale.max(1.0), "{name}: x{i}[{j}] = {a}, reference {b}");
        }
    }
}

#[test]
fn torchvision_import_reproduces_the_numpy_reference_basic_blocks() {
    check_import("basic", EncoderKind::Tiny.resnet_spec().unwrap(), "safetensors");
}

#[test]
fn torchvision_import_of_a_pytorch_pth_file() {
    // The same state dict as a torch.save zip (scripts/make_pth_fixture.py).
    check_import("basic", EncoderKind::Tiny.resnet_spec().unwrap(), "pth");
}

#[test]
fn torchvision_import_reproduces_the_numpy_reference_bottlenecks() {
    check_import("bottleneck", ResNetSpec { bottleneck: true, blocks: [1, 2, 1, 1], stem: 16, widths: [8, 16, 32, 32] }, "safetensors");
}

#[test]
fn import_of_the_wrong_architecture_is_refused() {
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut encoder = EncoderKind::Resnet18.resnet_spec().unwrap().init(&cpu());
    let e = import_torchvision_encoder(&mut encoder, &fixtures.join("resnet_basic_state.safetensors")).unwrap_err().to_string();
    assert!(e.contains("resnet_basic_state.safetensors") && e.contains("do not fit"), "{e}");
}

#[test]
fn summary_lists_every_layer_with_shapes() {
    let dev = cpu();
    let config = ModelConfig::new(EncoderKind::Tiny);
    let model = config.init(&dev);
    let rows = summarize(&model, &config, &dev);
    let find = |n: &str| rows.iter().find(|r| r.name == n).unwrap_or_else(|| panic!("{n} missing"));
    assert_eq!(find("depth.encoder.x4").output, [1, 128, 5, 8]);
    assert_eq!(find("depth.disp1").output, [1, 1, 144, 256]);
    assert_eq!(find("pose.pred").output, [1, 24, 2, 2]);
    let total: usize = rows.iter().map(|r| r.params).sum();
    assert_eq!(total, count_parameters(&model));
    // EfficientNet-Lite0 in both networks: every parameter counted once too.
    let config = ModelConfig {
        snippet_len: 3,
        height: 64,
        width: 96,
        pose_encoder: PoseEncoderKind::EfficientnetLite0,
        ..ModelConfig::new(EncoderKind::EfficientnetLite0)
    };
    let model = config.init(&dev);
    let rows = summarize(&model, &config, &dev);
    assert_eq!(rows.iter().find(|r| r.name == "depth.encoder.x4").unwrap().output, [1, 320, 2, 3]);
    assert_eq!(rows.iter().find(|r| r.name == "pose.lite").unwrap().output, [1, 256, 2, 3]);
    assert_eq!(rows.iter().map(|r| r.params).sum::<usize>(), count_parameters(&model));
}

#[test]
fn imagenet_input_normalises_inside_depth_net() {
    let dev = cpu();
    let mut config = DepthNetConfig::new(EncoderKind::Tiny);
    config.imagenet_input = true;
    let net = config.init(&dev).valid();
    let x = random_images(1, 64, 96);
    let with_flag = to_vec(net.forward(x.clone()).swap_remove(0));
    // The same weights without the flag, fed the normalised images by hand.
    let mut plain = net.clone();
    plain.imagenet_input = false;
    let mean = Tensor::<4>::from_data(TensorData::new(vec![0.485f32, 0.456, 0.406], [1, 3, 1, 1]), &dev);
    let std = Tensor::<4>::from_data(TensorData::new(vec![0.229f32, 0.224, 0.225], [1, 3, 1, 1]), &dev);
    let by_hand = to_vec(plain.forward((x.add_scalar(1.0).mul_scalar(0.5) - mean) / std).swap_remove(0));
    assert_close_slices(&with_flag, &by_hand, 1e-5);
}

/// Every parameter gradient of `module` in `grads`, flattened in visiting order.
fn all_gradients(module: &impl Module, grads: &burn::tensor::Gradients) -> Vec<f64> {
    struct Collect<'a> {
        grads: &'a burn::tensor::Gradients,
        out: Vec<f64>,
    }
    impl burn::module::ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            if let Some(g) = param.val().grad(self.grads) {
                self.out.extend(to_vec(g));
            }
        }
    }
    let mut c = Collect { grads, out: Vec::new() };
    module.visit(&mut c);
    c.out
}

/// Casts every float parameter and buffer of a module to f64.
struct ToF64;

impl burn::module::ModuleMapper for ToF64 {
    fn map_float<const D: usize>(&mut self, param: burn::module::Param<Tensor<D>>) -> burn::module::Param<Tensor<D>> {
        param.map(|t| {
            let trained = t.is_require_grad();
            let t = t.cast(burn::tensor::DType::F64).detach();
            if trained { t.require_grad() } else { t }
        })
    }
}

#[test]
fn dedicated_kernels_give_the_generic_networks_outputs_and_gradients() {
    let ad = cpu().autodiff();
    // The tiny encoder (basic blocks) and ResNet-50 (bottlenecks, projection shortcuts),
    // in training mode (batch norm with batch statistics) and folded for inference; in
    // f64, where batch norm over a few pixels per channel (the deepest layers) does not
    // amplify f32 rounding.
    for (encoder, [b, h, w]) in [(EncoderKind::Tiny, [2, 64, 96]), (EncoderKind::Resnet50, [1, 64, 64])] {
        let config = ModelConfig { snippet_len: 3, height: h, width: w, ..ModelConfig::new(encoder) };
        let model = config.init(&ad).map(&mut ToF64);
        let x = Tensor::<4>::random([b, 3, h, w], Distribution::Uniform(-1.0, 1.0), (&ad, burn::tensor::DType::F64));
        let snippet = Tensor::cat(vec![x.clone(), x.clone().flip([3]), x.clone().flip([2])], 1);
        // Folded before the training-mode passes below move the running statistics.
        let eval = model.valid().fold();
        let run = |generic: bool| {
            crate::cpu::force_generic(Some(generic));
            let disps = model.depth.forward(x.clone());
            let poses = model.pose.forward_stacked(snippet.clone());
            let mut values: Vec<f64> = disps.iter().flat_map(|d| to_vec(d.clone())).collect();
            values.extend(to_vec(poses.clone()));
            let loss = disps.into_iter().map(|d| d.powi_scalar(2).mean()).reduce(|a, b| a + b).unwrap() + poses.powi_scalar(2).sum();
            let grads = loss.backward();
            let mut g = all_gradients(&model.depth, &grads);
            g.extend(all_gradients(&model.pose, &grads));
            let inference: Vec<f64> = eval.depth.forward(x.clone().inner()).into_iter().flat_map(to_vec).collect();
            crate::cpu::force_generic(None);
            (values, g, inference)
        };
        let (fast, generic) = (run(false), run(true));
        for (name, a, b) in
            [("outputs", &fast.0, &generic.0), ("parameter gradients", &fast.1, &generic.1), ("folded inference", &fast.2, &generic.2)]
        {
            assert_eq!(a.len(), b.len(), "{encoder:?} {name}");
            let scale = b.iter().fold(1e-12f64, |m, v| m.max(v.abs()));
            let diff = max_abs_diff(a, b);
            assert!(diff / scale < 1e-9, "{encoder:?} {name}: differs by {diff} of {scale}");
            assert!(a.iter().any(|v| *v != 0.0), "{encoder:?} {name}: all zero");
        }
    }
}

#[test]
fn a_checkpoint_initialises_a_model_of_another_input_size() {
    // The weights do not depend on the input size: a model saved at 64x96 loads as the
    // initial model of a 128x192 run and gives the same depth on any image.
    let dev = cpu();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let model = small_config().init(&dev);
    save_checkpoint(&path, &model, &CheckpointMeta::new(small_config(), "unsup", 3)).unwrap();
    let larger = ModelConfig { height: 128, width: 192, ..small_config() };
    let e = load_checkpoint(&path, &dev, Some(&larger)).unwrap_err().to_string();
    assert!(e.contains("height") && e.contains("width"), "{e}");
    let (back, meta) = load_checkpoint_any_size(&path, &dev, &larger).unwrap();
    assert_eq!((meta.model, meta.step), (larger.clone(), 3));
    let x = random_images(1, 128, 192);
    assert_eq!(to_vec(model.valid().depth.forward(x.clone()).swap_remove(0)), to_vec(back.valid().depth.forward(x).swap_remove(0)));
    // Every other field still has to match.
    let other = ModelConfig { snippet_len: 5, ..larger };
    let e = load_checkpoint_any_size(&path, &dev, &other).unwrap_err().to_string();
    assert!(e.contains("another architecture") && e.contains("snippet_len") && !e.contains("height"), "{e}");
}

#[test]
fn pose_net_without_batch_norm_has_biases_and_round_trips() {
    // SfMLearner's PoseNet: each of the seven units trades its batch norm's gamma and
    // beta (2C) for a conv bias (C), and folding leaves it as it is.
    let dev = cpu();
    for n in [3usize, 5] {
        let with = PoseNetConfig { snippet_len: n, batch_norm: true, encoder: Default::default() }.init(&dev);
        let without = PoseNetConfig { snippet_len: n, batch_norm: false, encoder: Default::default() }.init(&dev);
        assert!(without.convs.iter().all(|u| u.bn.is_none() && u.conv.bias.is_some()));
        assert_eq!(count_parameters(&with) - count_parameters(&without), POSE_CHANNELS.iter().sum::<usize>(), "N = {n}");
    }
    let config = ModelConfig { pose_batch_norm: false, ..small_config() };
    let model = config.init(&dev);
    let s = Tensor::cat(vec![random_images(2, 64, 96), random_images(2, 64, 96), random_images(2, 64, 96)], 1);
    let out = to_vec(model.valid().pose.forward_stacked(s.clone()));
    assert_eq!(out, to_vec(model.valid().fold().pose.forward_stacked(s.clone())));
    // Without batch norm the training-mode output is the inference one.
    assert_eq!(out, to_vec(model.pose.forward_stacked(s.clone())));

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    save_checkpoint(&path, &model, &CheckpointMeta::new(config.clone(), "unsup", 2)).unwrap();
    let (back, meta) = load_checkpoint(&path, &dev, Some(&config)).unwrap();
    assert!(!meta.model.pose_batch_norm);
    assert_eq!(out, to_vec(back.valid().pose.forward_stacked(s)));
    // A run that expects GeoNet's PoseNet refuses it by name.
    let e = load_checkpoint(&path, &dev, Some(&small_config())).unwrap_err().to_string();
    assert!(e.contains("another architecture") && e.contains("pose_batch_norm"), "{e}");
}

#[test]
fn configs_written_before_the_pose_batch_norm_switch_read_as_geonets() {
    let mut json = serde_json::to_value(small_config()).unwrap();
    json.as_object_mut().unwrap().remove("pose_batch_norm");
    let back: ModelConfig = serde_json::from_value(json).unwrap();
    assert_eq!(back, small_config());
    assert!(back.pose_batch_norm);
}

#[test]
fn pose_output_scale_multiplies_the_poses_and_round_trips() {
    let dev = cpu();
    let config = small_config();
    let model = config.init(&dev).valid();
    let s = Tensor::cat(vec![random_images(2, 64, 96), random_images(2, 64, 96), random_images(2, 64, 96)], 1);
    let base = to_vec(model.pose.forward_stacked(s.clone()));
    let scaled = to_vec(model.pose.clone().with_output_scale(0.1).forward_stacked(s.clone()));
    assert!(base.iter().any(|v| v.abs() > 1e-6));
    assert_close_slices(&scaled, &base.iter().map(|v| v * 10.0).collect::<Vec<_>>(), 1e-5);
    // The default is left out of the saved config (older checkpoints read as 0.01), any
    // other value is kept, and a run expecting the default refuses it by name.
    let json = serde_json::to_value(&config).unwrap();
    assert!(json.get("pose_output_scale").is_none());
    let other = ModelConfig { pose_output_scale: 0.1, ..config.clone() };
    let back: ModelConfig = serde_json::from_value(serde_json::to_value(&other).unwrap()).unwrap();
    assert_eq!(back.pose_output_scale, 0.1);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    save_checkpoint(&path, &other.init(&dev), &CheckpointMeta::new(other.clone(), "unsup", 2)).unwrap();
    let (loaded, _) = load_checkpoint(&path, &dev, Some(&other)).unwrap();
    assert_eq!(loaded.pose.output_scale, 0.1);
    let e = load_checkpoint(&path, &dev, Some(&config)).unwrap_err().to_string();
    assert!(e.contains("pose_output_scale"), "{e}");
    for bad in [0.0, -0.01, f64::NAN] {
        let e = ModelConfig { pose_output_scale: bad, ..config.clone() }.validate().unwrap_err().to_string();
        assert!(e.contains("pose_output_scale"), "{e}");
    }
}

/// The snippet length was `seq_len` in checkpoints written before the name
/// was unified: such metadata still reads, to the same configuration.
#[test]
fn checkpoint_metadata_with_the_old_snippet_length_name_reads() {
    let config = crate::model::tiny_test_model(48, 64);
    let json = serde_json::to_string(&config).unwrap();
    assert!(json.contains("\"snippet_len\":3"), "{json}");
    let old: ModelConfig = serde_json::from_str(&json.replace("snippet_len", "seq_len")).unwrap();
    assert_eq!(old, config);
}

/// safetensors carries no checksum: a checkpoint records its tensor data's SHA-256 at
/// save, and a byte changed afterwards is refused at load (and by `verify_checkpoint`),
/// naming the file; a checkpoint written before digests still loads.
#[test]
fn a_changed_byte_in_a_checkpoint_is_refused_and_one_without_a_digest_loads() {
    let dev = cpu();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let model = small_config().init(&dev);
    save_checkpoint(&path, &model, &CheckpointMeta::new(small_config(), "init", 0)).unwrap();
    let check = verify_checkpoint(&path).unwrap();
    assert_eq!(check.digest.as_ref().map(String::len), Some(64), "a SHA-256 in hex");
    assert!(check.tensors > 10 && check.data_bytes > 1000, "{check:?}");
    let bytes = std::fs::read(&path).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;

    // One bit of one weight, in the middle of the tensor data.
    let mut flipped = bytes.clone();
    flipped[8 + header_len + (bytes.len() - 8 - header_len) / 2] ^= 0x10;
    let damaged = dir.path().join("damaged.safetensors");
    std::fs::write(&damaged, &flipped).unwrap();
    for e in [load_checkpoint(&damaged, &dev, None).unwrap_err(), verify_checkpoint(&damaged).unwrap_err()] {
        let e = e.to_string();
        assert!(e.contains("damaged.safetensors") && e.contains("SHA-256") && e.contains("damaged checkpoint"), "{e}");
    }

    // The same file as an older build wrote it: no digest in the header.
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len]).unwrap();
    header["__metadata__"].as_object_mut().unwrap().remove(DIGEST_KEY).unwrap();
    let mut text = serde_json::to_vec(&header).unwrap();
    text.resize(text.len().div_ceil(8) * 8, b' ');
    let mut old = (text.len() as u64).to_le_bytes().to_vec();
    old.extend_from_slice(&text);
    old.extend_from_slice(&bytes[8 + header_len..]);
    let old_path = dir.path().join("old.safetensors");
    std::fs::write(&old_path, &old).unwrap();
    let (back, _) = load_checkpoint(&old_path, &dev, None).unwrap();
    let s = Tensor::<4>::random([1, 9, 64, 96], Distribution::Uniform(-1.0, 1.0), &dev);
    assert_eq!(to_vec(model.valid().pose.forward_stacked(s.clone())), to_vec(back.valid().pose.forward_stacked(s)));
    assert_eq!(verify_checkpoint(&old_path).unwrap().digest, None);
}

/// A seeded initialisation holds burn's process-wide generator until it is finished:
/// another one waits meanwhile, and a seed gives the same weights however many other
/// models are initialised at once (they interleaved their lazy draws before).
#[test]
fn seeded_initialisations_do_not_interleave() {
    use std::sync::atomic::{AtomicBool, Ordering};
    let config = crate::model::tiny_test_model(32, 32);
    let dev = cpu();
    // DepthNet's weights drawn at its first forward pass, PoseNet's by `finish`.
    let first_use = |model: &GeoNetModel, draws: SeededDraws| {
        let _ = model.depth.forward(Tensor::<4>::zeros([1, 3, 32, 32], &dev));
        draws.finish(model);
        parameter_values(model)
    };
    let drawn = |seed: u64| {
        let (model, draws) = config.init_seeded(&dev, seed);
        first_use(&model, draws)
    };
    let alone = drawn(7);
    assert!(alone != drawn(8), "another seed, other weights");
    let (held, draws) = config.init_seeded(&dev, 7);
    let acquired = AtomicBool::new(false);
    std::thread::scope(|s| {
        let other = s.spawn(|| {
            let (model, draws) = config.init_seeded(&dev, 8);
            acquired.store(true, Ordering::SeqCst);
            draws.finish(&model);
        });
        std::thread::sleep(std::time::Duration::from_millis(200));
        assert!(!acquired.load(Ordering::SeqCst), "a second seeded initialisation drew while the first was held");
        // `held` draws its weights now, lazily, while the other waits.
        let held = first_use(&held, draws);
        other.join().unwrap();
        assert!(held == alone, "seed 7 drawn while another initialisation waited differs from seed 7 alone");
    });
    assert!(acquired.load(Ordering::SeqCst));
    let together: Vec<Vec<f64>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..4).map(|i| s.spawn(move || drawn(7 + i % 2))).collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert!(together.iter().step_by(2).all(|w| *w == alone), "seed 7 drawn beside others differs from seed 7 alone");
}
