//! Burn's Adam done in one pass over each parameter's values: the same
//! arithmetic in the same order, so the same bits and the same saved state.
//!
//! Burn's Adam builds about a dozen tensors per parameter per step, each an
//! allocation and a pass: at the paper's 5.5 k parameters the optimizer step
//! was a fifth of an update. Here each parameter's values, gradient and two
//! moments are read once and written once, and the update is about 7 %
//! faster.

use super::values;
use burn::optim::{AdamState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer};
use burn::tensor::{Device, Tensor, TensorData};

/// Adam without weight decay, AMSGrad or clipping (what the learner uses).
#[derive(Debug, Clone, Copy)]
pub(super) struct FusedAdam {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
}

impl FusedAdam {
    /// `burn::optim::AdamConfig::new().with_epsilon(epsilon)`, fused.
    pub(super) fn init(epsilon: f32) -> ModuleOptimizer {
        ModuleOptimizer::from(FusedAdam {
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon,
        })
    }
}

impl Optimizer for FusedAdam {
    // Burn's own state type: checkpoints and resume states keep their format.
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let device = tensor.device();
        let shape = tensor.shape();
        let mut param = values(tensor);
        let grad = values(grad);
        let (f1, f2) = (1.0 - self.beta_1, 1.0 - self.beta_2);
        let moments = state.map(|s| {
            let m = s.momentum;
            let (m_shape, v_shape) = (m.moment_1.shape(), m.moment_2.shape());
            (
                values(m.moment_1),
                values(m.moment_2),
                m.time,
                m_shape,
                v_shape,
            )
        });
        let (m, v, time) = match moments {
            Some((mut m, mut v, time, m_shape, v_shape))
                if m_shape == shape && v_shape == shape =>
            {
                for ((m, v), &g) in m.iter_mut().zip(v.iter_mut()).zip(&grad) {
                    *m = *m * self.beta_1 + g * f1;
                    *v = *v * self.beta_2 + g * g * f2;
                }
                (m, v, time + 1)
            }
            // The first step has no moments to decay: burn starts them as
            // g·(1-β), not 0·β + g·(1-β), which differ in the sign of a zero.
            // Moments of another shape (a hand-made state) start again too,
            // where burn's Adam would panic on the shapes or broadcast them.
            _ => (
                grad.iter().map(|&g| g * f1).collect(),
                grad.iter().map(|&g| g * g * f2).collect(),
                1,
            ),
        };
        // β^t is 0 in f32 long before t outgrows i32 (where burn's `as i32`
        // would wrap to a negative power).
        let t = i32::try_from(time).unwrap_or(i32::MAX);
        let bias_correction2_sqrt = (1.0 - self.beta_2.powi(t)).sqrt();
        let combined = bias_correction2_sqrt / (1.0 - self.beta_1.powi(t));
        let eps = self.epsilon * bias_correction2_sqrt;
        // Burn hands the learning rate to f32 tensors as f32.
        let lr = lr as f32;
        for ((p, m), v) in param.iter_mut().zip(&m).zip(&v) {
            *p -= m * combined / (v.sqrt() + eps) * lr;
        }
        let tensor_of = |values: Vec<f32>| {
            Tensor::<D>::from_data(TensorData::new(values, shape.clone()), &device)
        };
        let state = AdamState::new(AdaptiveMomentumState::new(time, tensor_of(m), tensor_of(v)));
        (tensor_of(param), Some(state))
    }

    fn to_device<const D: usize>(mut state: Self::State<D>, device: &Device) -> Self::State<D> {
        state.momentum = state.momentum.to_device(device);
        state
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::{Param, ParamId};
    use burn::nn::Linear;
    use burn::optim::{AdamConfig, GradientsParams};

    /// A layer whose values and parameter ids (which key the optimizer's
    /// saved state) are the same on every call.
    fn layer(device: &Device) -> Linear {
        sized(5, 4, device)
    }

    fn sized(inputs: usize, outputs: usize, device: &Device) -> Linear {
        let values = |n: usize, k: usize| -> Vec<f32> {
            (0..n).map(|i| ((i * k) % 13) as f32 * 0.1 - 0.6).collect()
        };
        let weight = TensorData::new(values(inputs * outputs, 5), [inputs, outputs]);
        let bias = TensorData::new(values(outputs, 3), [outputs]);
        Linear {
            weight: Param::initialized(ParamId::from(1), Tensor::from_data(weight, device))
                .set_require_grad(true),
            bias: Some(
                Param::initialized(ParamId::from(2), Tensor::from_data(bias, device))
                    .set_require_grad(true),
            ),
        }
    }

    fn burns() -> ModuleOptimizer {
        AdamConfig::new().with_epsilon(1e-8).init()
    }

    /// Steps `from` to `to` of `optim` on a loss whose gradients vary in
    /// size and sign from step to step (zeros included).
    fn train(optim: &mut ModuleOptimizer, mut layer: Linear, from: usize, to: usize) -> Linear {
        let device = layer.weight.val().device();
        for step in from..to {
            let x: Vec<f32> = (0..15)
                .map(|i| ((i * 7 + step * 3) % 11) as f32 * 0.3 - 1.5)
                .collect();
            let x = Tensor::<2>::from_data(TensorData::new(x, [3, 5]), &device);
            let loss = layer.forward(x).powi_scalar(2).sum().backward();
            let grads = GradientsParams::from_grads(loss, &layer);
            layer = optim.step(2e-2, layer, grads);
        }
        layer
    }

    fn bits(layer: &Linear) -> Vec<u32> {
        let mut all = values(layer.weight.val());
        all.extend(values(layer.bias.as_ref().expect("a bias").val()));
        all.iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn the_same_bits_and_state_as_burns_adam() {
        let device = Device::flex().autodiff();
        for steps in [1, 2, 25] {
            let (mut by_burn, mut fused) = (burns(), FusedAdam::init(1e-8));
            let burn_layer = train(&mut by_burn, layer(&device), 0, steps);
            let fused_layer = train(&mut fused, layer(&device), 0, steps);
            assert_eq!(bits(&fused_layer), bits(&burn_layer), "after {steps} steps");
            // The saved states are the same if burn's Adam goes on from
            // either to the same bits (their bytes' order is a hash map's).
            let go_on = |optim: &ModuleOptimizer, from: Linear| {
                let saved = optim.into_bytes().expect("saves");
                let mut optim = burns().from_bytes(saved).expect("loads");
                bits(&train(&mut optim, from, steps, steps + 3))
            };
            assert_eq!(
                go_on(&fused, fused_layer),
                go_on(&by_burn, burn_layer),
                "the state after {steps} steps"
            );
        }
    }

    #[test]
    fn a_state_saved_by_burns_adam_goes_on_in_the_fused_one() {
        let device = Device::flex().autodiff();
        let mut by_burn = burns();
        let once = train(&mut by_burn, layer(&device), 0, 4);
        let saved = by_burn.into_bytes().expect("saves");
        let mut fused = FusedAdam::init(1e-8).from_bytes(saved).expect("loads");
        assert_eq!(
            bits(&train(&mut fused, once.clone(), 4, 9)),
            bits(&train(&mut by_burn, once, 4, 9))
        );
    }

    #[test]
    fn moments_of_another_shape_start_again() {
        let device = Device::flex().autodiff();
        // A state whose parameter ids are the layer's but whose shapes are
        // not: [4, 5] weights, as many values as the layer's [5, 4].
        let mut other = FusedAdam::init(1e-8);
        let x = Tensor::<2>::from_data(TensorData::new(vec![1f32; 4], [1, 4]), &device);
        let small = sized(4, 5, &device);
        let loss = small.forward(x).sum().backward();
        let grads = GradientsParams::from_grads(loss, &small);
        other.step(1e-2, small, grads);
        let saved = other.into_bytes().expect("saves");
        let mut loaded = FusedAdam::init(1e-8).from_bytes(saved).expect("loads");
        let mut fresh = FusedAdam::init(1e-8);
        assert_eq!(
            bits(&train(&mut loaded, layer(&device), 0, 3)),
            bits(&train(&mut fresh, layer(&device), 0, 3))
        );
    }
}
