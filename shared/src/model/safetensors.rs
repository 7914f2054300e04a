//! Export to safetensors, so that numpy or PyTorch can load a trained policy.

use super::cnn::SmallCnn;
use super::mlp::{ACTIONS, PaperMlp};
use super::network::Network;
use crate::observation::ObsLayout;

/// The safetensors bytes of `net`, named and shaped as PyTorch stores them.
///
/// The MLP as `nn.Sequential(nn.Linear(82, 64), nn.ReLU(), nn.Linear(64, 3))`
/// (`0.weight` is `[64, 82]`: the transpose of our layout; a wider layout
/// widens it).
///
/// The CNN as a module with `conv1 = nn.Conv2d(P, F, 3, padding=1)`,
/// `conv2 = nn.Conv2d(F, F, 3, stride=2, padding=1)`,
/// `fc1 = nn.Linear(25 * F + E, H)` and `fc2 = nn.Linear(H, 3)`, whose
/// forward on a batch `x` of flat observations is
/// `y = relu(conv2(relu(conv1(x[:, :81 * P].view(-1, P, 9, 9)))))`, then
/// `fc2(relu(fc1(cat([y.flatten(1), x[:, 81 * P:]], 1))))`; P, F and H are
/// in the metadata.
///
/// `observation` in the metadata names the layout the input must follow
/// (`egocentric`, `allocentric`, …: the same network shape takes either).
pub fn to_safetensors(net: &Network, layout: ObsLayout) -> Vec<u8> {
    let tensors = match net {
        Network::Mlp(n) => mlp_tensors(n),
        Network::Cnn(n) => cnn_tensors(n),
    };
    // Layout names are letters, digits and `+=`: nothing to escape.
    let observation = format!(",\"observation\":\"{layout}\"");
    let metadata = observation
        + &match net {
            Network::Mlp(_) => String::new(),
            Network::Cnn(n) => format!(
                ",\"planes\":\"{}\",\"filters\":\"{}\",\"hidden\":\"{}\"",
                n.planes, n.filters, n.hidden
            ),
        };
    write(&tensors, &metadata)
}

type Named = (&'static str, Vec<usize>, Vec<f32>);

fn transpose(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; w.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
    t
}

fn cnn_tensors(n: &SmallCnn) -> Vec<Named> {
    let (p, f, h) = (n.planes, n.filters, n.hidden);
    let dense = n.dense_inputs();
    vec![
        ("conv1.bias", vec![f], n.cb1.clone()),
        (
            "conv1.weight",
            vec![f, p, 3, 3],
            SmallCnn::conv_oihw(&n.cw1, p, f),
        ),
        ("conv2.bias", vec![f], n.cb2.clone()),
        (
            "conv2.weight",
            vec![f, f, 3, 3],
            SmallCnn::conv_oihw(&n.cw2, f, f),
        ),
        ("fc1.bias", vec![h], n.b3.clone()),
        ("fc1.weight", vec![h, dense], transpose(&n.w3, dense, h)),
        ("fc2.bias", vec![ACTIONS], n.b4.clone()),
        ("fc2.weight", vec![ACTIONS, h], transpose(&n.w4, h, ACTIONS)),
    ]
}

fn mlp_tensors(net: &PaperMlp) -> Vec<Named> {
    vec![
        ("0.bias", vec![net.hidden], net.b1.clone()),
        (
            "0.weight",
            vec![net.hidden, net.inputs],
            transpose(&net.w1, net.inputs, net.hidden),
        ),
        ("2.bias", vec![ACTIONS], net.b2.clone()),
        (
            "2.weight",
            vec![ACTIONS, net.hidden],
            transpose(&net.w2, net.hidden, ACTIONS),
        ),
    ]
}

/// The file: a JSON header (padded), then the tensors' bytes in order.
fn write(tensors: &[Named], metadata: &str) -> Vec<u8> {
    let mut header =
        format!("{{\"__metadata__\":{{\"format\":\"pt\",\"producer\":\"sweep\"{metadata}}}");
    let mut data = Vec::new();
    for (name, shape, values) in tensors {
        let start = data.len();
        for v in values {
            data.extend_from_slice(&v.to_le_bytes());
        }
        let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
        header.push_str(&format!(
            ",\"{name}\":{{\"dtype\":\"F32\",\"shape\":[{}],\"data_offsets\":[{start},{}]}}",
            dims.join(","),
            data.len()
        ));
    }
    header.push('}');
    // The header is padded with spaces to a multiple of 8 bytes.
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    let mut out = Vec::with_capacity(8 + header.len() + data.len());
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&data);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_pytorchs() {
        let net = PaperMlp::init(5);
        let layout = ObsLayout::paper(crate::env::View::Allocentric);
        let bytes = to_safetensors(&net.clone().into(), layout);
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
        let v: serde_json::Value = serde_json::from_str(header.trim_end()).unwrap();
        assert_eq!(v["__metadata__"]["observation"], layout.to_string());
        let w = &v["0.weight"];
        assert_eq!(w["shape"], serde_json::json!([64, 82]));
        let off = w["data_offsets"][0].as_u64().unwrap() as usize;
        let data = &bytes[8 + n..];
        let at =
            |k: usize| f32::from_le_bytes(data[off + 4 * k..off + 4 * k + 4].try_into().unwrap());
        // PyTorch's weight[j][i] connects input i to unit j: our w1[i * 64 + j].
        assert_eq!(at(5 * 82 + 7), net.w1[7 * 64 + 5]);
        let end = v["2.weight"]["data_offsets"][1].as_u64().unwrap() as usize;
        assert_eq!(end, data.len());
    }

    #[test]
    fn a_cnn_is_stored_as_pytorchs_conv_layers() {
        let layout: ObsLayout = "egocentric+split+coarse=1".parse().unwrap();
        let net = SmallCnn::init(&layout, 16, 32, 2);
        let bytes = to_safetensors(&net.clone().into(), layout);
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let v: serde_json::Value =
            serde_json::from_str(std::str::from_utf8(&bytes[8..8 + n]).unwrap().trim_end())
                .unwrap();
        assert_eq!(v["conv1.weight"]["shape"], serde_json::json!([16, 6, 3, 3]));
        assert_eq!(v["__metadata__"]["planes"], "6");
        let off = v["conv1.weight"]["data_offsets"][0].as_u64().unwrap() as usize;
        let data = &bytes[8 + n..];
        let at =
            |k: usize| f32::from_le_bytes(data[off + 4 * k..off + 4 * k + 4].try_into().unwrap());
        // weight[o][c][ky][kx] is our cw1[((c * 3 + ky) * 3 + kx) * F + o].
        let (o, c, ky, kx) = (5, 4, 2, 1);
        assert_eq!(
            at(((o * 6 + c) * 3 + ky) * 3 + kx),
            net.cw1[((c * 3 + ky) * 3 + kx) * 16 + o]
        );
        let end = v["fc2.weight"]["data_offsets"][1].as_u64().unwrap() as usize;
        assert_eq!(end, data.len());
    }
}
