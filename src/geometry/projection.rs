//! Back-projection, projection and rigid flow.

use burn::tensor::{DType, Device, Tensor, TensorData};

/// Smallest camera depth used as a divisor when projecting, metres. Points closer than
/// this (or behind the camera) are marked invalid by [`super::inverse_warp`]; the clamp
/// only keeps their (discarded) pixel coordinates finite.
pub(crate) const MIN_PROJECTION_DEPTH_M: f64 = 1e-3;

/// Homogeneous pixel coordinates `(x = j, y = i, 1)` of an `height x width` image,
/// row-major (index `i * width + j`).
///
/// # Shapes
/// - output: `[1, 3, height * width]`
pub fn pixel_grid(height: usize, width: usize, device: &Device, dtype: DType) -> Tensor<3> {
    let n = height * width;
    let mut data = vec![0f32; 3 * n];
    for i in 0..height {
        for j in 0..width {
            data[i * width + j] = j as f32;
            data[n + i * width + j] = i as f32;
            data[2 * n + i * width + j] = 1.0;
        }
    }
    Tensor::from_data(TensorData::new(data, [1, 3, n]), (device, dtype))
}

/// Back-projects a depth map to 3D points in its camera frame: `P = D(p) K^-1 p`.
///
/// # Shapes
/// - `depth_m`: `[batch, 1, H, W]`, camera z in metres
/// - `k_inv`: `[batch, 3, 3]`, inverse intrinsics of the depth map's image
/// - output: `points_in_cam`, `[batch, 3, H*W]`, metres
pub fn backproject(depth_m: Tensor<4>, k_inv: Tensor<3>) -> Tensor<3> {
    let [batch, _, height, width] = depth_m.dims();
    let grid = pixel_grid(height, width, &depth_m.device(), depth_m.dtype());
    let rays = k_inv.matmul(grid.expand([batch, 3, height * width]));
    rays * depth_m.reshape([batch, 1, height * width])
}

/// Transforms points into another camera and projects them with its intrinsics.
///
/// Returns the pixel coordinates and the camera depth of every point in the
/// destination camera. Depths are clamped to a small positive value before the
/// division, so the pixels of points behind the camera are finite but meaningless:
/// test `depth > 0` (as [`super::inverse_warp`] does) before using them.
///
/// # Shapes
/// - `points_in_src`: `[batch, 3, N]`, metres
/// - `k_dst`: `[batch, 3, 3]`, intrinsics of the destination image
/// - `dst_from_src`: `[batch, 4, 4]`, rigid
/// - output: `(pix_in_dst [batch, 2, N], depth_in_dst_m [batch, 1, N])`
pub fn project(points_in_src: Tensor<3>, k_dst: Tensor<3>, dst_from_src: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
    let [batch, _, n] = points_in_src.dims();
    let rot = dst_from_src.clone().slice([0..batch, 0..3, 0..3]);
    let trans = dst_from_src.slice([0..batch, 0..3, 3..4]);
    let points_in_dst = rot.matmul(points_in_src) + trans;
    let cam = k_dst.matmul(points_in_dst);
    let z = cam.clone().slice([0..batch, 2..3, 0..n]);
    let xy = cam.slice([0..batch, 0..2, 0..n]);
    let pix = xy / z.clone().clamp_min(MIN_PROJECTION_DEPTH_M);
    (pix, z)
}

/// The rigid flow `f(p) = p_src - p` of every reference pixel, with
/// `p_src ~ K (R D_ref(p) K^-1 p + t)` (SPEC "Geometry").
///
/// Returns the flow and the depth of each reference pixel's point in the source camera.
///
/// # Shapes
/// - `depth_ref_m`: `[batch, 1, H, W]`
/// - `src_from_ref`: `[batch, 4, 4]`
/// - `k`: `[batch, 3, 3]`, intrinsics shared by both views at this scale
/// - output: `(flow_px [batch, 2, H, W], depth_in_src_m [batch, 1, H, W])`, flow in
///   pixels of this scale, channel 0 = x, 1 = y
pub fn rigid_flow(depth_ref_m: Tensor<4>, src_from_ref: Tensor<3>, k: Tensor<3>) -> (Tensor<4>, Tensor<4>) {
    let [batch, _, height, width] = depth_ref_m.dims();
    let k_inv = invert_intrinsics(k.clone());
    let points_in_ref = backproject(depth_ref_m.clone(), k_inv);
    let (pix_in_src, z) = project(points_in_ref, k, src_from_ref);
    let grid = pixel_grid(height, width, &depth_ref_m.device(), depth_ref_m.dtype()).slice([0..1, 0..2, 0..height * width]);
    let flow = (pix_in_src - grid).reshape([batch, 2, height, width]);
    (flow, z.reshape([batch, 1, height, width]))
}

/// Inverts batched pinhole intrinsics in closed form:
/// `K^-1 = [[1/fx, 0, -cx/fx], [0, 1/fy, -cy/fy], [0, 0, 1]]`.
///
/// # Shapes
/// - `k`: `[batch, 3, 3]` with zero skew; output `[batch, 3, 3]`
pub fn invert_intrinsics(k: Tensor<3>) -> Tensor<3> {
    let [batch, _, _] = k.dims();
    let at = |r: usize, c: usize| k.clone().slice([0..batch, r..r + 1, c..c + 1]);
    let (fx, fy, cx, cy) = (at(0, 0), at(1, 1), at(0, 2), at(1, 2));
    let zero = fx.zeros_like();
    let one = fx.ones_like();
    let inv_fx = fx.recip();
    let inv_fy = fy.recip();
    let row0 = Tensor::cat(vec![inv_fx.clone(), zero.clone(), -(cx * inv_fx)], 2);
    let row1 = Tensor::cat(vec![zero.clone(), inv_fy.clone(), -(cy * inv_fy)], 2);
    let row2 = Tensor::cat(vec![zero.clone(), zero, one], 2);
    Tensor::cat(vec![row0, row1, row2], 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Intrinsics, pose_vec_to_transform};
    use crate::test_util::{assert_close_slices, cpu, tensor_2d, to_vec};

    #[test]
    fn backproject_then_project_is_identity() {
        let dev = cpu();
        let k = Intrinsics::new(50.0, 60.0, 3.5, 2.0);
        let kt = k.to_tensor(1, &dev, DType::F64);
        let depth = Tensor::<4>::from_data(
            TensorData::new((0..20).map(|v| 1.0 + v as f64 * 0.1).collect::<Vec<_>>(), [1, 1, 4, 5]),
            (&dev, DType::F64),
        );
        let pts = backproject(depth.clone(), invert_intrinsics(kt.clone()));
        let ident = pose_vec_to_transform(tensor_2d(&[0.0; 6], [1, 6], &dev));
        let (pix, z) = project(pts.clone(), kt, ident);
        let grid = pixel_grid(4, 5, &dev, DType::F64).slice([0..1, 0..2, 0..20]);
        assert_close_slices(&to_vec(pix), &to_vec(grid), 1e-12);
        assert_close_slices(&to_vec(z), &to_vec(depth), 1e-12);
        // A point at pixel (x=3, y=1) with depth d lies at ((3-cx)/fx d, (1-cy)/fy d, d).
        let p = to_vec(pts);
        let d = 1.0 + 8.0 * 0.1;
        let idx = 5 + 3;
        assert!((p[idx] - (3.0 - 3.5) / 50.0 * d).abs() < 1e-12);
        assert!((p[20 + idx] - (1.0 - 2.0) / 60.0 * d).abs() < 1e-12);
        assert!((p[40 + idx] - d).abs() < 1e-12);
    }

    #[test]
    fn intrinsics_inverse_is_exact() {
        let dev = cpu();
        let k = Intrinsics::new(50.0, 60.0, 3.5, 2.0).to_tensor(2, &dev, DType::F64);
        let eye = to_vec(invert_intrinsics(k.clone()).matmul(k));
        assert_close_slices(&eye, &[1., 0., 0., 0., 1., 0., 0., 0., 1., 1., 0., 0., 0., 1., 0., 0., 0., 1.], 1e-14);
    }
}
