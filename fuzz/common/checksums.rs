//! Shared by the `esvo_parse` target and the `replay` example.
#![allow(dead_code)] // each user needs only some of these

use esvo::octree::file;

fn u32_at(b: &[u8], o: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(o..o.checked_add(4)?)?.try_into().ok()?))
}
fn u64_at(b: &[u8], o: usize) -> Option<u64> {
    Some(u64::from_le_bytes(b.get(o..o.checked_add(8)?)?.try_into().ok()?))
}
fn put_u32(b: &mut [u8], o: usize, v: u32) {
    b[o..o + 4].copy_from_slice(&v.to_le_bytes());
}

/// Rewrite every checksum the reader checks (slice CRCs in the directory, then the directory
/// CRC, then the header CRC), as far as the header and directory fields point inside `b`.
pub fn fix_checksums(b: &mut [u8]) {
    let hb = file::HEADER_BYTES;
    if b.len() < hb {
        return;
    }
    let (Some(count), Some(dir)) = (u32_at(b, 24), u64_at(b, 32)) else { return };
    let dir = usize::try_from(dir).unwrap_or(usize::MAX);
    let entries = (count as usize).checked_mul(file::DIR_ENTRY_BYTES);
    if let Some(end) = entries.and_then(|n| dir.checked_add(n)).filter(|&e| e.checked_add(4).is_some_and(|e4| e4 <= b.len())) {
        for i in 0..count as usize {
            let o = dir + i * file::DIR_ENTRY_BYTES;
            let (Some(off), Some(len)) = (u64_at(b, o + 32), u32_at(b, o + 40)) else { break };
            let Ok(off) = usize::try_from(off) else { continue };
            if let Some(payload) = off.checked_add(len as usize).and_then(|e| b.get(off..e)) {
                let crc = crc32fast::hash(payload);
                put_u32(b, o + 44, crc);
            }
        }
        let crc = crc32fast::hash(&b[dir..end]);
        put_u32(b, end, crc);
    }
    let crc = crc32fast::hash(&b[..hb - 4]);
    put_u32(b, hb - 4, crc);
}

/// Whether a directory entry's `offset + len` overflows u64: the known reader panic found on
/// 2026-12-13 (`parse_directory`, "attempt to add with overflow"; `regressions/`). Such inputs
/// are skipped only when `ESVO_FUZZ_SKIP_KNOWN=1` is set, so that a run can go on looking for
/// other bugs; by default they are fuzzed like any other input.
pub fn known_offset_overflow(b: &[u8]) -> bool {
    let (Some(count), Some(dir)) = (u32_at(b, 24), u64_at(b, 32)) else { return false };
    let Ok(dir) = usize::try_from(dir) else { return false };
    (0..count as usize).map_while(|i| {
        let o = dir.checked_add(i.checked_mul(file::DIR_ENTRY_BYTES)?)?;
        Some((u64_at(b, o.checked_add(32)?)?, u32_at(b, o.checked_add(40)?)?))
    })
    .any(|(off, len)| off.checked_add(len as u64).is_none())
}
