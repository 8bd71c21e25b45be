//! Small helpers shared by the loaders: file reading, reference resolution, URI decoding.

use super::MeshError;
use std::fs;
use std::path::{Component, Path, PathBuf};

pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, MeshError> {
    fs::read(path).map_err(|e| MeshError::Io {
        file: path.to_path_buf(),
        source: e,
    })
}

/// Directory of `path`, `.` when it has none.
pub(crate) fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Resolves a file reference as written in a material or scene file, relative to `base`.
///
/// Backslashes count as separators and surrounding quotes are dropped. When the path does not
/// exist as written, a case-insensitive match (component by component) is tried, then the bare
/// file name inside `base`. Returns the found file, or the path as written (for messages).
pub(crate) fn resolve_reference(base: &Path, reference: &str) -> Result<PathBuf, PathBuf> {
    let cleaned = reference.trim().trim_matches('"').replace('\\', "/");
    let rel = Path::new(&cleaned);
    let direct = if rel.is_absolute() {
        rel.to_path_buf()
    } else {
        base.join(rel)
    };
    if cleaned.is_empty() {
        return Err(direct);
    }
    if direct.is_file() {
        return Ok(direct);
    }
    if !rel.is_absolute() {
        if let Some(p) = case_insensitive(base, rel) {
            return Ok(p);
        }
    }
    if let Some(name) = rel.file_name() {
        let p = base.join(name);
        if p.is_file() {
            return Ok(p);
        }
        if let Some(p) = case_insensitive(base, Path::new(name)) {
            return Ok(p);
        }
    }
    Err(direct)
}

fn case_insensitive(base: &Path, rel: &Path) -> Option<PathBuf> {
    let mut cur = base.to_path_buf();
    for comp in rel.components() {
        match comp {
            Component::Normal(name) => {
                let cand = cur.join(name);
                if cand.exists() {
                    cur = cand;
                    continue;
                }
                let want = name.to_string_lossy().to_lowercase();
                let found = fs::read_dir(&cur)
                    .ok()?
                    .filter_map(Result::ok)
                    .find(|e| e.file_name().to_string_lossy().to_lowercase() == want)?;
                cur = found.path();
            }
            Component::ParentDir => cur.push(".."),
            Component::CurDir => {}
            _ => return None,
        }
    }
    cur.is_file().then_some(cur)
}

/// Decodes `%XX` escapes; malformed escapes are kept literally.
pub(crate) fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            if let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2])) {
                out.push(h * 16 + l);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn hex(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        b'A'..=b'F' => Some(c - b'A' + 10),
        _ => None,
    }
}

/// Decodes standard or URL-safe base64; whitespace is ignored, padding optional.
pub(crate) fn base64_decode(s: &str) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(s.len() / 4 * 3 + 3);
    let mut acc = 0u32;
    let mut bits = 0u32;
    let mut padding = false;
    for c in s.bytes() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' | b'-' => 62,
            b'/' | b'_' => 63,
            b'=' => {
                padding = true;
                continue;
            }
            b' ' | b'\n' | b'\r' | b'\t' => continue,
            _ => return None,
        };
        if padding {
            return None; // data after padding
        }
        acc = (acc << 6) | v as u32;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    // 6 leftover bits cannot come from a whole number of bytes.
    (bits < 6).then_some(out)
}

/// Contents of a `data:` URI (base64 or percent-encoded).
pub(crate) fn data_uri(uri: &str) -> Option<Result<Vec<u8>, String>> {
    let rest = uri.strip_prefix("data:")?;
    let Some((header, payload)) = rest.split_once(',') else {
        return Some(Err("malformed data URI (no ',')".into()));
    };
    Some(if header.ends_with(";base64") {
        base64_decode(payload).ok_or_else(|| "invalid base64 in data URI".to_string())
    } else {
        Ok(percent_decode(payload).into_bytes())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_roundtrip_known_values() {
        assert_eq!(base64_decode("TWFu").unwrap(), b"Man");
        assert_eq!(base64_decode("TWE=").unwrap(), b"Ma");
        assert_eq!(base64_decode("TQ==").unwrap(), b"M");
        assert_eq!(base64_decode("TQ").unwrap(), b"M");
        assert!(base64_decode("T").is_none());
        assert!(base64_decode("TQ==TQ").is_none());
        assert!(base64_decode("T*==").is_none());
    }

    #[test]
    fn percent_decoding() {
        assert_eq!(percent_decode("a%20b.png"), "a b.png");
        assert_eq!(percent_decode("100%"), "100%");
        assert_eq!(percent_decode("%zz%4"), "%zz%4");
    }
}
