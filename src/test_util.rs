//! Helpers shared by the unit tests: CPU tensors in f64 and finite differences.

use burn::tensor::{DType, Device, Tensor, TensorData};

/// The CPU (flex) device.
pub fn cpu() -> Device {
    Device::flex()
}

/// An f64 tensor of any rank from a flat slice.
pub fn tensor<const D: usize>(values: &[f64], shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values.to_vec(), shape), (device, DType::F64))
}

/// An f64 rank-2 tensor.
pub fn tensor_2d(values: &[f64], shape: [usize; 2], device: &Device) -> Tensor<2> {
    tensor(values, shape, device)
}

/// The values of a tensor as f64.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    t.into_data().try_into_vec_as::<f64>().expect("float tensor data")
}

/// Every float parameter of `module`, flattened in visiting order, as f64.
pub fn parameter_values<M: burn::module::Module>(module: &M) -> Vec<f64> {
    struct Collect(Vec<f64>);
    impl burn::module::ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            self.0.extend(to_vec(param.val()));
        }
    }
    let mut c = Collect(Vec::new());
    module.visit(&mut c);
    c.0
}

/// Asserts `|a - b| <= tol * max(1, |b|)` elementwise.
#[track_caller]
pub fn assert_close_slices(a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len(), "length differs");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol * y.abs().max(1.0), "index {i}: {x} vs {y} (tol {tol})");
    }
}

/// `max |a_i - b_i|` over two slices of one length (0 for empty ones); NaN where any
/// difference is NaN (`f64::max` alone would drop it and let a NaN pass a tolerance).
#[track_caller]
pub fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "length differs");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, |m, d| if d.is_nan() || m.is_nan() { f64::NAN } else { m.max(d) })
}

/// Checks the autodiff gradient of the scalar `f(x)` against central differences in
/// f64, at every element of `x` (or at `probe` evenly spaced elements when larger).
#[track_caller]
pub fn check_gradient<const D: usize>(x: &[f64], shape: [usize; D], f: impl Fn(Tensor<D>) -> Tensor<1>, eps: f64, tol: f64) {
    let ad = cpu().autodiff();
    let xt = tensor(x, shape, &ad).require_grad();
    let y = f(xt.clone());
    let grads = y.backward();
    let g = to_vec(xt.grad(&grads).expect("gradient of the input"));
    let plain = cpu();
    let eval = |v: &[f64]| to_vec(f(tensor(v, shape, &plain)))[0];
    let step = (x.len() / 40).max(1);
    let mut checked = 0;
    for i in (0..x.len()).step_by(step) {
        let mut xp = x.to_vec();
        xp[i] += eps;
        let mut xm = x.to_vec();
        xm[i] -= eps;
        let fd = (eval(&xp) - eval(&xm)) / (2.0 * eps);
        assert!((fd - g[i]).abs() <= tol * fd.abs().max(1.0), "element {i}: autodiff {} vs finite difference {fd}", g[i]);
        checked += 1;
    }
    assert!(checked > 0);
}

/// A textured plane `z = depth_m` in the reference camera frame, rendered exactly from
/// any camera pose: an analytic scene with known depth for geometry and loss tests.
pub struct PlaneScene {
    /// Intrinsics of every rendered view.
    pub k: crate::geometry::Intrinsics,
    /// Distance of the plane from the reference camera, metres.
    pub depth_m: f64,
}

impl PlaneScene {
    /// A plane at `depth_m` seen through `k`.
    pub fn new(k: crate::geometry::Intrinsics, depth_m: f64) -> Self {
        Self { k, depth_m }
    }

    /// Smooth colour texture in [-1, 1] at plane point (x, y), three channels.
    pub fn texture(x: f64, y: f64) -> [f64; 3] {
        [(3.0 * x + 1.0 * y).sin() * 0.8, (2.0 * y - 1.5 * x).cos() * 0.7, (2.5 * x * y + 0.5).sin() * 0.6]
    }

    /// Renders the view of a camera with pose `src_from_ref` (pose vector): planar
    /// `[3, H, W]` colours and `[H, W]` depth (camera z, metres; 0 where the ray misses).
    pub fn render(&self, src_from_ref: &[f64; 6], height: usize, width: usize) -> (Vec<f64>, Vec<f64>) {
        let m = crate::geometry::pose_vec_to_matrix(src_from_ref);
        let r = m.fixed_view::<3, 3>(0, 0).into_owned();
        let t = nalgebra::Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        // Camera centre and ray directions in the reference frame.
        let centre = -(r.transpose() * t);
        let n = height * width;
        let mut img = vec![0.0; 3 * n];
        let mut depth = vec![0.0; n];
        for i in 0..height {
            for j in 0..width {
                let ray_src = nalgebra::Vector3::new((j as f64 - self.k.cx) / self.k.fx, (i as f64 - self.k.cy) / self.k.fy, 1.0);
                let ray_ref = r.transpose() * ray_src;
                let lambda = (self.depth_m - centre.z) / ray_ref.z;
                if lambda <= 0.0 || !lambda.is_finite() {
                    continue;
                }
                let p = centre + ray_ref * lambda;
                let c = Self::texture(p.x, p.y);
                for ch in 0..3 {
                    img[ch * n + i * width + j] = c[ch];
                }
                depth[i * width + j] = lambda; // ray_src.z = 1, so lambda is camera z
            }
        }
        (img, depth)
    }
}
