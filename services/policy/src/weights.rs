//! The weights file: versioned, checksummed, with the state layout it expects. A file that does
//! not match is refused with a message saying what differs; nothing is ever half-loaded.
//!
//! Layout (little endian): magic `CELQNET\0`, format version u32, state layout version u32,
//! state dim u32, layer count u32, widths (count + 1) x u32, FNV-1a 64 checksum of the
//! parameter bytes u64, then every layer's W (row-major) and b as f32.

use crate::qnet::{Layer, QNetwork};
use std::path::Path;

pub const MAGIC: &[u8; 8] = b"CELQNET\0";
pub const FORMAT_VERSION: u32 = 1;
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
    #[error("{path}: format version {found}, this build reads version {expected}")]
    Version {
        path: String,
        found: u32,
        expected: u32,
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
    #[error("{path}: implausible network shape {widths:?}")]
    Shape { path: String, widths: Vec<u32> },
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

fn params_bytes(net: &QNetwork) -> Vec<u8> {
    let mut v = Vec::with_capacity(net.parameter_count() * 4);
    for l in &net.layers {
        for x in l.w.iter().chain(l.b.iter()) {
            v.extend_from_slice(&x.to_le_bytes());
        }
    }
    v
}

/// Serialises a network.
pub fn to_bytes(net: &QNetwork, state_dim: usize) -> Vec<u8> {
    let mut out = Vec::new();
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&STATE_LAYOUT_VERSION.to_le_bytes());
    out.extend_from_slice(&(state_dim as u32).to_le_bytes());
    let widths = net.widths();
    out.extend_from_slice(&(net.layers.len() as u32).to_le_bytes());
    for w in &widths {
        out.extend_from_slice(&(*w as u32).to_le_bytes());
    }
    let params = params_bytes(net);
    out.extend_from_slice(&fnv1a(&params).to_le_bytes());
    out.extend_from_slice(&params);
    out
}

/// Writes a network atomically (temporary file, then rename).
pub fn save(path: &Path, net: &QNetwork, state_dim: usize) -> Result<(), WeightsError> {
    let p = path.display().to_string();
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, to_bytes(net, state_dim)).map_err(|source| WeightsError::Io {
        path: p.clone(),
        source,
    })?;
    std::fs::rename(&tmp, path).map_err(|source| WeightsError::Io { path: p, source })
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    b.get(at..at + 4)
        .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}

/// Parses and checks a weights file's bytes for a pipeline that feeds `state_dim` inputs.
pub fn from_bytes(path: &str, b: &[u8], state_dim: usize) -> Result<QNetwork, WeightsError> {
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
    if version != FORMAT_VERSION {
        return Err(WeightsError::Version {
            path,
            found: version,
            expected: FORMAT_VERSION,
        });
    }
    let layout = u32_at(b, 12).ok_or_else(|| truncated(16))?;
    let dim = u32_at(b, 16).ok_or_else(|| truncated(20))?;
    if layout != STATE_LAYOUT_VERSION || dim as usize != state_dim {
        return Err(WeightsError::Layout {
            path,
            found: layout,
            found_dim: dim,
            expected: STATE_LAYOUT_VERSION,
            expected_dim: state_dim as u32,
        });
    }
    let count = u32_at(b, 20).ok_or_else(|| truncated(24))? as usize;
    if count == 0 || count > 16 {
        return Err(WeightsError::Shape {
            path,
            widths: vec![count as u32],
        });
    }
    let mut widths = Vec::with_capacity(count + 1);
    for i in 0..=count {
        widths.push(u32_at(b, 24 + 4 * i).ok_or_else(|| truncated(28 + 4 * i))?);
    }
    if widths[0] != dim || widths.iter().any(|&w| w == 0 || w > 1 << 16) {
        return Err(WeightsError::Shape { path, widths });
    }
    let head = 24 + 4 * (count + 1);
    let n_params: usize = widths
        .windows(2)
        .map(|w| (w[0] as usize + 1) * w[1] as usize)
        .sum();
    let expected = head + 8 + 4 * n_params;
    if b.len() != expected {
        return Err(truncated(expected));
    }
    let stored = u64::from_le_bytes(
        b[head..head + 8]
            .try_into()
            .map_err(|_| truncated(expected))?,
    );
    let params = &b[head + 8..];
    let computed = fnv1a(params);
    if stored != computed {
        return Err(WeightsError::Checksum {
            path,
            stored,
            computed,
        });
    }
    let mut floats = params
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]));
    let mut layers = Vec::with_capacity(count);
    for w in widths.windows(2) {
        let (i, o) = (w[0] as usize, w[1] as usize);
        let wv: Vec<f32> = floats.by_ref().take(i * o).collect();
        let bv: Vec<f32> = floats.by_ref().take(o).collect();
        layers.push(Layer {
            inputs: i,
            outputs: o,
            w: wv,
            b: bv,
        });
    }
    Ok(QNetwork { layers })
}

/// Reads a weights file.
pub fn load(path: &Path, state_dim: usize) -> Result<QNetwork, WeightsError> {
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

    #[test]
    fn a_saved_network_loads_back_identical() {
        let net = QNetwork::new(&[10, 6, 12], 5);
        let b = to_bytes(&net, 10);
        assert_eq!(from_bytes("x", &b, 10).unwrap(), net);
    }

    #[test]
    fn a_corrupt_file_is_refused_by_its_checksum() {
        let net = QNetwork::new(&[10, 6, 12], 5);
        let mut b = to_bytes(&net, 10);
        let last = b.len() - 3;
        b[last] ^= 0x40;
        assert!(matches!(
            from_bytes("x", &b, 10),
            Err(WeightsError::Checksum { .. })
        ));
    }

    #[test]
    fn a_file_for_another_state_layout_is_refused() {
        let net = QNetwork::new(&[10, 6, 12], 5);
        let b = to_bytes(&net, 10);
        let e = from_bytes("w.celq", &b, 11).unwrap_err();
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
            from_bytes("x", &b[..b.len() - 4], 10),
            Err(WeightsError::Truncated { .. })
        ));
        assert!(matches!(
            from_bytes("x", b"PNG....", 10),
            Err(WeightsError::BadMagic { .. })
        ));
    }
}
