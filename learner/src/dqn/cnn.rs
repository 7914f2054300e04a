//! The small CNN ([`shared::model::SmallCnn`]) as a burn module, with the
//! same trick as the MLP: the hidden layer's bias is the last row of its
//! weights, fed by the constant 1 at the end of each observation row.

use super::{fold_head, head_outputs, unfold_head};
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};
use shared::env::{WINDOW, WINDOW_CELLS};
use shared::model::{ObsLayout, SmallCnn, planes};

/// The second convolution's output side.
const SIDE2: usize = WINDOW.div_ceil(2);

#[derive(Module, Debug)]
pub struct CnnNet {
    c1: Conv2d,
    c2: Conv2d,
    l3: Linear,
    l4: Linear,
}

fn tensor<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device) -> Param<Tensor<D>> {
    Param::from_tensor(Tensor::from_data(TensorData::new(v, shape), device))
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("the network's parameters are f32 tensors")
}

fn conv(weight: Param<Tensor<4>>, bias: Param<Tensor<1>>, stride: usize) -> Conv2d {
    Conv2d {
        weight,
        bias: Some(bias),
        stride: [stride; 2],
        kernel_size: [3, 3],
        dilation: [1, 1],
        groups: 1,
        padding: PaddingConfig2d::Explicit(1, 1, 1, 1),
    }
}

impl CnnNet {
    /// An untrained network of these sizes, to load a record into.
    pub fn template(
        layout: &ObsLayout,
        filters: usize,
        hidden: usize,
        dueling: bool,
        device: &Device,
    ) -> CnnNet {
        let p = planes(layout);
        let dense = SIDE2 * SIDE2 * filters + layout.inputs() - p * WINDOW_CELLS;
        let conv = |cin: usize, stride: usize| {
            Conv2dConfig::new([cin, filters], [3, 3])
                .with_stride([stride; 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device)
        };
        CnnNet {
            c1: conv(p, 1),
            c2: conv(filters, 2),
            l3: LinearConfig::new(dense + 1, hidden)
                .with_bias(false)
                .init(device),
            l4: LinearConfig::new(hidden, head_outputs(dueling)).init(device),
        }
    }

    /// The network computing exactly `n`'s Q-values (see [`unfold_head`]).
    pub fn from_params(n: &SmallCnn, dueling: bool, device: &Device) -> CnnNet {
        let (p, f, h) = (n.planes, n.filters, n.hidden);
        let (w4, b4) = unfold_head(&n.w4, &n.b4, dueling);
        let outputs = head_outputs(dueling);
        CnnNet {
            c1: conv(
                tensor(SmallCnn::conv_oihw(&n.cw1, p, f), [f, p, 3, 3], device),
                tensor(n.cb1.clone(), [f], device),
                1,
            ),
            c2: conv(
                tensor(SmallCnn::conv_oihw(&n.cw2, f, f), [f, f, 3, 3], device),
                tensor(n.cb2.clone(), [f], device),
                2,
            ),
            l3: Linear {
                weight: tensor(
                    [&n.w3[..], &n.b3].concat(),
                    [n.dense_inputs() + 1, h],
                    device,
                ),
                bias: None,
            },
            l4: Linear {
                weight: tensor(w4, [h, outputs], device),
                bias: Some(tensor(b4, [outputs], device)),
            },
        }
    }

    pub fn params(&self, layout: &ObsLayout) -> SmallCnn {
        let [f, p, _, _] = self.c1.weight.val().dims();
        let hidden = self.l3.weight.val().dims()[1];
        let bias =
            |c: &Conv2d| values(c.bias.as_ref().expect("the convolutions have biases").val());
        let mut w3 = values(self.l3.weight.val());
        let b3 = w3.split_off(w3.len() - hidden);
        let (w4, b4) = fold_head(
            values(self.l4.weight.val()),
            values(self.l4.bias.as_ref().expect("the head has a bias").val()),
        );
        SmallCnn {
            inputs: layout.inputs(),
            planes: p,
            filters: f,
            hidden,
            cw1: SmallCnn::conv_from_oihw(&values(self.c1.weight.val()), p, f),
            cb1: bias(&self.c1),
            cw2: SmallCnn::conv_from_oihw(&values(self.c2.weight.val()), f, f),
            cb2: bias(&self.c2),
            w3,
            b3,
            w4,
            b4,
        }
    }

    /// The shapes that must agree with a configuration: first convolution,
    /// hidden layer, head.
    pub fn shapes(&self) -> ([usize; 4], [usize; 2], [usize; 2]) {
        (
            self.c1.weight.val().dims(),
            self.l3.weight.val().dims(),
            self.l4.weight.val().dims(),
        )
    }

    /// The head's outputs of `x`, whose rows are observations followed by a 1.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let [n, width] = x.dims();
        let p = self.c1.weight.val().dims()[1];
        let image = x
            .clone()
            .narrow(1, 0, p * WINDOW_CELLS)
            .reshape([n, p, WINDOW, WINDOW]);
        let rest = x.narrow(1, p * WINDOW_CELLS, width - p * WINDOW_CELLS);
        let y = relu(self.c2.forward(relu(self.c1.forward(image))));
        let [_, f, _, _] = y.dims();
        let z = Tensor::cat(vec![y.reshape([n, f * SIDE2 * SIDE2]), rest], 1);
        self.l4.forward(relu(self.l3.forward(z)))
    }
}
