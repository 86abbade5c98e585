use super::*;
use crate::test_util::{check_gradient, cpu, max_abs_diff as max_diff, tensor, to_vec};
use burn::module::Param;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2dConfig;
use burn::tensor::{DType, Device, Distribution};

/// The dedicated convolution, which must take `x`.
fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    try_conv2d(conv, &x, None, false).expect("the dedicated convolution takes it")
}

/// The dedicated `relu(conv(x) + residual)`, which must take `x`.
fn conv2d_relu(conv: &Conv2d, x: Tensor<4>, residual: Option<Tensor<4>>) -> Tensor<4> {
    try_conv2d(conv, &x, residual.as_ref(), true).expect("the dedicated convolution takes it")
}

/// A convolution with f64 (or f32) weights drawn from `U(-1, 1)`.
fn make(ci: usize, co: usize, kernel: [usize; 2], stride: usize, pad: [usize; 2], bias: bool, dtype: DType, dev: &Device) -> Conv2d {
    let mut conv = Conv2dConfig::new([ci, co], kernel)
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(pad[0], pad[1], pad[0], pad[1]))
        .with_bias(bias)
        .init(dev);
    conv.weight = Param::from_tensor(Tensor::random([co, ci, kernel[0], kernel[1]], Distribution::Uniform(-1.0, 1.0), (dev, dtype)));
    if bias {
        conv.bias = Some(Param::from_tensor(Tensor::random([co], Distribution::Uniform(-1.0, 1.0), (dev, dtype))));
    }
    conv
}

/// (C_in, C_out, kernel, stride, padding, bias, H, W): 3x3 same and strided, 1x1 plain
/// and strided (ResNet's downsample), 7x7 stride 2 (ResNet's stem), an unpadded 5x3
/// odd sizes where the last window ends before the border, and PoseNet's 7x7 stride-2
/// on an image smaller than the kernel (whole output rows in the padding).
const CASES: [(usize, usize, [usize; 2], usize, [usize; 2], bool, usize, usize); 9] = [
    (2, 3, [7, 7], 2, [3, 3], true, 3, 2),
    (3, 2, [5, 5], 2, [2, 2], false, 1, 7),
    (3, 5, [3, 3], 1, [1, 1], true, 9, 13),
    (4, 6, [3, 3], 2, [1, 1], false, 9, 12),
    (6, 4, [1, 1], 1, [0, 0], true, 7, 5),
    (5, 7, [1, 1], 2, [0, 0], false, 9, 11),
    (3, 4, [7, 7], 2, [3, 3], true, 15, 10),
    (2, 3, [5, 3], 1, [0, 1], true, 8, 9),
    (3, 2, [3, 3], 3, [2, 0], false, 10, 8),
];

#[test]
fn forward_matches_burns_convolution() {
    let dev = cpu();
    for (ci, co, k, s, p, bias, h, w) in CASES {
        let conv = make(ci, co, k, s, p, bias, DType::F64, &dev);
        let x = Tensor::<4>::random([2, ci, h, w], Distribution::Uniform(-1.0, 1.0), (&dev, DType::F64));
        let (ours, theirs) = (conv2d(&conv, x.clone()), conv.forward(x));
        assert_eq!(ours.dims(), theirs.dims(), "case {ci} {co} {k:?} {s} {p:?}");
        let d = max_diff(&to_vec(ours), &to_vec(theirs));
        assert!(d < 1e-12, "case {ci} {co} {k:?} {s} {p:?}: max difference {d}");
    }
}

#[test]
fn gradients_match_burns_convolution() {
    let ad = cpu().autodiff();
    for (ci, co, k, s, p, bias, h, w) in CASES {
        let conv = make(ci, co, k, s, p, bias, DType::F64, &ad);
        let x0 = Tensor::<4>::random([2, ci, h, w], Distribution::Uniform(-1.0, 1.0), (&ad, DType::F64));
        let out_dims = conv.forward(x0.clone()).dims();
        let upstream = Tensor::<4>::random(out_dims, Distribution::Uniform(-1.0, 1.0), (&ad, DType::F64));
        let run = |fast: bool| {
            let x = x0.clone().detach().require_grad();
            let y = if fast { conv2d(&conv, x.clone()) } else { conv.forward(x.clone()) };
            let grads = (y * upstream.clone()).sum().backward();
            let gb = conv.bias.as_ref().map(|b| to_vec(b.grad(&grads).unwrap()));
            (to_vec(x.grad(&grads).unwrap()), to_vec(conv.weight.grad(&grads).unwrap()), gb)
        };
        let (ours, theirs) = (run(true), run(false));
        let label = format!("case {ci} {co} {k:?} {s} {p:?}");
        assert!(max_diff(&ours.0, &theirs.0) < 1e-11, "{label}: input gradient differs by {}", max_diff(&ours.0, &theirs.0));
        assert!(max_diff(&ours.1, &theirs.1) < 1e-11, "{label}: weight gradient differs by {}", max_diff(&ours.1, &theirs.1));
        if let (Some(a), Some(b)) = (ours.2, theirs.2) {
            assert!(max_diff(&a, &b) < 1e-11, "{label}: bias gradient differs by {}", max_diff(&a, &b));
        }
    }
}

#[test]
fn input_gradient_matches_finite_differences() {
    let plain = cpu();
    let conv = make(2, 3, [3, 3], 2, [1, 1], true, DType::F64, &plain);
    let weights = Tensor::<4>::random([1, 3, 3, 3], Distribution::Uniform(-1.0, 1.0), (&plain, DType::F64));
    let x: Vec<f64> = (0..2 * 5 * 6).map(|i| ((i * 37 % 23) as f64 / 11.0) - 1.0).collect();
    check_gradient(
        &x,
        [1, 2, 5, 6],
        |x| {
            let dev = x.device();
            let mut c = conv.clone();
            c.weight = Param::from_tensor(Tensor::from_data(conv.weight.val().to_data(), (&dev, DType::F64)));
            c.bias = conv.bias.as_ref().map(|b| Param::from_tensor(Tensor::from_data(b.val().to_data(), (&dev, DType::F64))));
            let w = Tensor::from_data(weights.to_data(), (&dev, DType::F64));
            (conv2d(&c, x) * w).powi_scalar(2).sum()
        },
        1e-6,
        1e-6,
    );
}

#[test]
fn f32_matches_burns_convolution_at_network_size() {
    let ad = cpu().autodiff();
    // A decoder-like 3x3 layer and a bottleneck-like 1x1 layer at 1/4 of 144x256.
    for (ci, co, k, p) in [(64, 32, 3, 1), (64, 256, 1, 0)] {
        let conv = make(ci, co, [k, k], 1, [p, p], true, DType::F32, &ad);
        let x0 = Tensor::<4>::random([2, ci, 36, 64], Distribution::Uniform(-1.0, 1.0), &ad);
        let run = |fast: bool| {
            let x = x0.clone().detach().require_grad();
            let y = if fast { conv2d(&conv, x.clone()) } else { conv.forward(x.clone()) };
            let grads = y.clone().powi_scalar(2).sum().backward();
            (to_vec(y), to_vec(x.grad(&grads).unwrap()), to_vec(conv.weight.grad(&grads).unwrap()))
        };
        let (a, b) = (run(true), run(false));
        // Relative to the largest magnitude: sums of hundreds of f32 products.
        for (name, x, y) in [("output", &a.0, &b.0), ("input gradient", &a.1, &b.1), ("weight gradient", &a.2, &b.2)] {
            let scale = y.iter().fold(1.0f64, |m, v| m.max(v.abs()));
            assert!(max_diff(x, y) / scale < 1e-5, "{ci}->{co} {k}x{k} {name}: {} of {scale}", max_diff(x, y));
        }
    }
}

#[test]
fn grouped_dilated_and_generic_forced_convolutions_are_left_to_burn() {
    let dev = cpu();
    let x = tensor(&(0..2 * 4 * 6 * 7).map(|i| (i % 13) as f64 - 6.0).collect::<Vec<_>>(), [2, 4, 6, 7], &dev);
    let grouped = Conv2dConfig::new([4, 4], [3, 3]).with_groups(2).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init(&dev);
    let dilated = Conv2dConfig::new([4, 3], [3, 3]).with_dilation([2, 2]).init(&dev);
    let same = Conv2dConfig::new([4, 3], [2, 2]).with_padding(PaddingConfig2d::Same).init(&dev);
    for (name, conv) in [("grouped", grouped), ("dilated", dilated), ("asymmetric padding", same)] {
        let x = x.clone().cast(conv.weight.val().dtype());
        assert!(try_conv2d(&conv, &x, None, false).is_none(), "{name}: the dedicated kernel took it");
    }
    let conv = make(4, 3, [3, 3], 1, [1, 1], true, DType::F64, &dev);
    let residual = Tensor::<4>::random([2, 3, 6, 7], Distribution::Uniform(-5.0, 5.0), (&dev, DType::F64));
    let other_dtype = residual.clone().cast(DType::F32);
    assert!(try_conv2d(&conv, &x, Some(&other_dtype), true).is_none(), "a residual of another dtype");
    assert!(try_conv2d(&conv, &x, Some(&residual), true).is_some());
    crate::cpu::force_generic(Some(true));
    let forced = try_conv2d(&conv, &x, Some(&residual), true).is_none();
    crate::cpu::force_generic(None);
    assert!(forced, "generic kernels forced: the dedicated kernel took it");
}

#[test]
fn fused_residual_and_relu_match_the_separate_operations() {
    let ad = cpu().autodiff();
    let mut positives = 0;
    for (ci, co, k, s, p, bias, h, w) in CASES {
        let conv = make(ci, co, k, s, p, bias, DType::F64, &ad);
        let x0 = Tensor::<4>::random([2, ci, h, w], Distribution::Uniform(-1.0, 1.0), (&ad, DType::F64));
        let dims = conv.forward(x0.clone()).dims();
        let r0 = Tensor::<4>::random(dims, Distribution::Uniform(-1.0, 1.0), (&ad, DType::F64));
        let upstream = Tensor::<4>::random(dims, Distribution::Uniform(-1.0, 1.0), (&ad, DType::F64));
        for with_residual in [false, true] {
            let run = |fast: bool| {
                let x = x0.clone().detach().require_grad();
                let r = r0.clone().detach().require_grad();
                let residual = with_residual.then(|| r.clone());
                let y = if fast {
                    conv2d_relu(&conv, x.clone(), residual)
                } else {
                    let y = conv.forward(x.clone());
                    burn::tensor::activation::relu(match residual {
                        Some(r) => y + r,
                        None => y,
                    })
                };
                let grads = (y.clone() * upstream.clone()).sum().backward();
                let gr = with_residual.then(|| to_vec(r.grad(&grads).unwrap()));
                (to_vec(y), to_vec(x.grad(&grads).unwrap()), to_vec(conv.weight.grad(&grads).unwrap()), gr)
            };
            let (a, b) = (run(true), run(false));
            let label = format!("case {ci} {co} {k:?} {s} {p:?}, residual {with_residual}");
            // Non-negative in every case; positive somewhere over all cases (a case's
            // dozen outputs of random data may all be clipped, about once in 4000 runs).
            assert!(a.0.iter().all(|v| *v >= 0.0), "{label}: not a ReLU output");
            positives += a.0.iter().filter(|v| **v > 0.0).count();
            for (name, x, y) in [("output", &a.0, &b.0), ("input gradient", &a.1, &b.1), ("weight gradient", &a.2, &b.2)] {
                assert!(max_diff(x, y) < 1e-11, "{label}: {name} differs by {}", max_diff(x, y));
            }
            if let (Some(x), Some(y)) = (&a.3, &b.3) {
                assert!(max_diff(x, y) < 1e-12, "{label}: residual gradient differs by {}", max_diff(x, y));
            }
        }
    }
    assert!(positives > 0, "the fused ReLU passed nothing positive in any case");
}

/// (C_in, C_out, kernel, stride, padding, B, H, W) for the bf16 kernel: the f32 cases'
/// shapes plus sizes that exercise its tiles: inner dimensions and channel counts that
/// are and are not multiples of the tiles (32 and 16: the weight read in place or
/// padded), one output channel (a disparity head), 48 channels (a 16-row tail), more
/// pixels than one task (several pixel tiles), and a deep layer at batch 1 (few pixels,
/// channels split across tasks); the first seven on AMX (the head's rows narrower than
/// the direct kernel's 32), the last two (16 and 1 output channels, rows of 40 and 48)
/// on the direct f32 route that narrow bf16 layers take.
const BF16_CASES: [(usize, usize, [usize; 2], usize, [usize; 2], usize, usize, usize); 9] = [
    (3, 64, [7, 7], 2, [3, 3], 2, 20, 30),
    (32, 64, [1, 1], 1, [0, 0], 1, 9, 13),
    (16, 1, [3, 3], 1, [1, 1], 2, 40, 24),
    (33, 48, [3, 3], 1, [1, 1], 1, 17, 19),
    (64, 32, [3, 3], 1, [1, 1], 1, 72, 64),
    (256, 512, [1, 1], 2, [0, 0], 1, 9, 16),
    (512, 128, [3, 3], 1, [1, 1], 1, 5, 8),
    (8, 16, [3, 3], 1, [1, 1], 1, 6, 40),
    (16, 1, [3, 3], 1, [1, 1], 2, 5, 48),
];

/// The bf16 kernel's output against an f64 convolution of the same operands rounded to
/// bf16 (what AMX multiplies), with and without residual and ReLU: only the f32
/// accumulation differs, far below bf16's own rounding (which a wrong rounding mode,
/// a dropped or shifted tile would exceed). For the narrow layers the direct f32 kernel
/// takes, the weight is widened to f32 and the input is not rounded. Where this CPU has
/// no AMX or the dedicated kernels are off, the kernel must decline (burn's path, with
/// the weight widened, is `model::layers`' and tested there).
#[test]
fn bf16_convolution_equals_the_f64_convolution_of_rounded_operands() {
    let dev = cpu();
    for generic in [false, true] {
        for (ci, co, k, s, p, b, h, w) in
            BF16_CASES.into_iter().chain(CASES.into_iter().map(|(ci, co, k, s, p, _, h, w)| (ci, co, k, s, p, 2, h, w)))
        {
            #[cfg(target_arch = "x86_64")]
            let on_amx = !super::direct::takes_bf16(&Geom::from_sizes([b, ci, h, w], [co, k[0], k[1]], [s, s], p));
            #[cfg(not(target_arch = "x86_64"))]
            let on_amx = true;
            let rounds_input = bf16_available() && !generic && on_amx;
            let conv = make(ci, co, k, s, p, true, DType::F32, &dev);
            let x = Tensor::<4>::random([b, ci, h, w], Distribution::Uniform(-1.0, 1.0), &dev);
            let out = conv.forward(x.clone()).dims();
            let r = Tensor::<4>::random(out, Distribution::Uniform(-1.0, 1.0), &dev);
            let mut half = conv.clone();
            half.weight = half.weight.map(|w| w.cast(DType::BF16));
            let mut exact = conv.clone();
            exact.weight = half.weight.clone().map(|w| w.cast(DType::F64));
            exact.bias = exact.bias.map(|b| b.map(|b| b.cast(DType::F64)));
            let x64 = if rounds_input { x.clone().cast(DType::BF16) } else { x.clone() }.cast(DType::F64);
            for (residual, relu) in [(false, false), (true, true), (false, true)] {
                crate::cpu::force_generic(Some(generic));
                let ours = try_conv2d(&half, &x, residual.then_some(&r), relu);
                crate::cpu::force_generic(None);
                let Some(ours) = ours else {
                    assert!(generic || !bf16_available(), "the bf16 kernel declined on a CPU with AMX");
                    continue;
                };
                assert!(!generic && bf16_available(), "the bf16 kernel ran without AMX or with the generic kernels forced");
                let mut expect = exact.forward(x64.clone());
                if residual {
                    expect = expect + r.clone().cast(DType::F64);
                }
                if relu {
                    expect = burn::tensor::activation::relu(expect);
                }
                assert_eq!(ours.dims(), out);
                let (ours, expect) = (to_vec(ours), to_vec(expect));
                let scale = expect.iter().fold(1.0f64, |m, v| m.max(v.abs()));
                let d = max_diff(&ours, &expect);
                let label = format!("case {ci} {co} {k:?} s{s} {p:?} b{b} {h}x{w}, residual {residual}, relu {relu}, generic {generic}");
                assert!(d < 2e-6 * scale * ((ci * k[0] * k[1]) as f64).sqrt(), "{label}: max difference {d} (scale {scale})");
                // The bf16 rounding of the operands is visible against the f32 convolution.
                if rounds_input && !relu && ci * k[0] * k[1] >= 64 {
                    let d32 = max_diff(&ours, &to_vec(conv.forward(x.clone()) + if residual { r.clone() } else { r.zeros_like() }));
                    assert!(d32 > 1e-4 * scale, "{label}: bf16 result equals the f32 one ({d32}): not rounded?");
                }
            }
        }
    }
}

/// Geometries the direct kernels take (x86-64 with AVX-512, or AVX2 and FMA): (B, C_in, C_out, kernel,
/// stride, padding, H, W): every channel-block size (8, 4, 2, 1 and their sums), rows
/// that end in a partial vector (W_out 33, 35, 37, 50), kernels of 1x1 to 7x7 (a last
/// weight-gradient group of one, two and three taps), unpadded and over-padded, and
/// strides of 2 (both axes or one: the band's column phases) and 3.
const DIRECT_CASES: [(usize, usize, usize, [usize; 2], [usize; 2], [usize; 2], usize, usize); 13] = [
    (2, 3, 8, [3, 3], [1, 1], [1, 1], 5, 32),
    (1, 5, 15, [3, 3], [1, 1], [1, 1], 4, 37),
    (2, 2, 1, [5, 3], [1, 1], [2, 1], 6, 50),
    (1, 9, 31, [3, 3], [1, 1], [1, 1], 3, 64),
    (1, 4, 7, [1, 3], [1, 1], [0, 1], 3, 40),
    (2, 6, 3, [3, 1], [1, 1], [1, 0], 4, 33),
    (1, 3, 9, [7, 7], [1, 1], [3, 3], 9, 34),
    (1, 2, 2, [3, 3], [1, 1], [0, 0], 4, 35),
    (2, 3, 16, [7, 7], [2, 2], [3, 3], 9, 64),
    (1, 4, 5, [5, 5], [2, 2], [2, 2], 7, 70),
    (1, 3, 6, [3, 3], [1, 2], [1, 1], 5, 64),
    (1, 5, 4, [1, 1], [2, 2], [0, 0], 5, 66),
    (2, 2, 3, [3, 3], [3, 3], [1, 1], 8, 100),
];

/// f64 copies of f32 values.
fn widened(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

/// Values in [-1, 1) drawn from `seed`, as f32.
fn values(len: usize, seed: usize) -> Vec<f32> {
    (0..len).map(|i| ((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0).collect()
}

#[cfg(target_arch = "x86_64")]
#[test]
fn direct_kernels_match_an_f64_reference() {
    // Every kernel set this CPU runs (AVX-512 and AVX2 on an AVX-512 machine).
    let isas = direct::Isa::detected();
    if isas.is_empty() {
        eprintln!("skipped: this CPU has neither AVX-512F nor AVX2 with FMA, the direct kernels do not run");
        return;
    }
    for isa in isas {
        for (case, (b, ci, co, k, st, p, h, w)) in DIRECT_CASES.into_iter().enumerate() {
            let (xs, ws, bs) = (values(b * ci * h * w, case), values(co * ci * k[0] * k[1], case + 50), values(co, case + 90));
            let g = Geom::from_sizes([b, ci, h, w], [co, k[0], k[1]], st, p);
            let (x64, w64, b64) = (widened(&xs), widened(&ws), widened(&bs));
            let res = values(b * co * g.n(), case + 130);
            let dy = values(b * co * g.n(), case + 170);
            let label = format!("{isa:?}, case {case}: B {b}, C_in {ci}, C_out {co}, kernel {k:?}, stride {st:?}, pad {p:?}, {h}x{w}");
            for (bias, residual, relu) in [(false, false, false), (true, false, true), (true, true, true), (false, true, false)] {
                let ours = direct::convolve_with(isa, &xs, &ws, bias.then_some(&bs[..]), residual.then_some(&res[..]), relu, &g)
                    .unwrap_or_else(|| panic!("{label}: the direct kernel did not take it"));
                let reference =
                    compute::convolve_gemm(&x64, &w64, bias.then_some(&b64[..]), residual.then_some(&widened(&res)[..]), relu, &g);
                let d = max_diff(&widened(&ours), &reference);
                assert!(d < 2e-6 * g.k() as f64, "{label}, bias {bias}, residual {residual}, relu {relu}: forward differs from f64 by {d}");
            }
            let ours = direct::weight_grad_with(isa, &xs, &dy, &g)
                .unwrap_or_else(|| panic!("{label}: the direct weight gradient did not take it"));
            let reference = compute::weight_grad_gemm(&x64, &widened(&dy), &g);
            let d = max_diff(&widened(&ours), &reference);
            assert!(d < 2e-6 * (b * g.n()) as f64, "{label}: weight gradient differs from f64 by {d}");
        }
    }
}

/// The channel blocks change no bit: each output channel of a direct convolution (and
/// each channel's weight gradient) equals, bit for bit, the same channel convolved on
/// its own (a one-channel block), whatever block it fell in, on every kernel set this
/// CPU runs. (The f64 reference above bounds the error; this pins the order of the
/// sums, which the results of training depend on.)
#[cfg(target_arch = "x86_64")]
#[test]
fn direct_kernels_channel_blocks_change_no_bit() {
    for isa in direct::Isa::detected() {
        for (case, (b, ci, co, k, st, p, h, w)) in DIRECT_CASES.into_iter().enumerate().filter(|(_, c)| c.2 > 1) {
            let g = Geom::from_sizes([b, ci, h, w], [co, k[0], k[1]], st, p);
            let (n, kk) = (g.n(), g.k());
            let (xs, ws, bs) = (values(b * ci * h * w, case), values(co * kk, case + 50), values(co, case + 90));
            let (res, dy) = (values(b * co * n, case + 130), values(b * co * n, case + 170));
            let one = Geom::from_sizes([b, ci, h, w], [1, k[0], k[1]], st, p);
            let channel = |v: &[f32], j: usize| -> Vec<f32> { (0..b).flat_map(|i| v[(i * co + j) * n..][..n].to_vec()).collect() };
            let all = direct::convolve_with(isa, &xs, &ws, Some(&bs), Some(&res), true, &g).expect("direct forward");
            let all_dw = direct::weight_grad_with(isa, &xs, &dy, &g).expect("direct weight gradient");
            for j in 0..co {
                let alone = direct::convolve_with(isa, &xs, &ws[j * kk..][..kk], Some(&bs[j..=j]), Some(&channel(&res, j)), true, &one)
                    .expect("direct forward, one channel");
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&channel(&all, j)), bits(&alone), "{isa:?}, case {case}: forward channel {j} of {co}");
                let alone_dw = direct::weight_grad_with(isa, &xs, &channel(&dy, j), &one).expect("direct weight gradient, one channel");
                assert_eq!(bits(&all_dw[j * kk..][..kk]), bits(&alone_dw), "{isa:?}, case {case}: weight gradient channel {j} of {co}");
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[test]
fn direct_kernels_leave_other_geometries_to_the_gemm() {
    let g = |co: usize, stride: usize, kh: usize, w: usize| Geom::from_sizes([1, 2, 4, w], [co, kh, kh], [stride, stride], [kh / 2; 2]);
    let xs = vec![0f32; 2 * 4 * 64];
    let ws = |co: usize, kh: usize| vec![0f32; co * 2 * kh * kh];
    // Pointwise (the GEMM reads the image in place), narrow rows (also after a stride),
    // too many channels; and f64 values.
    for (label, geom) in
        [("1x1", g(4, 1, 1, 64)), ("W_out 16", g(4, 1, 3, 16)), ("W_out 31 at stride 2", g(4, 2, 3, 62)), ("65 channels", g(65, 1, 3, 64))]
    {
        assert!(
            direct::convolve(&xs[..2 * 4 * geom.w], &ws(geom.co, geom.kh), None, None, false, &geom).is_none(),
            "{label}: the direct forward took it"
        );
    }
    assert!(
        direct::weight_grad(&xs, &vec![0f32; 33 * 4 * 64], &g(33, 1, 3, 64)).is_none(),
        "33 channels: the direct weight gradient took it"
    );
    let x64 = vec![0f64; 2 * 4 * 64];
    assert!(direct::convolve(&x64, &vec![0f64; 4 * 18], None, None, false, &g(4, 1, 3, 64)).is_none(), "f64: the direct forward took it");
}

/// The f32 convolution under autodiff, where the direct kernels run its forward, input
/// and weight gradients, against burn's.
#[test]
fn f32_gradients_through_the_direct_kernels_match_burns() {
    let ad = cpu().autodiff();
    let conv = make(5, 6, [3, 3], 1, [1, 1], true, DType::F32, &ad);
    let x0 = Tensor::<4>::random([2, 5, 6, 40], Distribution::Uniform(-1.0, 1.0), (&ad, DType::F32));
    let upstream = Tensor::<4>::random([2, 6, 6, 40], Distribution::Uniform(-1.0, 1.0), (&ad, DType::F32));
    let run = |fast: bool| {
        let x = x0.clone().detach().require_grad();
        let y = if fast { conv2d_relu(&conv, x.clone(), None) } else { burn::tensor::activation::relu(conv.forward(x.clone())) };
        let grads = (y.clone() * upstream.clone()).sum().backward();
        [
            to_vec(y),
            to_vec(x.grad(&grads).unwrap()),
            to_vec(conv.weight.grad(&grads).unwrap()),
            to_vec(conv.bias.as_ref().unwrap().grad(&grads).unwrap()),
        ]
    };
    let (ours, theirs) = (run(true), run(false));
    for (name, a, b) in [
        ("output", &ours[0], &theirs[0]),
        ("input gradient", &ours[1], &theirs[1]),
        ("weight gradient", &ours[2], &theirs[2]),
        ("bias gradient", &ours[3], &theirs[3]),
    ] {
        let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
        assert!(max_diff(a, b) < 1e-5 * scale, "{name} differs by {} (scale {scale})", max_diff(a, b));
    }
}

/// `t` with every value rounded to the nearest bf16, as f32 (a graph leaf).
fn rounded(t: Tensor<4>) -> Tensor<4> {
    t.cast(DType::BF16).cast(DType::F32).detach()
}

#[test]
fn bf16_products_equal_the_f32_convolution_of_rounded_operands() {
    let ad = cpu().autodiff();
    // Through the GEMM (3x3 stride 1, 1x1 strided: col2im), the direct kernels (rows of
    // 40) and a strided 3x3; the second with a ReLU (its mask from the bf16 output).
    let cases = [(3, 5, 3, 1, 1, 9, 13), (4, 6, 3, 1, 1, 6, 40), (5, 7, 1, 2, 0, 9, 11), (4, 6, 3, 2, 1, 9, 12)];
    for (i, (ci, co, k, s, p, h, w)) in cases.into_iter().enumerate() {
        let relu = i == 1;
        let conv = make(ci, co, [k, k], s, [p, p], true, DType::F32, &ad);
        let x0 = Tensor::<4>::random([2, ci, h, w], Distribution::Uniform(-1.0, 1.0), (&ad, DType::F32));
        let out_dims = conv.forward(x0.clone()).dims();
        let upstream = Tensor::<4>::random(out_dims, Distribution::Uniform(-1.0, 1.0), (&ad, DType::F32));
        let run = |conv: &Conv2d, x0: Tensor<4>, upstream: Tensor<4>, bf16: bool| {
            let x = x0.detach().require_grad();
            let y = with_bf16_products(bf16, || try_conv2d(conv, &x, None, relu).expect("the dedicated convolution takes it"));
            // The backward outside the scope: each convolution keeps its setting.
            let grads = (y.clone() * upstream).sum().backward();
            [
                to_vec(y),
                to_vec(x.grad(&grads).unwrap()),
                to_vec(conv.weight.grad(&grads).unwrap()),
                to_vec(conv.bias.as_ref().unwrap().grad(&grads).unwrap()),
            ]
        };
        let ours = run(&conv, x0.clone(), upstream.clone(), true);
        let mut conv_rounded = conv.clone();
        conv_rounded.weight = Param::from_tensor(rounded(conv.weight.val().detach()));
        let reference = run(&conv_rounded, rounded(x0.clone()), rounded(upstream.clone()), false);
        let f32_run = run(&conv, x0, upstream, false);
        for (j, name) in ["output", "input gradient", "weight gradient", "bias gradient"].iter().enumerate() {
            let label = format!("case {i} ({ci}, {co}, {k}, stride {s})");
            assert_eq!(ours[j], reference[j], "{label}: the {name} is not the f32 one of bf16-rounded operands");
            // Rounding happened (the f32 run differs), by about bf16's resolution (but for
            // the ReLU's gradients: an output near 0 may change sign, and its gradient
            // with it).
            if relu && j > 0 {
                continue;
            }
            let scale = f32_run[j].iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let d = max_diff(&ours[j], &f32_run[j]);
            assert!(d > 0.0 && d < 0.02 * scale, "{label}: the {name} differs from f32's by {d} (scale {scale})");
        }
    }
}

#[test]
fn bf16_products_need_the_dedicated_convolution() {
    crate::cpu::force_generic(Some(true));
    let supported = bf16_products_supported();
    crate::cpu::force_generic(None);
    assert!(!supported, "burn's convolution has no bf16 products");
}
