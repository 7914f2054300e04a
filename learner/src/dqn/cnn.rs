//! The small CNN ([`shared::model::SmallCnn`]) as a burn module, with the
//! same trick as the MLP: the hidden layer's bias is the last row of its
//! weights, fed by the constant 1 at the end of each observation row.

use super::{bias_as_row, head, head_outputs, head_params, row_as_bias, tensor, values};
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use shared::env::{WINDOW, WINDOW_CELLS};
use shared::model::{ObsLayout, SIDE2, SmallCnn, planes};

#[derive(Module, Debug)]
pub struct CnnNet {
    c1: Conv2d,
    c2: Conv2d,
    l3: Linear,
    l4: Linear,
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
        let dense = SmallCnn::dense_inputs_for(layout, filters);
        let conv = |cin: usize, stride: usize| {
            Conv2dConfig::new([cin, filters], [3, 3])
                .with_stride([stride; 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device)
        };
        CnnNet {
            c1: conv(planes(layout), 1),
            c2: conv(filters, 2),
            l3: LinearConfig::new(dense + 1, hidden)
                .with_bias(false)
                .init(device),
            l4: LinearConfig::new(hidden, head_outputs(dueling)).init(device),
        }
    }

    /// The network computing exactly `n`'s Q-values (see [`unfold_head`]).
    pub fn from_params(n: &SmallCnn, dueling: bool, device: &Device) -> CnnNet {
        let (p, f) = (n.planes, n.filters);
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
            l3: bias_as_row(&n.w3, &n.b3, device),
            l4: head(&n.w4, &n.b4, dueling, device),
        }
    }

    pub fn params(&self, layout: &ObsLayout) -> SmallCnn {
        let [f, p, _, _] = self.c1.weight.val().dims();
        let bias =
            |c: &Conv2d| values(c.bias.as_ref().expect("the convolutions have biases").val());
        let (w3, b3) = row_as_bias(&self.l3);
        let (w4, b4) = head_params(&self.l4);
        SmallCnn {
            inputs: layout.inputs(),
            planes: p,
            filters: f,
            hidden: b3.len(),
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
