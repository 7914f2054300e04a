//! The versioned weights format: the same bytes go on the wire and into checkpoints.
//!
//! Layout (all little-endian):
//!
//! | bytes | field |
//! |---|---|
//! | 8 | magic `SWEEPNET` |
//! | 4 | format version (1) |
//! | 4 | model kind (1: the paper's MLP, N-H-3: N the layout's inputs, H the hidden units; 2: the small CNN, [`super::SmallCnn`]) |
//! | 4 | observation layout (1: the paper's 9x9 egocentric + time; 2: allocentric; options in bits 8 and up, see [`ObsLayout::code`]) |
//! | 4 | sizes: the MLP's hidden units (0: the paper's 64); the CNN's hidden units in the low 16 bits, its filters in the high 16 |
//! | 8 | weights version (the learner's update count when they were published) |
//! | 8 | parameter count N |
//! | 4 N | parameters, f32, in the model's flat order |
//! | 4 | CRC-32 (IEEE) of everything before it |

use super::cnn::SmallCnn;
use super::mlp::PaperMlp;
use super::network::Network;
pub use crate::observation::ObsLayout;
use thiserror::Error;

pub const FORMAT_VERSION: u32 = 1;
const MAGIC: &[u8; 8] = b"SWEEPNET";
const HEADER_LEN: usize = 8 + 4 + 4 + 4 + 4 + 8 + 8;

/// Which network a run trains: the paper's MLP (any hidden size) or the
/// small CNN over the map channels.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
pub enum ModelKind {
    #[default]
    #[serde(rename = "mlp")]
    PaperMlp = 1,
    #[serde(rename = "cnn")]
    Cnn = 2,
}

impl ModelKind {
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::PaperMlp => "mlp",
            ModelKind::Cnn => "cnn",
        }
    }
}

impl std::fmt::Display for ModelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ModelKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "mlp" => Ok(ModelKind::PaperMlp),
            "cnn" => Ok(ModelKind::Cnn),
            other => Err(format!("unknown model {other:?}: expected mlp or cnn")),
        }
    }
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
    #[error("{got} bytes, {} more than the weights its header describes ({need})", got - need)]
    TrailingBytes { got: usize, need: usize },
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
    #[error(
        "CNN sizes {filters} filters, {hidden} hidden units: expected multiples of 16, up to 64 filters and 256 hidden units"
    )]
    CnnSizes { filters: u32, hidden: u32 },
    #[error("the model has {expected} parameters, the weights {got}")]
    ParamCount { expected: u64, got: u64 },
    #[error("corrupted weights: checksum {got:#010x}, expected {expected:#010x}")]
    Checksum { got: u32, expected: u32 },
    #[error("parameter {0} is not finite or is beyond ±1e30")]
    OutOfRange(usize),
}

/// The largest parameter magnitude a weights file may hold.
pub const MAX_PARAM: f32 = 1e30;

/// Whether `p` may be a parameter: finite, and within ±[`MAX_PARAM`].
pub fn in_range(p: f32) -> bool {
    p.is_finite() && p.abs() <= MAX_PARAM
}

/// Encodes `net` with its header.
pub fn encode(net: &Network, layout: ObsLayout, version: u64) -> Vec<u8> {
    let params = net.to_flat();
    let mut out = Vec::with_capacity(HEADER_LEN + 4 * params.len() + 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(net.kind() as u32).to_le_bytes());
    out.extend_from_slice(&layout.code().to_le_bytes());
    let sizes = match net {
        // 0 for the paper's 64, so that its files are what they always were.
        Network::Mlp(n) if n.hidden == super::mlp::HIDDEN => 0,
        Network::Mlp(n) => n.hidden as u32,
        Network::Cnn(n) => n.hidden as u32 | (n.filters as u32) << 16,
    };
    out.extend_from_slice(&sizes.to_le_bytes());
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

/// The magic, length and format version of a header: what every reader of
/// the header's fields needs first.
fn check_header(bytes: &[u8]) -> Result<(), WeightsError> {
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
    Ok(())
}

/// The weights version in the header alone, without decoding the network
/// (which [`decode`] then checks whole): for a reader that keeps only the
/// newest of several.
pub fn weights_version(bytes: &[u8]) -> Result<u64, WeightsError> {
    check_header(bytes)?;
    Ok(u64_at(bytes, 24))
}

/// Decodes weights, checking every field; never panics on bad input.
pub fn decode(bytes: &[u8]) -> Result<(Header, Network), WeightsError> {
    check_header(bytes)?;
    let kind = match u32_at(bytes, 12) {
        1 => ModelKind::PaperMlp,
        2 => ModelKind::Cnn,
        k => return Err(WeightsError::Kind(k)),
    };
    let layout = ObsLayout::from_code(u32_at(bytes, 16))?;
    let weights_version = u64_at(bytes, 24);
    let count = u64_at(bytes, 32);
    let sizes = u32_at(bytes, 20);
    let (hidden, filters) = match kind {
        ModelKind::PaperMlp => match sizes {
            0 => (super::mlp::HIDDEN, 0),
            h if PaperMlp::hidden_ok(h as usize) => (h as usize, 0),
            h => return Err(WeightsError::Hidden(h)),
        },
        ModelKind::Cnn => {
            let (hidden, filters) = (sizes & 0xffff, sizes >> 16);
            if !SmallCnn::sizes_ok(filters as usize, hidden as usize) {
                return Err(WeightsError::CnnSizes { filters, hidden });
            }
            (hidden as usize, filters as usize)
        }
    };
    let params_len = match kind {
        ModelKind::PaperMlp => PaperMlp::params_for(layout.inputs(), hidden),
        ModelKind::Cnn => SmallCnn::params_for(&layout, filters, hidden),
    };
    let expected = params_len as u64;
    if count != expected {
        return Err(WeightsError::ParamCount {
            expected,
            got: count,
        });
    }
    let need = HEADER_LEN + 4 * params_len + 4;
    if bytes.len() < need {
        return Err(WeightsError::Truncated {
            got: bytes.len(),
            need,
        });
    }
    if bytes.len() > need {
        return Err(WeightsError::TrailingBytes {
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
    // No trained network comes near the bound; past it, a product with an
    // input could overflow in one kernel and not in the other (FMA), and
    // machines would disagree.
    if let Some(i) = params.iter().position(|p| !in_range(*p)) {
        return Err(WeightsError::OutOfRange(i));
    }
    let net = match kind {
        ModelKind::PaperMlp => {
            Network::Mlp(PaperMlp::from_flat(&layout, &params).expect("the count was checked"))
        }
        ModelKind::Cnn => Network::Cnn(
            SmallCnn::from_flat(&layout, filters, hidden, &params).expect("the count was checked"),
        ),
    };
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
        let net: Network = PaperMlp::init(1).into();
        let allo = ObsLayout::paper(crate::View::Allocentric);
        let bytes = encode(&net, allo, 42);
        let (h, back) = decode(&bytes).unwrap();
        assert_eq!(back, net);
        assert_eq!(h.version, 42);
        assert_eq!(h.layout, allo);
        // The header alone says the version, and refuses what is no header.
        assert_eq!(weights_version(&bytes), Ok(42));
        assert_eq!(
            weights_version(&bytes[..20]),
            Err(WeightsError::Truncated {
                got: 20,
                need: HEADER_LEN
            })
        );
        assert_eq!(weights_version(b"NOTSWEEP"), Err(WeightsError::Magic));
        // A wider layout carries its own parameter count.
        let wide: ObsLayout = "egocentric+split+hint=nearest".parse().unwrap();
        let net: Network = PaperMlp::init_for(&wide, 2).into();
        let (h, back) = decode(&encode(&net, wide, 3)).unwrap();
        assert_eq!((h.layout, back.inputs()), (wide, wide.inputs()));
        assert_eq!(back, net);
        // So does a larger network its hidden size.
        let big: Network = PaperMlp::init_sized(&wide, 128, 3).into();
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
        let mut long = bytes.clone();
        long.push(0);
        let e = decode(&long).unwrap_err();
        assert!(matches!(e, WeightsError::TrailingBytes { .. }), "{e}");
        assert!(e.to_string().contains(", 1 more than the weights"), "{e}");
        let mut v2 = bytes.clone();
        v2[8] = 2;
        assert_eq!(decode(&v2), Err(WeightsError::Version(2)));
        // Finite but past the bound: refused, as a non-finite one is.
        for huge in [2e30f32, -3e38, f32::NAN, f32::INFINITY] {
            let mut mlp = PaperMlp::init(1);
            mlp.w1[5] = huge;
            let net: Network = mlp.into();
            assert_eq!(net.first_non_finite(), Some(5));
            let bytes = encode(&net, allo, 1);
            assert_eq!(decode(&bytes), Err(WeightsError::OutOfRange(5)));
        }
    }

    #[test]
    fn a_cnn_round_trips_with_its_sizes() {
        let layout: ObsLayout = "egocentric+split+coarse=2".parse().unwrap();
        let net: Network = SmallCnn::init(&layout, 16, 48, 1).into();
        let bytes = encode(&net, layout, 7);
        let (h, back) = decode(&bytes).unwrap();
        assert_eq!((h.kind, h.layout, h.version), (ModelKind::Cnn, layout, 7));
        assert_eq!(back, net);
        let mut odd = bytes.clone();
        odd[22] = 80; // 80 filters
        assert_eq!(
            decode(&odd),
            Err(WeightsError::CnnSizes {
                filters: 80,
                hidden: 48
            })
        );
        let mut other = bytes.clone();
        other[22] = 32; // another size: the count no longer fits
        assert!(matches!(
            decode(&other),
            Err(WeightsError::ParamCount { .. })
        ));
        let mut kind = bytes;
        kind[12] = 3;
        assert_eq!(decode(&kind), Err(WeightsError::Kind(3)));
    }

    proptest! {
        /// Weights with one byte changed, or cut short anywhere, are refused
        /// (the checksum covers every byte): never taken for other weights.
        #[test]
        fn a_damaged_or_cut_file_is_refused(
            seed in 0u64..4,
            at in any::<proptest::sample::Index>(),
            flip in 1u8..=255,
            cut in any::<bool>(),
        ) {
            let net: Network = PaperMlp::init(seed).into();
            let layout = ObsLayout::paper(crate::View::Egocentric);
            let mut bytes = encode(&net, layout, 7);
            let i = at.index(bytes.len());
            if cut {
                bytes.truncate(i);
            } else {
                bytes[i] ^= flip;
            }
            prop_assert!(decode(&bytes).is_err());
        }

        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
            let _ = decode(&bytes);
            let mut with_magic = b"SWEEPNET".to_vec();
            with_magic.extend_from_slice(&bytes);
            let _ = decode(&with_magic);
            let _ = weights_version(&with_magic);
        }
    }
}
