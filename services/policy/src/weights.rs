//! The weights file: versioned, checksummed, naming its architecture and the state layout it
//! expects. A file that does not match is refused with a message saying what differs; nothing
//! is ever half-loaded.
//!
//! Layout (little endian), format version 2: magic `CELQNET\0`, format version u32, the
//! architecture's name (`mlp`, `transformer`) in 16 bytes padded with NULs, state layout
//! version u32, state dim u32, shape word count u32, the shape words (the MLP's widths; the
//! transformer's `transformer::Shape::words`), FNV-1a 64 checksum of the parameter bytes u64,
//! then the parameters as f32 (the MLP: every layer's W, row-major, then b).
//!
//! Version 1 (the files of the sessions before EL(SI), all MLPs) is read as an MLP: magic,
//! version, layout, dim, layer count u32, widths (count + 1) x u32, checksum, parameters.

use crate::model::{Architecture, QModel};
use std::path::Path;

pub const MAGIC: &[u8; 8] = b"CELQNET\0";
/// The version this build writes; it reads [`FORMAT_V1`] too.
pub const FORMAT_VERSION: u32 = 2;
/// The format before architectures were named: an MLP.
pub const FORMAT_V1: u32 = 1;
/// Bytes of the architecture's name.
const NAME_BYTES: usize = 16;
/// Version of the input layout: s_t as shared_types::state lays it out, normalised by
/// `features::normalise_state`. Bump when either changes.
pub const STATE_LAYOUT_VERSION: u32 = 1;

/// Why a weights file was refused.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: not a CEL Q-network file (bad magic)")]
    BadMagic { path: String },
    #[error(
        "{path}: format version {found}, this build reads versions {FORMAT_V1} and {expected}"
    )]
    Version {
        path: String,
        found: u32,
        expected: u32,
    },
    #[error("{path}: holds a {found} network; the policy is configured for architecture = \"{expected}\" ([stages.policy.config] `architecture`)")]
    Architecture {
        path: String,
        found: String,
        expected: Architecture,
    },
    #[error("{path}: trained for state layout v{found} ({found_dim} inputs), this build feeds layout v{expected} ({expected_dim} inputs)")]
    Layout {
        path: String,
        found: u32,
        found_dim: u32,
        expected: u32,
        expected_dim: u32,
    },
    #[error("{path}: truncated: expected {expected} bytes, found {found}")]
    Truncated {
        path: String,
        expected: usize,
        found: usize,
    },
    #[error(
        "{path}: checksum mismatch (file corrupt): stored {stored:016x}, computed {computed:016x}"
    )]
    Checksum {
        path: String,
        stored: u64,
        computed: u64,
    },
    #[error("{path}: implausible network shape {widths:?}: {why}")]
    Shape {
        path: String,
        widths: Vec<u32>,
        why: String,
    },
}

/// FNV-1a 64 of `bytes`: the checksum of weights files and training checkpoints.
pub(crate) fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

fn params_bytes<N: QModel>(net: &N) -> Vec<u8> {
    let mut v = Vec::with_capacity(net.parameter_count() * 4);
    for part in net.parameters() {
        for x in part {
            v.extend_from_slice(&x.to_le_bytes());
        }
    }
    v
}

/// Serialises a network (format version 2).
pub fn to_bytes<N: QModel>(net: &N, state_dim: usize) -> Vec<u8> {
    let mut out = Vec::new();
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    let mut name = [0u8; NAME_BYTES];
    let arch = N::ARCHITECTURE.name().as_bytes();
    name[..arch.len()].copy_from_slice(arch);
    out.extend_from_slice(&name);
    out.extend_from_slice(&STATE_LAYOUT_VERSION.to_le_bytes());
    out.extend_from_slice(&(state_dim as u32).to_le_bytes());
    let shape = net.shape_words();
    out.extend_from_slice(&(shape.len() as u32).to_le_bytes());
    for w in &shape {
        out.extend_from_slice(&w.to_le_bytes());
    }
    let params = params_bytes(net);
    out.extend_from_slice(&fnv1a(&params).to_le_bytes());
    out.extend_from_slice(&params);
    out
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, then a rename, so a
/// reader sees the old file or the new one (weights files and training checkpoints).
pub(crate) fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}

/// Writes a network atomically (temporary file, then rename).
pub fn save<N: QModel>(path: &Path, net: &N, state_dim: usize) -> Result<(), WeightsError> {
    write_atomically(path, &to_bytes(net, state_dim)).map_err(|source| WeightsError::Io {
        path: path.display().to_string(),
        source,
    })
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    b.get(at..at + 4)
        .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}

/// What a file's header says, up to its parameters.
struct Header {
    /// The architecture's name as the file spells it.
    architecture: String,
    layout: u32,
    dim: u32,
    shape: Vec<u32>,
    /// Where the checksum starts.
    checksum_at: usize,
}

fn header(path: &str, b: &[u8]) -> Result<Header, WeightsError> {
    let path = path.to_string();
    if b.len() < 8 || &b[..8] != MAGIC {
        return Err(WeightsError::BadMagic { path });
    }
    let truncated = |expected: usize| WeightsError::Truncated {
        path: path.clone(),
        expected,
        found: b.len(),
    };
    let version = u32_at(b, 8).ok_or_else(|| truncated(12))?;
    let (architecture, at) = match version {
        FORMAT_V1 => (Architecture::Mlp.name().to_string(), 12),
        FORMAT_VERSION => {
            let name = b
                .get(12..12 + NAME_BYTES)
                .ok_or_else(|| truncated(12 + NAME_BYTES))?;
            let end = name.iter().position(|&c| c == 0).unwrap_or(NAME_BYTES);
            (
                String::from_utf8_lossy(&name[..end]).into_owned(),
                12 + NAME_BYTES,
            )
        }
        found => {
            return Err(WeightsError::Version {
                path,
                found,
                expected: FORMAT_VERSION,
            })
        }
    };
    let layout = u32_at(b, at).ok_or_else(|| truncated(at + 4))?;
    let dim = u32_at(b, at + 4).ok_or_else(|| truncated(at + 8))?;
    let count = u32_at(b, at + 8).ok_or_else(|| truncated(at + 12))? as usize;
    // Version 1 counts layers (widths = layers + 1), version 2 counts the words.
    let words = if version == FORMAT_V1 {
        count + 1
    } else {
        count
    };
    if count == 0 || words > 64 {
        return Err(WeightsError::Shape {
            path,
            widths: vec![count as u32],
            why: "no or too many shape words".into(),
        });
    }
    let mut shape = Vec::with_capacity(words);
    for i in 0..words {
        let o = at + 12 + 4 * i;
        shape.push(u32_at(b, o).ok_or_else(|| truncated(o + 4))?);
    }
    Ok(Header {
        architecture,
        layout,
        dim,
        shape,
        checksum_at: at + 12 + 4 * words,
    })
}

/// The architecture a weights file's bytes name (version 1 files are MLPs), as the file
/// spells it.
pub fn architecture_of(path: &str, b: &[u8]) -> Result<String, WeightsError> {
    header(path, b).map(|h| h.architecture)
}

/// Parses and checks a weights file's bytes for a pipeline that feeds `state_dim` inputs to a
/// network of architecture `N`; a file of another architecture is refused, naming both.
pub fn from_bytes<N: QModel>(path: &str, b: &[u8], state_dim: usize) -> Result<N, WeightsError> {
    let h = header(path, b)?;
    let path = path.to_string();
    if h.architecture != N::ARCHITECTURE.name() {
        return Err(WeightsError::Architecture {
            path,
            found: h.architecture,
            expected: N::ARCHITECTURE,
        });
    }
    if h.layout != STATE_LAYOUT_VERSION || h.dim as usize != state_dim {
        return Err(WeightsError::Layout {
            path,
            found: h.layout,
            found_dim: h.dim,
            expected: STATE_LAYOUT_VERSION,
            expected_dim: state_dim as u32,
        });
    }
    if h.shape[0] != h.dim {
        return Err(WeightsError::Shape {
            path,
            widths: h.shape,
            why: format!("the first shape word is not the state dim {}", h.dim),
        });
    }
    let n_params = match N::parameter_count_of(&h.shape) {
        Ok(n) => n,
        Err(why) => {
            return Err(WeightsError::Shape {
                path,
                widths: h.shape,
                why,
            })
        }
    };
    let head = h.checksum_at;
    let expected = head + 8 + 4 * n_params;
    if b.len() != expected {
        return Err(WeightsError::Truncated {
            path,
            expected,
            found: b.len(),
        });
    }
    let mut stored_bytes = [0u8; 8];
    stored_bytes.copy_from_slice(&b[head..head + 8]);
    let stored = u64::from_le_bytes(stored_bytes);
    let params = &b[head + 8..];
    let computed = fnv1a(params);
    if stored != computed {
        return Err(WeightsError::Checksum {
            path,
            stored,
            computed,
        });
    }
    let floats: Vec<f32> = params
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    N::from_parts(&h.shape, floats).map_err(|why| WeightsError::Shape {
        path,
        widths: h.shape,
        why,
    })
}

/// Reads a weights file of architecture `N`.
pub fn load<N: QModel>(path: &Path, state_dim: usize) -> Result<N, WeightsError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| WeightsError::Io {
        path: p.clone(),
        source,
    })?;
    from_bytes(&p, &bytes, state_dim)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qnet::QNetwork;
    use crate::transformer::{TransformerConfig, TransformerQ};

    fn small_transformer() -> TransformerQ {
        let cfg = TransformerConfig {
            d_model: 8,
            heads: 2,
            blocks: 1,
            ff: 8,
            head_hidden: 8,
        };
        TransformerQ::new(&cfg, 12, 3).unwrap()
    }

    /// A file as format version 1 wrote it (no architecture name).
    fn v1_bytes(net: &QNetwork, state_dim: usize) -> Vec<u8> {
        let mut out = Vec::new();
        out.extend_from_slice(MAGIC);
        for v in [
            FORMAT_V1,
            STATE_LAYOUT_VERSION,
            state_dim as u32,
            net.layers.len() as u32,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for w in net.widths() {
            out.extend_from_slice(&(w as u32).to_le_bytes());
        }
        let params = params_bytes(net);
        out.extend_from_slice(&fnv1a(&params).to_le_bytes());
        out.extend_from_slice(&params);
        out
    }

    #[test]
    fn a_saved_network_loads_back_identical() {
        let net = QNetwork::new(&[10, 6, 12], 5);
        let b = to_bytes(&net, 10);
        assert_eq!(from_bytes::<QNetwork>("x", &b, 10).unwrap(), net);
        assert_eq!(architecture_of("x", &b).unwrap(), "mlp");
        let t = small_transformer();
        let b = to_bytes(&t, shared_types::POLICY_STATE_DIM);
        assert_eq!(architecture_of("x", &b).unwrap(), "transformer");
        let back: TransformerQ = from_bytes("x", &b, shared_types::POLICY_STATE_DIM).unwrap();
        assert_eq!(back, t);
    }

    #[test]
    fn a_version_1_file_is_read_as_the_mlp_it_is() {
        let net = QNetwork::new(&[10, 6, 12], 5);
        let b = v1_bytes(&net, 10);
        assert_eq!(architecture_of("x", &b).unwrap(), "mlp");
        assert_eq!(from_bytes::<QNetwork>("x", &b, 10).unwrap(), net);
        let e = from_bytes::<TransformerQ>("old.celq", &b, 10).unwrap_err();
        assert!(matches!(e, WeightsError::Architecture { .. }), "{e}");
    }

    #[test]
    fn the_shipped_weights_load_as_the_architecture_they_name() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../weights");
        let dim = shared_types::POLICY_STATE_DIM;
        for name in ["cel-rules", "el-ea-si", "el-ea", "el-stf"] {
            let path = dir.join(format!("{name}.celq"));
            if path.exists() {
                let net: QNetwork = load(&path, dim).unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(net.widths(), vec![dim, 128, 64, 12], "{name}");
            }
        }
        let path = dir.join("el-si.celq");
        if path.exists() {
            let net: TransformerQ = load(&path, dim).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(net.output_dim(), 12);
            assert!(load::<QNetwork>(&path, dim).is_err());
        }
    }

    #[test]
    fn a_file_of_another_architecture_is_refused_naming_both() {
        let dim = shared_types::POLICY_STATE_DIM;
        let t = to_bytes(&small_transformer(), dim);
        let e = from_bytes::<QNetwork>("el-si.celq", &t, dim).unwrap_err();
        let msg = e.to_string();
        assert!(
            matches!(e, WeightsError::Architecture { .. })
                && msg.contains("el-si.celq")
                && msg.contains("holds a transformer network")
                && msg.contains("architecture = \"mlp\""),
            "{msg}"
        );
        let m = to_bytes(&QNetwork::new(&[dim, 4, 12], 1), dim);
        let msg = from_bytes::<TransformerQ>("el-ea.celq", &m, dim)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("holds a mlp network") && msg.contains("architecture = \"transformer\""),
            "{msg}"
        );
        // A name this build does not know is named as the file spells it.
        let mut odd = t.clone();
        odd[12..15].copy_from_slice(b"cnn");
        odd[15..12 + NAME_BYTES].fill(0);
        let msg = from_bytes::<TransformerQ>("x", &odd, dim)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("holds a cnn network"), "{msg}");
    }

    #[test]
    fn a_transformer_for_another_state_layout_or_token_cut_is_refused() {
        let dim = shared_types::POLICY_STATE_DIM;
        let b = to_bytes(&small_transformer(), dim);
        let e = from_bytes::<TransformerQ>("w.celq", &b, dim + 1).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains(&format!("{dim} inputs")) && msg.contains(&format!("{} inputs", dim + 1)),
            "{msg}"
        );
        // The same state dim cut into other tokens: the shape words say so.
        let mut other = b.clone();
        let words_at = 12 + NAME_BYTES + 12;
        other[words_at + 4..words_at + 8].copy_from_slice(&4u32.to_le_bytes());
        let e = from_bytes::<TransformerQ>("w.celq", &other, dim).unwrap_err();
        assert!(
            matches!(e, WeightsError::Shape { .. }) && e.to_string().contains("4 tokens"),
            "{e}"
        );
    }

    #[test]
    fn a_corrupt_file_is_refused_by_its_checksum() {
        let net = QNetwork::new(&[10, 6, 12], 5);
        let mut b = to_bytes(&net, 10);
        let last = b.len() - 3;
        b[last] ^= 0x40;
        assert!(matches!(
            from_bytes::<QNetwork>("x", &b, 10),
            Err(WeightsError::Checksum { .. })
        ));
        let dim = shared_types::POLICY_STATE_DIM;
        let mut t = to_bytes(&small_transformer(), dim);
        let mid = t.len() / 2;
        t[mid] ^= 0x01;
        assert!(matches!(
            from_bytes::<TransformerQ>("x", &t, dim),
            Err(WeightsError::Checksum { .. })
        ));
    }

    #[test]
    fn a_file_for_another_state_layout_is_refused() {
        let net = QNetwork::new(&[10, 6, 12], 5);
        let b = to_bytes(&net, 10);
        let e = from_bytes::<QNetwork>("w.celq", &b, 11).unwrap_err();
        assert!(
            e.to_string().contains("10 inputs") && e.to_string().contains("11 inputs"),
            "{e}"
        );
    }

    #[test]
    fn a_truncated_or_foreign_file_is_refused() {
        let net = QNetwork::new(&[10, 6, 12], 5);
        let b = to_bytes(&net, 10);
        assert!(matches!(
            from_bytes::<QNetwork>("x", &b[..b.len() - 4], 10),
            Err(WeightsError::Truncated { .. })
        ));
        assert!(matches!(
            from_bytes::<QNetwork>("x", b"PNG....", 10),
            Err(WeightsError::BadMagic { .. })
        ));
        let mut v3 = b.clone();
        v3[8..12].copy_from_slice(&3u32.to_le_bytes());
        assert!(matches!(
            from_bytes::<QNetwork>("x", &v3, 10),
            Err(WeightsError::Version { found: 3, .. })
        ));
    }
}
