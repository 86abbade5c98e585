//! Adam with a fused update on the CPU backend.
//!
//! burn 0.22's Adam updates each parameter with about ten tensor operations, each a
//! full pass over memory with a fresh allocation (its step costs ~3.5x PyTorch's for a
//! 44M-parameter model, BURN-NOTES). On the flex backend in f32 this optimizer does the
//! same arithmetic in one parallel pass over the parameter, its gradient and both
//! moments, in place where the buffers are not shared. Elsewhere (wgpu, other dtypes) it
//! defers to burn's Adam. Its state is burn's `AdamState`, so optimizer records written
//! by either load into the other.

use burn::optim::{Adam, AdamConfig, AdamState, AdaptiveMomentumState, ModuleOptimizer, Optimizer};
use burn::tensor::{DType, Device, Tensor, TensorData};
use rayon::prelude::*;

/// Adam (Kingma & Ba, with burn's and PyTorch's bias correction) with a fused CPU
/// update; see the module docs.
#[derive(Clone)]
pub struct FusedAdam {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    fallback: Adam,
}

impl FusedAdam {
    /// Adam with the given moment decay rates and epsilon (added to sqrt(v_hat)).
    pub fn new(beta_1: f32, beta_2: f32, epsilon: f32) -> Self {
        let fallback = AdamConfig::new().with_beta_1(beta_1).with_beta_2(beta_2).with_epsilon(epsilon).build();
        Self { beta_1, beta_2, epsilon, fallback }
    }

    /// The module optimizer that applies it to every parameter.
    pub fn init(self) -> ModuleOptimizer {
        ModuleOptimizer::from(self)
    }
}

impl Optimizer for FusedAdam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: f64,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let device = tensor.device();
        let fast = crate::cpu::is_flex(&device)
            && tensor.dtype() == DType::F32
            && grad.dtype() == DType::F32
            && state.as_ref().is_none_or(|s| {
                s.momentum.max_moment_2.is_none() && s.momentum.moment_1.dtype() == DType::F32 && s.momentum.moment_2.dtype() == DType::F32
            });
        if !fast {
            return self.fallback.step(lr, tensor, grad, state);
        }
        let shape = tensor.shape();
        let (time, m, v) = match state {
            Some(s) => (s.momentum.time + 1, Some(s.momentum.moment_1.into_data()), Some(s.momentum.moment_2.into_data())),
            None => (1, None, None),
        };
        let mut p = tensor.into_data();
        let g = grad.into_data();
        let n = p.num_elements();
        let mut m = m.unwrap_or_else(|| TensorData::zeros::<f32, _>(shape.clone()));
        let mut v = v.unwrap_or_else(|| TensorData::zeros::<f32, _>(shape.clone()));
        {
            let (b1, b2) = (self.beta_1, self.beta_2);
            let t = time as i32;
            let bc2_sqrt = (1.0 - b2.powi(t)).sqrt();
            // burn's formulation: p -= lr * m * (sqrt(bc2) / bc1) / (sqrt(v) + eps * sqrt(bc2)).
            let factor = bc2_sqrt / (1.0 - b1.powi(t));
            let eps = self.epsilon * bc2_sqrt;
            let lr = lr as f32;
            let gs = g.as_slice::<f32>().expect("f32 gradient");
            let ps = p.as_mut_slice::<f32>().expect("f32 parameter");
            let ms = m.as_mut_slice::<f32>().expect("f32 first moment");
            let vs = v.as_mut_slice::<f32>().expect("f32 second moment");
            assert!(gs.len() == n && ms.len() == n && vs.len() == n, "Adam: parameter, gradient and moments differ in size");
            const CHUNK: usize = 1 << 14;
            ps.par_chunks_mut(CHUNK).zip(ms.par_chunks_mut(CHUNK)).zip(vs.par_chunks_mut(CHUNK)).zip(gs.par_chunks(CHUNK)).for_each(
                |(((p, m), v), g)| {
                    for i in 0..p.len() {
                        let gi = g[i];
                        let mi = b1 * m[i] + (1.0 - b1) * gi;
                        let vi = b2 * v[i] + (1.0 - b2) * gi * gi;
                        m[i] = mi;
                        v[i] = vi;
                        p[i] -= lr * (mi * factor) / (vi.sqrt() + eps);
                    }
                },
            );
        }
        let back = |d: TensorData| Tensor::<D>::from_data(d, (&device, DType::F32));
        let state = AdamState::new(AdaptiveMomentumState::new(time, back(m), back(v)));
        (back(p), Some(state))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        <Adam as Optimizer>::to_device(state, device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, k: usize) -> Vec<f32> {
        (0..n).map(|i| ((i * 2654435761 + k * 40503) % 2001) as f32 / 1000.0 - 1.0).collect()
    }

    fn run(fused: bool, steps: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let device = Device::flex();
        let t = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [37, 53]), &device);
        let mut p = t(values(37 * 53, 99));
        let mut state = None;
        let fused_opt = FusedAdam::new(0.9, 0.999, 1e-8);
        let burn_opt = AdamConfig::new().with_epsilon(1e-8).build();
        for k in 0..steps {
            let g = t(values(37 * 53, k)).mul_scalar(0.1 * (k + 1) as f64);
            (p, state) = if fused { fused_opt.step(2e-3, p, g, state) } else { burn_opt.step(2e-3, p, g, state) };
        }
        let s: AdamState<2> = state.unwrap();
        assert_eq!(s.momentum.time, steps);
        let v = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap();
        (v(p), v(s.momentum.moment_1), v(s.momentum.moment_2))
    }

    #[test]
    fn fused_adam_equals_burns_adam() {
        let (a, b) = (run(true, 4), run(false, 4));
        for (x, y) in [(&a.0, &b.0), (&a.1, &b.1), (&a.2, &b.2)] {
            let max = x.iter().zip(y.iter()).map(|(p, q)| (p - q).abs() / q.abs().max(1e-3)).fold(0.0f32, f32::max);
            assert!(max < 1e-5, "relative difference {max}");
        }
        let start = values(37 * 53, 99);
        assert!(a.0.iter().zip(&start).all(|(p, s)| p != s), "every parameter moved");
    }
}
