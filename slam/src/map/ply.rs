//! Export of the Gaussians in the standard 3DGS PLY layout, readable by the usual viewers
//! (SuperSplat, the Inria viewer, gsplat tools).
//!
//! ```text
//! ply
//! format binary_little_endian 1.0
//! element vertex N
//! property float x            … y z             mean, metres
//! property float nx           … ny nz           always 0 (3DGS writes them, nobody reads them)
//! property float f_dc_0       … f_dc_1 f_dc_2   SH degree-0 coefficients
//! property float opacity                        logit (viewers apply the sigmoid)
//! property float scale_0      … scale_1 scale_2 log standard deviations (viewers apply exp)
//! property float rot_0        … rot_1 rot_2 rot_3  quaternion w x y z (viewers normalise)
//! end_header
//! ```
//!
//! Our colour is raw RGB, while the 3DGS convention renders `0.5 + C0 · f_dc` with the SH0 basis
//! constant `C0 = 0.28209479`, so `f_dc = (rgb − 0.5) / C0`. The body is 17 little-endian `f32`
//! per Gaussian (68 bytes), produced in chunks of whole records ([`PlyChunks`]) so a server can
//! stream a large map without holding a second copy of it.

use std::io::Write;

use crate::gpu::Gaussian;

/// The SH degree-0 basis constant `1 / (2√π)`.
pub const SH_C0: f32 = 0.282_094_8;

/// The vertex properties in file order.
pub const PLY_PROPERTIES: [&str; 17] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0",
    "rot_1", "rot_2", "rot_3",
];

/// Bytes of one vertex record.
pub const PLY_RECORD_BYTES: usize = 4 * PLY_PROPERTIES.len();

/// Default chunk size of [`PlyChunks`] (about 64 KiB of whole records).
pub const DEFAULT_CHUNK_BYTES: usize = 64 * 1024;

/// The ASCII header for `count` Gaussians.
pub fn ply_header(count: usize) -> String {
    let mut header = format!("ply\nformat binary_little_endian 1.0\nelement vertex {count}\n");
    for name in PLY_PROPERTIES {
        header.push_str("property float ");
        header.push_str(name);
        header.push('\n');
    }
    header.push_str("end_header\n");
    header
}

/// The 17 property values of one Gaussian, in [`PLY_PROPERTIES`] order.
pub fn ply_record(g: &Gaussian) -> [f32; 17] {
    let [r, gr, b] = g.color.map(|c| (c - 0.5) / SH_C0);
    let [x, y, z] = g.mean;
    let [s0, s1, s2] = g.log_scale;
    let [qw, qx, qy, qz] = g.rotation;
    [x, y, z, 0.0, 0.0, 0.0, r, gr, b, g.opacity_logit, s0, s1, s2, qw, qx, qy, qz]
}

/// The PLY file as a sequence of byte chunks: the header first, then whole vertex records, each
/// chunk at most `chunk_bytes` long (but at least one record).
#[derive(Debug, Clone)]
pub struct PlyChunks<'a> {
    gaussians: &'a [Gaussian],
    next: usize,
    header_sent: bool,
    records_per_chunk: usize,
}

impl<'a> PlyChunks<'a> {
    /// Chunks of `gaussians` of about `chunk_bytes` each.
    pub fn new(gaussians: &'a [Gaussian], chunk_bytes: usize) -> Self {
        Self { gaussians, next: 0, header_sent: false, records_per_chunk: (chunk_bytes / PLY_RECORD_BYTES).max(1) }
    }
}

impl Iterator for PlyChunks<'_> {
    type Item = Vec<u8>;

    fn next(&mut self) -> Option<Vec<u8>> {
        if !self.header_sent {
            self.header_sent = true;
            return Some(ply_header(self.gaussians.len()).into_bytes());
        }
        if self.next >= self.gaussians.len() {
            return None;
        }
        let end = (self.next + self.records_per_chunk).min(self.gaussians.len());
        let mut chunk = Vec::with_capacity((end - self.next) * PLY_RECORD_BYTES);
        for g in &self.gaussians[self.next..end] {
            for v in ply_record(g) {
                chunk.extend_from_slice(&v.to_le_bytes());
            }
        }
        self.next = end;
        Some(chunk)
    }
}

/// Writes `gaussians` as a PLY file to `out` in chunks of [`DEFAULT_CHUNK_BYTES`]; returns the
/// bytes written.
pub fn write_ply<W: Write>(gaussians: &[Gaussian], mut out: W) -> std::io::Result<u64> {
    let mut written = 0u64;
    for chunk in PlyChunks::new(gaussians, DEFAULT_CHUNK_BYTES) {
        out.write_all(&chunk)?;
        written += chunk.len() as u64;
    }
    out.flush()?;
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A minimal PLY reader written from the format description, independent of the writer:
    /// returns the property names, the vertex count and the values.
    fn parse(bytes: &[u8]) -> (Vec<String>, usize, Vec<Vec<f32>>) {
        let end = b"end_header\n";
        let header_len = bytes.windows(end.len()).position(|w| w == end).unwrap() + end.len();
        let header = std::str::from_utf8(&bytes[..header_len]).unwrap();
        let mut lines = header.lines();
        assert_eq!(lines.next(), Some("ply"));
        assert_eq!(lines.next(), Some("format binary_little_endian 1.0"));
        let mut count = None;
        let mut names = Vec::new();
        for line in lines {
            let words: Vec<&str> = line.split_whitespace().collect();
            match words.as_slice() {
                ["element", "vertex", n] => count = Some(n.parse::<usize>().unwrap()),
                ["property", "float", name] => names.push((*name).to_string()),
                ["end_header"] => break,
                other => panic!("unexpected header line {other:?}"),
            }
        }
        let count = count.unwrap();
        let body = &bytes[header_len..];
        assert_eq!(body.len(), count * names.len() * 4, "body size");
        let values = body
            .chunks_exact(names.len() * 4)
            .map(|r| r.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
            .collect();
        (names, count, values)
    }

    #[test]
    fn ply_reads_back_with_an_independent_parser() {
        let gaussians: Vec<Gaussian> = (0..2500)
            .map(|i| {
                let f = i as f32;
                Gaussian {
                    mean: [f * 0.01, -f * 0.02, 1.0 + f * 1e-3],
                    log_scale: [-3.0, -3.5, -4.0 + f * 1e-4],
                    rotation: [0.9, 0.1, -0.2, 0.3],
                    opacity_logit: 0.5 - f * 1e-3,
                    color: [0.5, 0.5 + SH_C0, 0.5 - 2.0 * SH_C0],
                }
            })
            .collect();
        let mut bytes = Vec::new();
        let written = write_ply(&gaussians, &mut bytes).unwrap();
        assert_eq!(written as usize, bytes.len());
        let (names, count, values) = parse(&bytes);
        let expected = [
            "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
            "rot_0", "rot_1", "rot_2", "rot_3",
        ];
        assert_eq!(names, expected);
        assert_eq!(count, 2500);
        for (g, v) in gaussians.iter().zip(&values) {
            assert_eq!(&v[0..3], &g.mean);
            assert_eq!(&v[3..6], &[0.0; 3]);
            assert_eq!(v[6], 0.0);
            assert!((v[7] - 1.0).abs() < 1e-6 && (v[8] + 2.0).abs() < 1e-6);
            assert_eq!(v[9], g.opacity_logit);
            assert_eq!(&v[10..13], &g.log_scale);
            assert_eq!(&v[13..17], &g.rotation);
        }
        // Chunks hold whole records and concatenate to the same file.
        let chunks: Vec<Vec<u8>> = PlyChunks::new(&gaussians, 1000).collect();
        assert!(chunks[1..].iter().all(|c| c.len() % PLY_RECORD_BYTES == 0 && c.len() <= 1000));
        assert_eq!(chunks.concat(), bytes);
        let (_, empty_count, _) = parse(&PlyChunks::new(&[], 10).collect::<Vec<_>>().concat());
        assert_eq!(empty_count, 0);
    }
}
