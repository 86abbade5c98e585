//! Differentiable inverse warping (view synthesis).

use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};
use burn::tensor::{Bool, Tensor};

use super::projection::rigid_flow;

/// Options of [`inverse_warp`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WarpOptions {
    /// Mark pixels whose point projects behind the source camera or outside the source
    /// image as invalid (SPEC default, `true`). With `false`, GeoNet's behaviour: every
    /// pixel is valid and samples outside the image read 0 (mid-grey in [-1, 1]).
    pub validity_mask: bool,
}

impl Default for WarpOptions {
    fn default() -> Self {
        Self { validity_mask: true }
    }
}

/// The result of warping a source view into the reference view.
#[derive(Debug, Clone)]
pub struct InverseWarp {
    /// The synthesised reference view `I_hat_{s->r}(p) = I_s(p_s)`, `[batch, C, H, W]`;
    /// 0 where the sample falls outside the source image.
    pub image: Tensor<4>,
    /// 1 where the synthesised pixel is valid, 0 elsewhere, `[batch, 1, H, W]`. Carries
    /// no gradient.
    pub valid: Tensor<4>,
    /// The rigid flow `p_s - p` in pixels, `[batch, 2, H, W]` (channel 0 = x).
    pub flow: Tensor<4>,
    /// Where each reference pixel lands in the source image, `p + flow`, `[batch, 2, H, W]`.
    pub pix_in_src: Tensor<4>,
}

/// Bilinearly samples `image` at pixel coordinates `pix` (x = column, y = row, pixel
/// centres at integers); samples outside the image blend with zeros.
///
/// Differentiable with respect to both `image` and `pix`. On the CPU (flex) backend in
/// f32 / f64 this runs the dedicated kernel of [`super::sampler`] (the
/// environment variable `INDOOR_GEONET_GENERIC_KERNELS=1` or
/// [`crate::cpu::force_generic`] selects the generic path, for comparisons); else
/// [`bilinear_sample_generic`].
///
/// # Shapes
/// - `image`: `[batch, C, H_in, W_in]`
/// - `pix`: `[batch, 2, H_out, W_out]`, channel 0 = x in [0, W_in-1], 1 = y in [0, H_in-1]
/// - output: `[batch, C, H_out, W_out]`
pub fn bilinear_sample(image: Tensor<4>, pix: Tensor<4>) -> Tensor<4> {
    check_sample_shapes(&image, &pix);
    if let Some(out) = crate::cpu::sampler::try_sample(&image, &pix) {
        return out;
    }
    bilinear_sample_generic(image, pix)
}

fn check_sample_shapes(image: &Tensor<4>, pix: &Tensor<4>) {
    let [batch, _, h_in, w_in] = image.dims();
    let [pb, two, _, _] = pix.dims();
    assert!(pb == batch && two == 2, "pix must be [batch={batch}, 2, H, W], got {:?}", pix.dims());
    assert!(h_in > 1 && w_in > 1, "bilinear_sample needs an image of at least 2x2, got {h_in}x{w_in}");
}

/// [`bilinear_sample`] through burn's `grid_sample_2d` (any backend): the coordinates are
/// normalised to [-1, 1] with `align_corners = true` and zero padding.
pub fn bilinear_sample_generic(image: Tensor<4>, pix: Tensor<4>) -> Tensor<4> {
    check_sample_shapes(&image, &pix);
    let [batch, _, h_in, w_in] = image.dims();
    let [_, _, h_out, w_out] = pix.dims();
    let x = pix.clone().slice([0..batch, 0..1, 0..h_out, 0..w_out]);
    let y = pix.slice([0..batch, 1..2, 0..h_out, 0..w_out]);
    let x_norm = x.mul_scalar(2.0 / (w_in - 1) as f64).sub_scalar(1.0).reshape([batch, h_out, w_out, 1]);
    let y_norm = y.mul_scalar(2.0 / (h_in - 1) as f64).sub_scalar(1.0).reshape([batch, h_out, w_out, 1]);
    // Built contiguous (a concatenation on the last axis), not as a permuted view: burn
    // 0.22.1's wgpu `grid_sample_2d` reads the grid as if contiguous and samples wrong
    // places from a permuted one (tests/wgpu.rs).
    let grid = Tensor::cat(vec![x_norm, y_norm], 3);
    let options =
        GridSampleOptions::new(InterpolateMode::Bilinear).with_padding_mode(GridSamplePaddingMode::Zeros).with_align_corners(true);
    image.grid_sample_2d(grid, options)
}

/// 1 where `pix` lies inside an `height x width` image (0 <= x <= W-1, 0 <= y <= H-1),
/// 0 elsewhere, in the dtype of `pix`. Carries no gradient.
///
/// # Shapes
/// - `pix`: `[batch, 2, H_out, W_out]`; output `[batch, 1, H_out, W_out]`
pub fn in_image_mask(pix: Tensor<4>, height: usize, width: usize) -> Tensor<4> {
    let dtype = pix.dtype();
    in_image_bool(pix, height, width).float().cast(dtype)
}

fn in_image_bool(pix: Tensor<4>, height: usize, width: usize) -> Tensor<4, Bool> {
    let [batch, _, h, w] = pix.dims();
    let pix = pix.detach();
    let x = pix.clone().slice([0..batch, 0..1, 0..h, 0..w]);
    let y = pix.slice([0..batch, 1..2, 0..h, 0..w]);
    let inside_x = x.clone().greater_equal_elem(0.0).bool_and(x.lower_equal_elem((width - 1) as f64));
    let inside_y = y.clone().greater_equal_elem(0.0).bool_and(y.lower_equal_elem((height - 1) as f64));
    inside_x.bool_and(inside_y)
}

/// Warps `src_image` into the reference view through the reference depth and the
/// relative pose (SPEC "Geometry"): `I_hat(p) = I_src(K (R D_ref(p) K^-1 p + t))`.
///
/// # Shapes
/// - `src_image`: `[batch, C, H_s, W_s]`, the neighbour view (usually H_s = H, W_s = W)
/// - `depth_ref_m`: `[batch, 1, H, W]`, reference depth in metres
/// - `src_from_ref`: `[batch, 4, 4]`, T_{r->s}
/// - `k`: `[batch, 3, 3]`, intrinsics of both views at this size
pub fn inverse_warp(
    src_image: Tensor<4>,
    depth_ref_m: Tensor<4>,
    src_from_ref: Tensor<3>,
    k: Tensor<3>,
    options: WarpOptions,
) -> InverseWarp {
    let [_, _, src_height, src_width] = src_image.dims();
    let [_, _, height, width] = depth_ref_m.dims();
    let dtype = depth_ref_m.dtype();
    let (flow, depth_in_src) = rigid_flow(depth_ref_m, src_from_ref, k);
    let grid =
        super::pixel_grid(height, width, &flow.device(), dtype).slice([0..1, 0..2, 0..height * width]).reshape([1, 2, height, width]);
    let pix_in_src = flow.clone() + grid;
    let image = bilinear_sample(src_image, pix_in_src.clone());
    let valid = if options.validity_mask {
        let in_front = depth_in_src.detach().greater_elem(super::projection::MIN_PROJECTION_DEPTH_M);
        let inside = in_image_bool(pix_in_src.clone(), src_height, src_width);
        in_front.bool_and(inside).float().cast(dtype)
    } else {
        depth_in_src.detach().ones_like()
    };
    InverseWarp { image, valid, flow, pix_in_src }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Intrinsics, pose_vec_to_transform};
    use crate::test_util::{PlaneScene, check_gradient, cpu, tensor, to_vec};
    use burn::tensor::DType;

    const H: usize = 12;
    const W: usize = 16;

    fn k() -> Intrinsics {
        Intrinsics::new(14.0, 14.0, 7.5, 5.5)
    }

    fn warp_plane(scene: &PlaneScene, pose: [f64; 6], depth_ref: Option<Vec<f64>>) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let dev = cpu();
        let (src_img, _) = scene.render(&pose, H, W);
        let depth = depth_ref.unwrap_or_else(|| scene.render(&[0.0; 6], H, W).1);
        let out = inverse_warp(
            tensor(&src_img, [1, 3, H, W], &dev),
            tensor(&depth, [1, 1, H, W], &dev),
            pose_vec_to_transform(tensor(&pose, [1, 6], &dev)),
            k().to_tensor(1, &dev, DType::F64),
            WarpOptions::default(),
        );
        (to_vec(out.image), to_vec(out.valid), to_vec(out.flow))
    }

    #[test]
    fn identity_pose_is_the_identity_warp() {
        let scene = PlaneScene::new(k(), 2.0);
        let (img, valid, flow) = warp_plane(&scene, [0.0; 6], None);
        let (expect, _) = scene.render(&[0.0; 6], H, W);
        assert!(valid.iter().all(|&v| v == 1.0));
        assert!(flow.iter().all(|f| f.abs() < 1e-12));
        for (a, b) in img.iter().zip(&expect) {
            assert!((a - b).abs() < 1e-12);
        }
    }

    #[test]
    fn x_translation_of_a_fronto_parallel_plane_shifts_by_fx_tx_over_z() {
        let z = 2.0;
        let tx = 0.4;
        let scene = PlaneScene::new(k(), z);
        let (_, valid, flow) = warp_plane(&scene, [tx, 0.0, 0.0, 0.0, 0.0, 0.0], None);
        let shift = k().fx * tx / z; // 2.8 px
        for i in 0..H * W {
            assert!((flow[i] - shift).abs() < 1e-12, "flow x {}", flow[i]);
            assert!(flow[H * W + i].abs() < 1e-12, "flow y {}", flow[H * W + i]);
            // Valid exactly where x + shift stays inside the image.
            let x = (i % W) as f64;
            assert_eq!(valid[i], if x + shift <= (W - 1) as f64 { 1.0 } else { 0.0 });
        }
    }

    #[test]
    fn pure_rotation_warp_is_independent_of_depth() {
        let scene = PlaneScene::new(k(), 2.0);
        let pose = [0.0, 0.0, 0.0, 0.02, -0.05, 0.03];
        let near: Vec<f64> = (0..H * W).map(|i| 0.5 + (i % 7) as f64 * 0.1).collect();
        let far: Vec<f64> = (0..H * W).map(|i| 5.0 + (i % 5) as f64).collect();
        let (a, va, _) = warp_plane(&scene, pose, Some(near));
        let (b, vb, _) = warp_plane(&scene, pose, Some(far));
        assert_eq!(va, vb);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-9);
        }
    }

    #[test]
    fn warping_a_rendered_neighbour_reproduces_the_reference() {
        let scene = PlaneScene::new(k(), 2.5);
        let pose = [0.1, -0.05, 0.15, 0.02, 0.04, -0.03];
        let (img, valid, _) = warp_plane(&scene, pose, None);
        let (reference, _) = scene.render(&[0.0; 6], H, W);
        let mut err = 0.0;
        let mut n = 0;
        for c in 0..3 {
            for i in 0..H * W {
                if valid[i] > 0.0 {
                    err += (img[c * H * W + i] - reference[c * H * W + i]).abs();
                    n += 1;
                }
            }
        }
        assert!(n > 3 * H * W / 2, "too few valid pixels: {n}");
        // Bilinear interpolation of a smooth texture: small mean error (range [-1, 1]).
        assert!(err / (n as f64) < 0.02, "mean error {}", err / n as f64);
    }

    #[test]
    fn photometric_gradient_in_the_pose_matches_finite_differences_at_the_recipes_size() {
        // What PoseNet learns from: d(masked mean photometric error)/d(pose) through the
        // warp, at 48x64 (the 7-Scenes and demo recipe), for every rotation and
        // translation component, at a pose off the optimum (the source rendered 2
        // degrees and a few cm away from the pose differentiated at).
        let (h, w) = (48, 64);
        let k = Intrinsics::new(52.5, 52.5, 31.5, 23.5);
        let scene = PlaneScene::new(k, 2.0);
        let truth = [0.04, -0.02, 0.03, 0.015, -0.035, 0.01];
        // Every component non-zero: at a pure x-translation every sample's y would be an
        // integer, where bilinear sampling has a kink (autodiff takes one side of it,
        // a central difference the mean of both).
        let at = [0.01, 0.005, -0.01, 0.003, 0.004, -0.002];
        let dev = cpu();
        let (src_img, _) = scene.render(&truth, h, w);
        let (ref_img, depth) = scene.render(&[0.0; 6], h, w);
        let src = tensor(&src_img, [1, 3, h, w], &dev);
        let reference = tensor(&ref_img, [1, 3, h, w], &dev);
        let depth_t = tensor(&depth, [1, 1, h, w], &dev);
        let kt = k.to_tensor(1, &dev, DType::F64);
        let warp = |p: Tensor<2>| {
            let device = p.device();
            inverse_warp(
                src.clone().to_device(&device),
                depth_t.clone().to_device(&device),
                pose_vec_to_transform(p),
                kt.clone().to_device(&device),
                WarpOptions::default(),
            )
        };
        // The validity mask carries no gradient (as in the loss); held at the pose
        // differentiated at, so that a pixel crossing the border within a finite
        // difference's step does not make the mean jump.
        let valid = warp(tensor(&at, [1, 6], &dev)).valid;
        let objective = |p: Tensor<2>| {
            let device = p.device();
            let out = warp(p);
            let error = crate::loss::photometric_error(reference.clone().to_device(&device), out.image, 0.85);
            let mask = valid.clone().to_device(&device);
            (error * mask.clone()).sum().div(mask.sum()).reshape([1])
        };
        check_gradient(&at, [1, 6], objective, 1e-6, 1e-4);
        // And the gradient points the right way: a small step against it lowers the error.
        let ad = cpu().autodiff();
        let p = tensor(&at, [1, 6], &ad).require_grad();
        let e0 = objective(p.clone());
        let g = to_vec(p.grad(&e0.backward()).expect("gradient"));
        let norm = g.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(norm > 0.0);
        let stepped: Vec<f64> = at.iter().zip(&g).map(|(a, gi)| a - 1e-3 * gi / norm).collect();
        let (before, after) = (to_vec(objective(tensor(&at, [1, 6], &dev)))[0], to_vec(objective(tensor(&stepped, [1, 6], &dev)))[0]);
        assert!(after < before, "a step down the gradient raised the error: {before} -> {after}");
    }

    #[test]
    fn behind_the_camera_is_invalid() {
        let scene = PlaneScene::new(k(), 1.0);
        // Move the source camera 2 m forward: the plane at 1 m is behind it.
        let (_, valid, _) = warp_plane(&scene, [0.0, 0.0, -2.0, 0.0, 0.0, 0.0], None);
        assert!(valid.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn gradients_match_finite_differences() {
        let scene = PlaneScene::new(k(), 2.0);
        let pose = [0.05, -0.03, 0.08, 0.01, 0.02, -0.015];
        let (src_img, _) = scene.render(&pose, H, W);
        let depth = scene.render(&[0.0; 6], H, W).1;
        let dev = cpu();
        let src = tensor(&src_img, [1, 3, H, W], &dev);
        let weights: Vec<f64> = (0..3 * H * W).map(|i| ((i * 7) % 5) as f64 - 2.0).collect();
        let wt = tensor(&weights, [1, 3, H, W], &dev);
        let kt = k().to_tensor(1, &dev, DType::F64);
        // With respect to the depth map.
        let pose_t = tensor(&pose, [1, 6], &dev);
        check_gradient(
            &depth,
            [1, 1, H, W],
            |d| {
                let device = d.device();
                let out = inverse_warp(
                    src.clone().to_device(&device),
                    d,
                    pose_vec_to_transform(pose_t.clone().to_device(&device)),
                    kt.clone().to_device(&device),
                    WarpOptions::default(),
                );
                (out.image * wt.clone().to_device(&device)).sum().reshape([1])
            },
            1e-6,
            1e-5,
        );
        // With respect to each pose component.
        let depth_t = tensor(&depth, [1, 1, H, W], &dev);
        check_gradient(
            &pose,
            [1, 6],
            |p| {
                let device = p.device();
                let out = inverse_warp(
                    src.clone().to_device(&device),
                    depth_t.clone().to_device(&device),
                    pose_vec_to_transform(p),
                    kt.clone().to_device(&device),
                    WarpOptions::default(),
                );
                (out.image * wt.clone().to_device(&device)).sum().reshape([1])
            },
            1e-6,
            1e-5,
        );
    }
}
