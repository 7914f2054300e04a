//! The versioned weights format: the same bytes go on the wire and into checkpoints.
//!
//! Layout (all little-endian):
//!
//! | bytes | field |
//! |---|---|
//! | 8 | magic `SWEEPNET` |
//! | 4 | format version (1) |
//! | 4 | model kind (1: the paper's MLP, N-H-3: N the layout's inputs, H the hidden units) |
//! | 4 | observation layout (1: the paper's 9x9 egocentric + time; 2: allocentric; options in bits 8 and up, see [`ObsLayout::code`]) |
//! | 4 | hidden units (0: the paper's 64) |
//! | 8 | weights version (the learner's update count when they were published) |
//! | 8 | parameter count N |
//! | 4 N | parameters, f32, in the model's flat order |
//! | 4 | CRC-32 (IEEE) of everything before it |

use super::mlp::PaperMlp;
pub use crate::observation::ObsLayout;
use thiserror::Error;

pub const FORMAT_VERSION: u32 = 1;
const MAGIC: &[u8; 8] = b"SWEEPNET";
const HEADER_LEN: usize = 8 + 4 + 4 + 4 + 4 + 8 + 8;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelKind {
    PaperMlp = 1,
}

/// What the header says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub kind: ModelKind,
    pub layout: ObsLayout,
    pub version: u64,
}

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum WeightsError {
    #[error("not sweep weights (the file does not start with SWEEPNET)")]
    Magic,
    #[error("truncated weights: {got} bytes, need {need}")]
    Truncated { got: usize, need: usize },
    #[error(
        "weights format version {0} is not supported (this build reads version {FORMAT_VERSION})"
    )]
    Version(u32),
    #[error("unknown model kind {0}")]
    Kind(u32),
    #[error(transparent)]
    Layout(#[from] crate::observation::LayoutError),
    #[error("{0} hidden units: expected a multiple of 32, at most 256")]
    Hidden(u32),
    #[error("the model has {expected} parameters, the weights {got}")]
    ParamCount { expected: u64, got: u64 },
    #[error("corrupted weights: checksum {got:#010x}, expected {expected:#010x}")]
    Checksum { got: u32, expected: u32 },
    #[error("a parameter is not finite (index {0})")]
    NotFinite(usize),
}

/// Encodes `net` with its header.
pub fn encode(net: &PaperMlp, layout: ObsLayout, version: u64) -> Vec<u8> {
    let params = net.to_flat();
    let mut out = Vec::with_capacity(HEADER_LEN + 4 * params.len() + 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(ModelKind::PaperMlp as u32).to_le_bytes());
    out.extend_from_slice(&layout.code().to_le_bytes());
    // 0 for the paper's 64, so that its files are what they always were.
    let hidden = if net.hidden == super::mlp::HIDDEN {
        0
    } else {
        net.hidden as u32
    };
    out.extend_from_slice(&hidden.to_le_bytes());
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&(params.len() as u64).to_le_bytes());
    for p in params {
        out.extend_from_slice(&p.to_le_bytes());
    }
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

/// Decodes weights, checking every field; never panics on bad input.
pub fn decode(bytes: &[u8]) -> Result<(Header, PaperMlp), WeightsError> {
    if bytes.len() < 8 || &bytes[..8] != MAGIC {
        return Err(WeightsError::Magic);
    }
    if bytes.len() < HEADER_LEN {
        return Err(WeightsError::Truncated {
            got: bytes.len(),
            need: HEADER_LEN,
        });
    }
    let version = u32_at(bytes, 8);
    if version != FORMAT_VERSION {
        return Err(WeightsError::Version(version));
    }
    let kind = match u32_at(bytes, 12) {
        1 => ModelKind::PaperMlp,
        k => return Err(WeightsError::Kind(k)),
    };
    let layout = ObsLayout::from_code(u32_at(bytes, 16))?;
    let weights_version = u64_at(bytes, 24);
    let count = u64_at(bytes, 32);
    let hidden = match u32_at(bytes, 20) {
        0 => super::mlp::HIDDEN,
        h if PaperMlp::hidden_ok(h as usize) => h as usize,
        h => return Err(WeightsError::Hidden(h)),
    };
    let params_len = PaperMlp::params_for(layout.inputs(), hidden);
    let expected = params_len as u64;
    if count != expected {
        return Err(WeightsError::ParamCount {
            expected,
            got: count,
        });
    }
    let need = HEADER_LEN + 4 * params_len + 4;
    if bytes.len() != need {
        return Err(WeightsError::Truncated {
            got: bytes.len(),
            need,
        });
    }
    let body = &bytes[..need - 4];
    let expected_crc = u32_at(bytes, need - 4);
    let got = crc32fast::hash(body);
    if got != expected_crc {
        return Err(WeightsError::Checksum {
            got,
            expected: expected_crc,
        });
    }
    let params: Vec<f32> = body[HEADER_LEN..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    if let Some(i) = params.iter().position(|p| !p.is_finite()) {
        return Err(WeightsError::NotFinite(i));
    }
    let net = PaperMlp::from_flat(&layout, &params).expect("the count was checked");
    Ok((
        Header {
            kind,
            layout,
            version: weights_version,
        },
        net,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn round_trips_and_refuses_damage() {
        let net = PaperMlp::init(1);
        let allo = ObsLayout::paper(crate::View::Allocentric);
        let bytes = encode(&net, allo, 42);
        let (h, back) = decode(&bytes).unwrap();
        assert_eq!(back, net);
        assert_eq!(h.version, 42);
        assert_eq!(h.layout, allo);
        // A wider layout carries its own parameter count.
        let wide: ObsLayout = "egocentric+split+hint=nearest".parse().unwrap();
        let net = PaperMlp::init_for(&wide, 2);
        let (h, back) = decode(&encode(&net, wide, 3)).unwrap();
        assert_eq!((h.layout, back.inputs), (wide, wide.inputs()));
        assert_eq!(back, net);
        // So does a larger network its hidden size.
        let big = PaperMlp::init_sized(&wide, 128, 3);
        let bytes = encode(&big, wide, 4);
        assert_eq!(decode(&bytes).unwrap().1, big);
        let mut odd = bytes.clone();
        odd[20] = 33;
        assert_eq!(decode(&odd), Err(WeightsError::Hidden(33)));
        let mut bad = bytes.clone();
        bad[100] ^= 1;
        assert!(matches!(decode(&bad), Err(WeightsError::Checksum { .. })));
        assert_eq!(decode(b"hello"), Err(WeightsError::Magic));
        assert!(matches!(
            decode(&bytes[..50]),
            Err(WeightsError::Truncated { .. })
        ));
        let mut v2 = bytes.clone();
        v2[8] = 2;
        assert_eq!(decode(&v2), Err(WeightsError::Version(2)));
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
            let _ = decode(&bytes);
            let mut with_magic = b"SWEEPNET".to_vec();
            with_magic.extend_from_slice(&bytes);
            let _ = decode(&with_magic);
        }
    }
}
