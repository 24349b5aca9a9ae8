//! Binary PPM (P6, maxval 255) reading and writing: enough to feed photographs to the engine
//! without an image crate.

use crate::synthetic::Image;

/// Why a PPM file cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum PpmError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("not a binary PPM (P6): {0}")]
    NotP6(String),
    #[error("bad PPM header: {0}")]
    Header(String),
    #[error("PPM data is short: {got} bytes, {needed} needed")]
    Short { got: usize, needed: usize },
}

/// Parses a P6 image from bytes.
pub fn parse(bytes: &[u8]) -> Result<Image, PpmError> {
    if !bytes.starts_with(b"P6") {
        return Err(PpmError::NotP6(
            String::from_utf8_lossy(&bytes[..bytes.len().min(2)]).into_owned(),
        ));
    }
    // Header: magic, width, height, maxval, separated by whitespace and # comments, then one
    // whitespace byte before the data.
    let mut pos = 2;
    let mut fields = [0usize; 3];
    for field in fields.iter_mut() {
        loop {
            match bytes.get(pos) {
                Some(b'#') => {
                    while bytes.get(pos).is_some_and(|&c| c != b'\n') {
                        pos += 1;
                    }
                }
                Some(c) if c.is_ascii_whitespace() => pos += 1,
                Some(_) => break,
                None => return Err(PpmError::Header("ends early".into())),
            }
        }
        let start = pos;
        while bytes.get(pos).is_some_and(|c| c.is_ascii_digit()) {
            pos += 1;
        }
        let text = std::str::from_utf8(&bytes[start..pos]).unwrap_or("");
        *field = text
            .parse()
            .map_err(|_| PpmError::Header(format!("'{text}' is not a number")))?;
    }
    let [width, height, maxval] = fields;
    if maxval != 255 {
        return Err(PpmError::Header(format!(
            "maxval {maxval}, only 255 is read"
        )));
    }
    if width == 0 || height == 0 {
        return Err(PpmError::Header(format!("empty image {width}x{height}")));
    }
    pos += 1;
    let needed = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(3))
        .ok_or_else(|| PpmError::Header(format!("{width}x{height} is too large")))?;
    let data = bytes.get(pos..).unwrap_or(&[]);
    if data.len() < needed {
        return Err(PpmError::Short {
            got: data.len(),
            needed,
        });
    }
    Ok(Image {
        width,
        height,
        rgb: data[..needed].to_vec(),
    })
}

/// Reads a P6 file.
pub fn read(path: &std::path::Path) -> Result<Image, PpmError> {
    let bytes = std::fs::read(path).map_err(|source| PpmError::Io {
        path: path.display().to_string(),
        source,
    })?;
    parse(&bytes)
}

/// The P6 encoding of an image.
pub fn encode(image: &Image) -> Vec<u8> {
    let mut out = format!("P6\n{} {}\n255\n", image.width, image.height).into_bytes();
    out.extend_from_slice(&image.rgb);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_image_survives_encoding_and_parsing() {
        let mut img = Image::new(3, 2);
        for (i, v) in img.rgb.iter_mut().enumerate() {
            *v = (i * 13) as u8;
        }
        assert_eq!(parse(&encode(&img)).ok(), Some(img));
    }

    #[test]
    fn comments_in_the_header_are_skipped() {
        let mut bytes = b"P6\n# made by hand\n2 1\n# max\n255\n".to_vec();
        bytes.extend_from_slice(&[1, 2, 3, 4, 5, 6]);
        let img = parse(&bytes).ok();
        assert_eq!(
            img.map(|i| (i.width, i.height, i.rgb)),
            Some((2, 1, vec![1, 2, 3, 4, 5, 6]))
        );
    }

    #[test]
    fn short_or_foreign_files_are_refused() {
        assert!(matches!(
            parse(b"P3\n1 1\n255\n0 0 0"),
            Err(PpmError::NotP6(_))
        ));
        assert!(matches!(
            parse(b"P6\n2 2\n255\n\x01\x02"),
            Err(PpmError::Short { .. })
        ));
        assert!(matches!(
            parse(b"P6\n2 2\n65535\n"),
            Err(PpmError::Header(_))
        ));
        let huge = format!("P6\n{} 4\n255\n", usize::MAX / 2);
        assert!(matches!(parse(huge.as_bytes()), Err(PpmError::Header(_))));
    }
}
