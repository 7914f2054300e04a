//! Export to safetensors, so that numpy or PyTorch can load a trained policy.

use super::mlp::{ACTIONS, PaperMlp};

/// The safetensors bytes of `net`, named and shaped as PyTorch's
/// `nn.Sequential(nn.Linear(82, 64), nn.ReLU(), nn.Linear(64, 3))` would
/// store them (`0.weight` is `[64, 82]`: the transpose of our layout; a wider
/// layout widens it).
pub fn to_safetensors(net: &PaperMlp) -> Vec<u8> {
    let transpose = |w: &[f32], rows: usize, cols: usize| -> Vec<f32> {
        let mut t = vec![0.0; w.len()];
        for r in 0..rows {
            for c in 0..cols {
                t[c * rows + r] = w[r * cols + c];
            }
        }
        t
    };
    let tensors: [(&str, Vec<usize>, Vec<f32>); 4] = [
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
    ];
    let mut header = String::from("{\"__metadata__\":{\"format\":\"pt\",\"producer\":\"sweep\"}");
    let mut data = Vec::new();
    for (name, shape, values) in &tensors {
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
        let bytes = to_safetensors(&net);
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
        let v: serde_json::Value = serde_json::from_str(header.trim_end()).unwrap();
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
}
