//! A walk of a baseline JPEG's entropy-coded scans that decodes the Huffman codes but no
//! pixels. JPEG decoders fill a scan that stops early (a file cut short and closed with an end
//! marker) with flat blocks instead of failing; this tells such a file from a whole one.

/// Canonical Huffman decoding table (JPEG annex F.2.2.3).
#[derive(Clone, Default)]
struct Table {
    max_code: [i32; 17],
    val_ptr: [i32; 17],
    min_code: [i32; 17],
    values: Vec<u8>,
}

impl Table {
    fn new(counts: &[u8], values: &[u8]) -> Self {
        let mut t = Table { values: values.to_vec(), ..Table::default() };
        let (mut code, mut k) = (0i32, 0i32);
        for len in 1..=16 {
            let n = counts[len - 1] as i32;
            t.max_code[len] = -1;
            if n > 0 {
                t.val_ptr[len] = k;
                t.min_code[len] = code;
                code += n;
                k += n;
                t.max_code[len] = code - 1;
            }
            code <<= 1;
        }
        t
    }
}

/// Entropy-coded bits: stuffed zero bytes removed, zeros past the data (as decoders supply).
struct Bits<'a> {
    data: &'a [u8],
    pos: usize,
    acc: u64,
    n: u32,
    at_marker: bool,
    real: u64,
    consumed: u64,
}

impl<'a> Bits<'a> {
    fn fill(&mut self) {
        while self.n <= 56 {
            let byte = match (self.at_marker, self.data.get(self.pos), self.data.get(self.pos + 1)) {
                (false, Some(0xFF), Some(0x00)) => {
                    self.pos += 2;
                    Some(0xFF)
                }
                (false, Some(0xFF), _) | (false, None, _) => {
                    self.at_marker = true;
                    None
                }
                (false, Some(&b), _) => {
                    self.pos += 1;
                    Some(b)
                }
                (true, ..) => None,
            };
            self.real += if byte.is_some() { 8 } else { 0 };
            self.acc = (self.acc << 8) | byte.unwrap_or(0) as u64;
            self.n += 8;
        }
    }

    fn skip(&mut self, count: u32) {
        self.fill();
        self.n -= count;
        self.consumed += count as u64;
    }

    fn decode(&mut self, t: &Table) -> Option<u8> {
        self.fill();
        let peek = ((self.acc >> (self.n - 16)) & 0xFFFF) as i32;
        for len in 1..=16 {
            let code = peek >> (16 - len);
            if code <= t.max_code[len] {
                self.skip(len as u32);
                return t.values.get((t.val_ptr[len] + code - t.min_code[len]) as usize).copied();
            }
        }
        None
    }

    /// At a restart interval: drops the padding bits and passes the next marker, which it
    /// returns (an RSTn in a whole file).
    fn restart(&mut self) -> Option<u8> {
        (self.acc, self.n, self.at_marker, self.real, self.consumed) = (0, 0, false, 0, 0);
        while self.pos + 1 < self.data.len() && !(self.data[self.pos] == 0xFF && self.data[self.pos + 1] != 0x00) {
            self.pos += 1;
        }
        let marker = *self.data.get(self.pos + 1)?;
        self.pos += 2;
        Some(marker)
    }
}

struct Component {
    id: u8,
    h: usize,
    v: usize,
}

/// What the walk knows of the frame and its tables when it meets a scan.
#[derive(Default)]
struct Header {
    width: usize,
    height: usize,
    components: Vec<Component>,
    dc: [Table; 4],
    ac: [Table; 4],
    restart_interval: usize,
}

/// How a scan's walk ended.
enum Walked {
    /// Every block is whole; the scan's data ends at this offset.
    Whole(usize),
    /// A block ends early or holds a code the tables lack.
    Broken,
    /// Nothing to tell (see [`scans_are_complete`]).
    Unknown,
}

/// `Some(false)` when a scan of a baseline JPEG ends before its last block or holds a code
/// its tables lack, `Some(true)` when every scan is whole, `None` when the walk cannot tell
/// (progressive or arithmetic coding, restart markers not where expected, headers the
/// decoder will refuse anyway).
pub fn scans_are_complete(bytes: &[u8]) -> Option<bool> {
    let u16_at = |i: usize| Some(u16::from_be_bytes([*bytes.get(i)?, *bytes.get(i + 1)?]) as usize);
    let mut header = Header::default();
    let mut i = 2;
    loop {
        while bytes.get(i) == Some(&0xFF) && bytes.get(i + 1) == Some(&0xFF) {
            i += 1;
        }
        if bytes.get(i) != Some(&0xFF) {
            return None;
        }
        let marker = *bytes.get(i + 1)?;
        if marker == 0xD9 {
            return Some(true);
        }
        let len = u16_at(i + 2)?;
        let seg = bytes.get(i + 4..i + 2 + len)?;
        match marker {
            0xC0 | 0xC1 => {
                header.height = u16_at(i + 5)?;
                header.width = u16_at(i + 7)?;
                header.components = seg
                    .get(6..6 + 3 * *seg.get(5)? as usize)?
                    .chunks_exact(3)
                    .map(|c| Component { id: c[0], h: (c[1] >> 4).max(1) as usize, v: (c[1] & 15).max(1) as usize })
                    .collect();
            }
            0xC2 | 0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => return None,
            0xC4 => read_tables(seg, &mut header)?,
            0xDD => header.restart_interval = u16_at(i + 4)?,
            0xDA => match walk_scan(bytes, seg, i + 2 + len, &header) {
                Walked::Whole(end) => {
                    // On to the marker after the scan.
                    i = end;
                    while i + 1 < bytes.len() && (bytes[i] != 0xFF || matches!(bytes[i + 1], 0x00 | 0xD0..=0xD7)) {
                        i += 1;
                    }
                    continue;
                }
                Walked::Broken => return Some(false),
                Walked::Unknown => return None,
            },
            _ => {}
        }
        i += 2 + len;
    }
}

/// The Huffman tables of a DHT segment into `header`.
fn read_tables(seg: &[u8], header: &mut Header) -> Option<()> {
    let mut at = 0;
    while at < seg.len() {
        let (class, id) = (seg[at] >> 4, (seg[at] & 3) as usize);
        let counts = seg.get(at + 1..at + 17)?;
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        let table = Table::new(counts, seg.get(at + 17..at + 17 + total)?);
        match class {
            0 => header.dc[id] = table,
            _ => header.ac[id] = table,
        }
        at += 17 + total;
    }
    Some(())
}

/// The scan whose SOS segment is `seg` and whose data starts at `start`, block by block.
fn walk_scan(bytes: &[u8], seg: &[u8], start: usize, header: &Header) -> Walked {
    let Some(plan) = scan_plan(seg, header) else { return Walked::Unknown };
    let (units, blocks) = plan;
    let mut bits = Bits { data: bytes, pos: start, acc: 0, n: 0, at_marker: false, real: 0, consumed: 0 };
    for unit in 0..units {
        let interval = header.restart_interval;
        if interval > 0 && unit > 0 && unit % interval == 0 {
            match bits.restart() {
                Some(0xD0..=0xD7) => {}
                Some(0xD9) | None => return Walked::Broken,
                Some(_) => return Walked::Unknown,
            }
        }
        for &(count, d, a) in &blocks {
            for _ in 0..count {
                if !block_is_whole(&mut bits, &header.dc[d], &header.ac[a]) {
                    return Walked::Broken;
                }
            }
        }
    }
    Walked::Whole(bits.pos)
}

/// A scan's units (MCUs, or blocks of its one component) and, per unit, the blocks of each
/// component with their DC and AC tables: (blocks, DC table, AC table).
type ScanPlan = (usize, Vec<(usize, usize, usize)>);

fn scan_plan(seg: &[u8], header: &Header) -> Option<ScanPlan> {
    let (width, height, components) = (header.width, header.height, &header.components);
    let n = *seg.first()? as usize;
    let selectors = seg.get(1..1 + 2 * n)?;
    let mut scan = Vec::with_capacity(n);
    for s in selectors.chunks_exact(2) {
        let c = components.iter().find(|c| c.id == s[0])?;
        scan.push((c.h, c.v, (s[1] >> 4) as usize & 3, (s[1] & 3) as usize));
    }
    let (hmax, vmax) = components.iter().fold((1, 1), |(h, v), c| (h.max(c.h), v.max(c.v)));
    if scan.is_empty() || width == 0 || height == 0 {
        return None;
    }
    Some(if n == 1 {
        let (h, v, d, a) = scan[0];
        let bw = (width * h).div_ceil(hmax).div_ceil(8);
        let bh = (height * v).div_ceil(vmax).div_ceil(8);
        (bw * bh, vec![(1, d, a)])
    } else {
        let mcus = width.div_ceil(8 * hmax) * height.div_ceil(8 * vmax);
        (mcus, scan.iter().map(|&(h, v, d, a)| (h * v, d, a)).collect())
    })
}

/// One 8x8 block's codes: a DC difference and AC run-lengths up to the end of the block, all
/// in the tables and within the scan's data.
fn block_is_whole(bits: &mut Bits, dc: &Table, ac: &Table) -> bool {
    let Some(s) = bits.decode(dc).filter(|&s| s <= 16) else { return false };
    bits.skip(s as u32);
    let mut k = 1;
    while k < 64 {
        let Some(rs) = bits.decode(ac) else { return false };
        let (run, size) = ((rs >> 4) as usize, (rs & 15) as u32);
        if size == 0 {
            if run != 15 {
                break;
            }
            k += 16;
        } else {
            k += run + 1;
            bits.skip(size);
        }
    }
    k <= 64 && bits.consumed <= bits.real
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg(width: u32, height: u32) -> Vec<u8> {
        let img = ::image::RgbImage::from_fn(width, height, |x, y| {
            ::image::Rgb([((x * 7) ^ (y * 3)) as u8, (x * y) as u8, (x + 2 * y) as u8])
        });
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, ::image::ImageFormat::Jpeg).unwrap();
        out.into_inner()
    }

    #[test]
    fn a_whole_scan_passes_and_one_cut_short_does_not() {
        let whole = jpeg(203, 157);
        assert_eq!(scans_are_complete(&whole), Some(true));
        for keep in [whole.len() / 3, whole.len() * 9 / 10, whole.len() - 40] {
            let mut cut = whole[..keep].to_vec();
            cut.extend_from_slice(&[0xFF, 0xD9]);
            assert_eq!(scans_are_complete(&cut), Some(false), "cut at {keep} of {}", whole.len());
        }
        assert_eq!(scans_are_complete(&whole[..100]), None, "headers cut short: for the decoder to refuse");
    }
}
