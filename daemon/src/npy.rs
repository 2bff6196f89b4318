//! Writes model inputs (and outputs) as `.npy` files, the format the Python side reads with
//! `numpy.load`: the daemon's own tensors, so training and serving see the same features.

use crate::scene::featurizer::FeatureBatch;
use crate::schema::{INPUTS, K, T_F};
use std::io::Write;
use std::path::Path;

/// Element types that can be written.
pub trait NpyElem: Copy {
    /// numpy dtype descriptor.
    const DESCR: &'static str;
    /// Little-endian bytes.
    fn write_le(self, out: &mut Vec<u8>);
}

impl NpyElem for f32 {
    const DESCR: &'static str = "<f4";
    fn write_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl NpyElem for f64 {
    const DESCR: &'static str = "<f8";
    fn write_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl NpyElem for i64 {
    const DESCR: &'static str = "<i8";
    fn write_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

/// Encodes an array as `.npy` version 1.0 bytes.
pub fn npy_bytes<T: NpyElem>(shape: &[usize], data: &[T]) -> Vec<u8> {
    assert_eq!(
        shape.iter().product::<usize>(),
        data.len(),
        "npy shape does not match data: this is a bug"
    );
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_txt = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}",
        T::DESCR,
        shape_txt
    );
    // Pad so that magic (6) + version (2) + len (2) + header is a multiple of 64, ending in '\n'.
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 8);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for &v in data {
        v.write_le(&mut out);
    }
    out
}

/// Writes `bytes` to `path`.
pub fn write_file(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut f = std::fs::File::create(path)?;
    f.write_all(bytes)
}

/// Writes rows `rows` of `batch` (one session's rows, contiguous) and their `controls` into `dir`,
/// shifting neighbour indices so they index within the written rows.
pub fn write_session_rows(
    dir: &Path,
    batch: &FeatureBatch,
    rows: std::ops::Range<usize>,
    controls: Option<&[f32]>,
) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let n = rows.len();
    for spec in INPUTS {
        let per = spec.row_len();
        let mut shape = vec![n];
        shape.extend_from_slice(spec.dims);
        let bytes = if spec.int64 {
            let data = &batch
                .i64_input(spec.name)
                .expect("schema names are batch inputs: this is a bug")
                [rows.start * per..rows.end * per];
            if spec.name == "nbr_idx" {
                let shifted: Vec<i64> = data.iter().map(|&v| v - rows.start as i64).collect();
                debug_assert!(shifted.iter().all(|&v| v >= 0 && (v as usize) < n) || K == 0);
                npy_bytes(&shape, &shifted)
            } else {
                npy_bytes(&shape, data)
            }
        } else {
            let data = &batch
                .f32_input(spec.name)
                .expect("schema names are batch inputs: this is a bug")
                [rows.start * per..rows.end * per];
            npy_bytes(&shape, data)
        };
        write_file(&dir.join(format!("{}.npy", spec.name)), &bytes)?;
    }
    if let Some(c) = controls {
        let per = T_F * 2;
        write_file(
            &dir.join("controls.npy"),
            &npy_bytes(&[n, T_F, 2], &c[rows.start * per..rows.end * per]),
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_header_is_aligned_and_describes_the_array() {
        let b = npy_bytes(&[2, 3], &[1f32, 2., 3., 4., 5., 6.]);
        assert_eq!(&b[..6], b"\x93NUMPY");
        let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        let header = std::str::from_utf8(&b[10..10 + hlen]).unwrap();
        assert!(
            header.contains("'shape': (2, 3)") && header.contains("<f4"),
            "{header}"
        );
        assert_eq!(b.len(), 10 + hlen + 24);
        assert_eq!(
            f32::from_le_bytes(b[10 + hlen..14 + hlen].try_into().unwrap()),
            1.0
        );
    }

    #[test]
    fn one_dimensional_shapes_get_a_trailing_comma() {
        let b = npy_bytes(&[3], &[1i64, 2, 3]);
        let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert!(
            std::str::from_utf8(&b[10..10 + hlen])
                .unwrap()
                .contains("(3,)")
        );
    }
}
